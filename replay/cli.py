"""`dslp-replay`: the replay buffer daemon and tools for its LMDB store."""

from __future__ import annotations

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.split(":")[1].strip())


@app.callback()
def _root() -> None:
    """The replay buffer daemon and tools for its LMDB store."""


def main() -> None:
    """Console-script entry point."""
    app()
