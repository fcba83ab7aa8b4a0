"""`dslp-agent`: the robot process. Heavy modules are imported inside commands so `--help` is instant."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

import typer

from replay.cliutil import exit_on_errors, setup_logging
from replay.config import default_config
from replay.errors import ConfigError

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.split(".")[0])

ConfigOpt = Annotated[
    Path | None, typer.Option("--config", "-c", help="config.toml to read (default: ./config.toml if present)")
]


def parse_duration_s(text: str) -> float:
    """'90', '90s', '10m', '1h', '1h30m' -> seconds."""
    m = re.fullmatch(r"\s*(?:(\d+(?:\.\d+)?)h)?\s*(?:(\d+(?:\.\d+)?)m)?\s*(?:(\d+(?:\.\d+)?)s?)?\s*", text)
    if not text.strip() or m is None or not any(m.groups()):
        raise ConfigError(f"--duration {text!r}: use seconds or units, e.g. 30s, 10m, 1h30m")
    h, mins, s = (float(g) if g else 0.0 for g in m.groups())
    return h * 3600 + mins * 60 + s


@app.command()
def run(
    config: ConfigOpt = None,
    world: Annotated[str | None, typer.Option(help="grid | spider | random | helsinki | finland | adlershof | "
                                                    "PATH.net.xml[.gz] | PATH.osm[.pbf]")] = None,
    seed: Annotated[int | None, typer.Option(help="simulation seed (default: [agent.sim] seed)")] = None,
    duration: Annotated[str | None, typer.Option(
        help="simulated time to drive, e.g. 30s, 10m (default: until Ctrl-C)")] = None,
    out: Annotated[Path | None, typer.Option(help="run directory (default: runs/<timestamp>)")] = None,
    pace: Annotated[str | None, typer.Option(help="realtime | lockstep (default: [agent.sim] pace)")] = None,
    weights: Annotated[Path | None, typer.Option(help="vNNNNNN.safetensors or a learner's weights dir (its newest); "
                                                      "default: an untrained net")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Drive, map and learn; writes a run directory."""
    setup_logging(verbose)
    overrides = {k: v for k, v in {"agent.sim.world": world, "agent.sim.seed": seed, "agent.sim.pace": pace}.items()
                 if v is not None}
    with exit_on_errors("dslp-agent"):
        from agent.config import load_agent_settings
        from agent.pipeline import run_agent

        settings = load_agent_settings(default_config(config), overrides)
        duration_s = parse_duration_s(duration) if duration is not None else None
        run_agent(settings, out=out, duration_s=duration_s, weights=weights)


@app.command("check-config")
def check_config(config: ConfigOpt = None) -> None:
    """Print the resolved configuration (defaults merged with the file) and exit."""
    with exit_on_errors("dslp-agent"):
        from agent.config import load_agent_settings
        from replay.config import dump_toml

        typer.echo(dump_toml(load_agent_settings(default_config(config))), nl=False)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()
