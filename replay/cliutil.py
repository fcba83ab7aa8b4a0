"""What the three `cli.py` modules share: logging set-up and the mapping of errors to exit codes."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator

import typer

from replay.errors import ConfigError, DslpError


def setup_logging(verbose: bool = False) -> None:
    """Configure the root logger once, for a console process."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(levelname).1s %(name)s: %(message)s", datefmt="%H:%M:%S")


@contextlib.contextmanager
def exit_on_errors(prog: str) -> Iterator[None]:
    """Turn a DslpError into one line on stderr and exit code 2 (configuration) or 1 (anything else)."""
    try:
        yield
    except ConfigError as e:
        typer.echo(f"{prog}: config error: {e}", err=True)
        raise typer.Exit(2) from None
    except DslpError as e:
        typer.echo(f"{prog}: {e}", err=True)
        raise typer.Exit(1) from None
