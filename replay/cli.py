"""`dslp-replay`: the replay buffer daemon and tools for its LMDB store."""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path
from typing import Annotated

import typer

from core.cli_support import exit_on_errors, on_stop_signals, setup_logging
from core.errors import ReplayError
from core.lifeline import exit_with_parent

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.split(":")[1].strip())
log = logging.getLogger(__name__)

StorePath = Annotated[Path, typer.Argument(help="the replay store (an LMDB directory)")]
ConfigOpt = Annotated[Path | None, typer.Option("--config", "-c", help="config.toml: [replay], [bus]")]
Verbose = Annotated[bool, typer.Option("--verbose", "-v")]


@app.callback()
def _root() -> None:
    """The replay buffer daemon and tools for its LMDB store."""


@app.command()
def serve(path: Annotated[Path, typer.Option(help="the replay store to serve (created if missing)")],
          config: ConfigOpt = None, verbose: Verbose = False) -> None:
    """Run the replay daemon: store samples from the bus, ack them, answer stats (until SIGTERM)."""
    setup_logging(verbose)
    exit_with_parent()  # started by an agent: end with it (core/lifeline.py)
    with exit_on_errors("dslp-replay"):
        from core.bus import open_session
        from core.config import dump_toml, load
        from replay.config import ReplaySettings
        from replay.daemon import ReplayDaemon

        settings = load(ReplaySettings, config)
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
def stats(path: StorePath) -> None:
    """Print the store's counts, size, oldest and newest sample, per robot and region (JSON)."""
    with exit_on_errors("dslp-replay"):
        from replay.store import ReplayReader

        typer.echo(json.dumps(ReplayReader(path).stats(), indent=2))


@app.command()
def verify(path: StorePath) -> None:
    """Scan the whole store: every record decodes, indexes and counts agree (exit 1 if not)."""
    with exit_on_errors("dslp-replay"):
        from replay.verify import verify as scan

        problems = scan(path)
        for line in problems:
            typer.echo(line)
        if problems:
            raise ReplayError(f"{path}: {len(problems)} problem(s) found")
        typer.echo(f"{path}: ok")


@app.command()
def export(path: StorePath, out: Annotated[Path, typer.Option(help="directory for the .npz files")]) -> None:
    """Write every stored sample to OUT as one .npz file each."""
    with exit_on_errors("dslp-replay"):
        from replay.npz import export_store
        from replay.store import ReplayReader

        typer.echo(f"exported {export_store(ReplayReader(path), out)} samples to {out}")


@app.command("import")
def import_(path: StorePath, src: Annotated[Path, typer.Argument(help="directory of .npz files from export")],
            config: ConfigOpt = None) -> None:
    """Append the .npz samples in SRC to the store at PATH (created if missing); stop its daemon first."""
    with exit_on_errors("dslp-replay"):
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
