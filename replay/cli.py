"""`dslp-replay`: the replay buffer daemon and tools for its LMDB store."""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path
from typing import Annotated

import typer

from core.cli_support import (
    SetOpt,
    exit_on_errors,
    on_stop_signals,
    parse_sets,
    setup_logging,
    version_option,
    warn_deprecated,
)
from core.errors import ConfigError, ReplayError
from core.lifeline import exit_with_parent

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.split(":")[1].strip())
log = logging.getLogger(__name__)

ReplayOpt = Annotated[Path | None, typer.Option("--replay", help="the replay store (an LMDB directory)")]
OldStore = Annotated[Path | None, typer.Argument(hidden=True, show_default=False)]  # deprecated: --replay PATH
ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="config.toml: \\[replay], \\[bus]")]
Verbose = Annotated[bool, typer.Option("--verbose", "-v")]


@app.callback()
def _root(version: Annotated[bool, version_option("dslp-replay")] = False) -> None:
    """The replay buffer daemon and tools for its LMDB store."""


def _store(replay: Path | None, old: Path | None, old_spelling: str) -> Path:
    """The store path from --replay, or from its deprecated spelling (with a warning)."""
    if replay is not None and old is not None:
        raise ConfigError(f"the store is given twice (--replay and {old_spelling}); give only --replay PATH")
    if old is not None:
        warn_deprecated("dslp-replay", old_spelling, "--replay PATH")
        return old
    if replay is None:
        raise ConfigError("no replay store given: pass --replay PATH (an LMDB directory)")
    return replay


@app.command()
def serve(replay: Annotated[Path | None, typer.Option("--replay", help="the replay store to serve (created if "
                                                                       "missing)")] = None,
          path: Annotated[Path | None, typer.Option("--path", hidden=True)] = None,
          config: ConfigOpt = None, sets: SetOpt = None, verbose: Verbose = False) -> None:
    """Run the replay daemon: store samples from the bus, ack them, answer stats (until SIGTERM)."""
    setup_logging(verbose)
    exit_with_parent()  # started by an agent: end with it (core/lifeline.py)
    with exit_on_errors("dslp-replay"):
        path = _store(replay, path, "--path PATH")
        from core.bus import open_session
        from core.config import dump_toml, load
        from replay.config import ReplaySettings
        from replay.daemon import ReplayDaemon

        settings = load(ReplaySettings, config, parse_sets(sets))
        path.mkdir(parents=True, exist_ok=True)
        (path / "config.toml").write_text(dump_toml(settings))  # the resolved config, beside the store
        stop = threading.Event()
        restore = on_stop_signals(stop, "batch")
        try:
            with open_session(settings.bus) as session:
                ReplayDaemon(session, path, settings.replay).serve(stop)
        finally:
            restore()


@app.command()
def stats(replay: ReplayOpt = None, old: OldStore = None) -> None:
    """Print the store's counts, size, oldest and newest sample, per robot and region (JSON)."""
    with exit_on_errors("dslp-replay"):
        path = _store(replay, old, "the positional PATH")
        from replay.store import ReplayReader

        typer.echo(json.dumps(ReplayReader(path).stats(), indent=2))


@app.command()
def verify(replay: ReplayOpt = None, old: OldStore = None) -> None:
    """Scan the whole store: every record decodes, indexes and counts agree (exit 1 if not)."""
    with exit_on_errors("dslp-replay"):
        path = _store(replay, old, "the positional PATH")
        from replay.verify import verify as scan

        problems = scan(path)
        for line in problems:
            typer.echo(line)
        if problems:
            raise ReplayError(f"{path}: {len(problems)} problem(s) found")
        typer.echo(f"{path}: ok")


@app.command()
def export(out: Annotated[Path, typer.Option(help="directory for the .npz files")],
           replay: ReplayOpt = None, old: OldStore = None) -> None:
    """Write every stored sample to OUT as one .npz file each."""
    with exit_on_errors("dslp-replay"):
        path = _store(replay, old, "the positional PATH")
        from replay.npz import export_store
        from replay.store import ReplayReader

        typer.echo(f"exported {export_store(ReplayReader(path), out)} samples to {out}")


@app.command("import")
def import_(first: Annotated[Path, typer.Argument(metavar="SRC", help="directory of .npz files from export")],
            second: Annotated[Path | None, typer.Argument(hidden=True)] = None,
            replay: Annotated[Path | None, typer.Option("--replay", help="the replay store to append to (created "
                                                                         "if missing)")] = None,
            config: ConfigOpt = None) -> None:
    """Append the .npz samples in SRC to the store at --replay PATH; stop its daemon first."""
    with exit_on_errors("dslp-replay"):
        # the old form was `import PATH SRC`: with two positionals the first is the store
        path = _store(replay, first if second is not None else None, "the positional PATH")
        src = second if second is not None else first
        from core.config import load
        from replay.config import ReplaySettings
        from replay.npz import import_dir
        from replay.store import ReplayWriter

        writer = ReplayWriter(path, load(ReplaySettings, config).replay)
        try:
            stored, known = import_dir(writer, src)
        finally:
            writer.close()
        typer.echo(f"imported {stored} samples into {path} ({known} were already there)")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
