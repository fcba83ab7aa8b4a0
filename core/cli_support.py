"""What the three `cli.py` modules share: logging set-up and the mapping of errors to exit codes."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Callable, Iterator

import typer

from core.errors import ConfigError, DslpError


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


def on_stop_signals(stop: threading.Event, what: str) -> Callable[[], None]:
    """SIGINT/SIGTERM set `stop`; a second one raises KeyboardInterrupt (STYLE.md). Returns a restore function.

    Outside the main thread (a test running a daemon as a thread) signals stay as they are.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    log = logging.getLogger("dslp")

    def handler(signum: int, _frame: object) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        log.info("signal %d: stopping after this %s (again to exit at once)", signum, what)
        stop.set()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for s, h in previous.items():
            signal.signal(s, h)

    return restore
