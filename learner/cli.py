"""`dslp-learner`: trains the DSLP model continually from a replay store and publishes weights."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from core.cli_support import SetOpt, exit_on_errors, parse_sets, setup_logging, version_option
from core.lifeline import exit_with_parent

app = typer.Typer(add_completion=False, help=__doc__.split(":")[1].strip())


@app.command()
def learn(
    replay: Annotated[Path, typer.Option("--replay", help="the LMDB replay store to learn from (read-only)")],
    config: Annotated[Path | None, typer.Option("--config", "-c", help="config.toml (default: ./config.toml)")] = None,
    out: Annotated[Path, typer.Option(help="where weights/ and metrics.jsonl go")] = Path("learner_out"),
    device: Annotated[str, typer.Option(help="cpu | cuda (under torchrun: GPU LOCAL_RANK per rank)")] = "cpu",
    steps: Annotated[int | None, typer.Option(
        help="stop after this many training steps in all (default: train until stopped); with --exit, the length "
             "of the one round (default: \\[learner] first_round_steps for a new learner, else "
             "steps_per_round)")] = None,
    exit_after: Annotated[bool, typer.Option(
        "--exit", help="train one round now, publish it if it passes validation, then exit (batch mode)")] = False,
    no_bus: Annotated[bool, typer.Option("--no-bus", help="do not announce on zenoh (offline training)")] = False,
    init: Annotated[str | None, typer.Option(
        help="prior (the packaged pretrained net) | a vNNNNNN.safetensors or weights dir: the first version of a "
             "new learner (ignored once OUT/weights holds one); default: an untrained net")] = None,
    sets: SetOpt = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
    version: Annotated[bool, version_option("dslp-learner")] = False,
) -> None:
    """Train whenever enough new samples arrived; publish versions that pass validation."""
    setup_logging(verbose)
    exit_with_parent()  # started by an agent: end with it (core/lifeline.py)
    with exit_on_errors("dslp-learner"):
        from learner.runner import run_learner

        run_learner(replay, config=config, out=out, device=device, steps=steps, exit_after=exit_after,
                    announce=not no_bus, overrides=parse_sets(sets), init=init)


def main() -> None:
    """Console-script entry point (also under `torchrun`, which sets WORLD_SIZE and RANK)."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # agent and learner share cores (docs/libraries.md §7)
    app()


if __name__ == "__main__":
    main()
