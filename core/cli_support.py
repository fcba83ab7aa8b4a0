"""What the three `cli.py` modules share: logging set-up and the mapping of errors to exit codes."""

from __future__ import annotations

import contextlib
import importlib.metadata
import logging
import signal
import threading
import tomllib
from collections.abc import Callable, Iterator
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.logging import RichHandler

from core.config import KNOWN_TABLES
from core.errors import ConfigError, DslpError

SetOpt = Annotated[list[str] | None, typer.Option(
    "--set", metavar="TABLE.KEY=VALUE",
    help="override one config key, checked like the file (repeatable); the value is a TOML literal, "
         "a bare word is a string: --set agent.sim.seed=7 --set agent.sim.world=spider")]


def setup_logging(verbose: bool = False, console: Console | None = None) -> None:
    """Configure the root logger once, for a console process; on a terminal's `console`, through rich, so that
    log lines scroll above a live panel drawn on the same console."""
    level = logging.DEBUG if verbose else logging.INFO
    if console is not None and console.is_terminal:
        handler = RichHandler(console=console, show_path=False, log_time_format="%H:%M:%S")
        logging.basicConfig(level=level, format="%(name)s: %(message)s", handlers=[handler])
        return
    logging.basicConfig(level=level, format="%(asctime)s %(levelname).1s %(name)s: %(message)s", datefmt="%H:%M:%S")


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


def version_option(prog: str) -> Any:
    """A `--version` option for `prog` that prints the installed dslp version and exits."""

    def show(value: bool) -> None:
        if value:
            typer.echo(f"{prog} {importlib.metadata.version('dslp')}")
            raise typer.Exit()

    return typer.Option("--version", callback=show, is_eager=True, help="print the version and exit")


def parse_sets(items: list[str] | None) -> dict[str, Any]:
    """`--set table.key=value` items -> dotted overrides for `core.config.load`; the value parsed as TOML."""
    out: dict[str, Any] = {}
    for item in items or ():
        dotted, sep, text = item.partition("=")
        dotted = dotted.strip()
        if not sep or "." not in dotted or not all(dotted.split(".")):
            raise ConfigError(f"--set {item!r}: write TABLE.KEY=VALUE, e.g. --set agent.sim.seed=7")
        if (table := dotted.split(".")[0]) not in KNOWN_TABLES:
            raise ConfigError(f"--set {item!r}: unknown table [{table}]; known: {', '.join(KNOWN_TABLES)}")
        try:
            out[dotted] = tomllib.loads(f"v = {text.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            out[dotted] = text.strip()  # a bare word: agent.sim.world=spider
    return out


def warn_deprecated(prog: str, old: str, new: str) -> None:
    """One line on stderr: `old` still works, `new` is the spelling to use."""
    typer.echo(f"{prog}: {old} is deprecated and will go; use {new}", err=True)


def on_stop_signals(stop: threading.Event, what: str) -> Callable[[], None]:
    """SIGINT/SIGTERM set `stop`; a second one raises KeyboardInterrupt. Returns a restore function.

    The shutdown convention of docs/architecture.md, Conventions. Outside the main thread (a test running a
    daemon as a thread) signals stay as they are.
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
