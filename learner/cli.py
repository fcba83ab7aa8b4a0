"""`dslp-learner`: trains the DSLP model continually from a replay store and publishes weights."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from core.cli_support import exit_on_errors, setup_logging
from core.lifeline import exit_with_parent

app = typer.Typer(add_completion=False, help=__doc__.split(":")[1].strip())


@app.command()
def learn(
    replay: Annotated[Path, typer.Option("--replay", help="the LMDB replay store to learn from (read-only)")],
    config: Annotated[Path | None, typer.Option("--config", "-c", help="config.toml (default: ./config.toml)")] = None,
    out: Annotated[Path, typer.Option(help="where weights/ and metrics.jsonl go")] = Path("learner_out"),
    device: Annotated[str, typer.Option(help="cpu | cuda")] = "cpu",
    steps: Annotated[int | None, typer.Option(help="with --exit: train this many steps, publish, exit")] = None,
    exit_after: Annotated[bool, typer.Option("--exit", help="one round of --steps, then exit (batch mode)")] = False,
    no_bus: Annotated[bool, typer.Option("--no-bus", help="do not announce on zenoh (offline training)")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Train whenever enough new samples arrived; publish versions that pass validation."""
    setup_logging(verbose)
    exit_with_parent()  # started by an agent: end with it (core/lifeline.py)
    with exit_on_errors("dslp-learner"):
        from learner.runner import run_learner

        run_learner(replay, config=config, out=out, device=device, steps=steps, exit_after=exit_after,
                    announce=not no_bus)


def main() -> None:
    """Console-script entry point (also under `torchrun`, which sets WORLD_SIZE and RANK)."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # agent and learner share cores (LIBRARIES.md 7)
    app()


if __name__ == "__main__":
    main()
