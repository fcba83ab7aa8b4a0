"""`dslp-agent`: the robot process. Heavy modules are imported inside commands so `--help` is instant."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console

from core.cli_support import SetOpt, exit_on_errors, parse_sets, setup_logging, version_option
from core.config import default_config
from core.errors import ConfigError

if TYPE_CHECKING:
    from agent.records import RunSummary

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.split(".")[0])

ConfigOpt = Annotated[
    Path | None, typer.Option("--config", "-c", help="config.toml to read (default: ./config.toml if present)")
]


@app.callback()
def _root(version: Annotated[bool, version_option("dslp-agent")] = False) -> None:
    """The robot process: drive, map and learn."""


def parse_duration_s(text: str) -> float:
    """'90', '90s', '10m', '1h', '1h30m' -> seconds."""
    m = re.fullmatch(r"\s*(?:(\d+(?:\.\d+)?)h)?\s*(?:(\d+(?:\.\d+)?)m)?\s*(?:(\d+(?:\.\d+)?)s?)?\s*", text)
    if not text.strip() or m is None or not any(m.groups()):
        raise ConfigError(f"--duration {text!r}: use seconds or units, e.g. 30s, 10m, 1h30m")
    h, mins, s = (float(g) if g else 0.0 for g in m.groups())
    return h * 3600 + mins * 60 + s


def bag_flags(bag: Path | None, lidar_topic: str | None, detections_topic: str | None) -> dict[str, str | None]:
    """The config keys --bag and its topic flags set; the topics without --bag are an error."""
    if bag is None:
        if lidar_topic is not None or detections_topic is not None:
            raise typer.BadParameter("--lidar-topic and --detections-topic go with --bag")
        return {}
    return {"agent.source": "rosbag", "agent.rosbag.path": str(bag), "agent.rosbag.lidar_topic": lidar_topic,
            "agent.rosbag.detections_topic": detections_topic}


def kitti_flags(kitti: Path | None, sequence: str | None) -> dict[str, str]:
    """The config keys --kitti DIR --sequence NN set (DIR/sequences/NN, checked); one without the other is an error."""
    if kitti is None:
        if sequence is not None:
            raise typer.BadParameter("--sequence goes with --kitti")
        return {}
    if sequence is None:
        raise typer.BadParameter("--kitti needs --sequence NN (the folder DIR/sequences/NN)")
    from agent.sources.kitti import sequence_dir

    return {"agent.source": "kitti", "agent.kitti.sequence_dir": str(sequence_dir(kitti, sequence))}


@app.command()
def run(
    config: ConfigOpt = None,
    world: Annotated[str | None, typer.Option(help="grid | spider | random | helsinki | finland | adlershof | "
                                                    "PATH.net.xml\\[.gz] | PATH.osm\\[.pbf]; checked at start "
                                                    "(default: \\[agent.sim] world)")] = None,
    seed: Annotated[int | None, typer.Option(help="simulation seed (default: \\[agent.sim] seed)")] = None,
    duration: Annotated[str | None, typer.Option(
        help="simulated time to drive, e.g. 30s, 10m (default: until Ctrl-C)")] = None,
    out: Annotated[Path | None, typer.Option(help="run directory (default: runs/<timestamp>)")] = None,
    pace: Annotated[str | None, typer.Option(help="realtime | lockstep | capped (lockstep, never ahead of real "
                                                  "time); default: \\[agent.sim] pace")] = None,
    weights: Annotated[str | None, typer.Option(help="prior (the packaged pretrained net) | untrained | "
                                                     "vNNNNNN.safetensors or a learner's weights dir (its newest); "
                                                     "default: prior when one is packaged, else untrained")] = None,
    learner: Annotated[bool, typer.Option("--learner/--no-learner", help="start a learner child (DIR/learner/) "
                                                                         "when none answers on the bus")] = True,
    viz: Annotated[str | None, typer.Option(help="the rerun dashboard: off | save (DIR/recording.rrd) | serve "
                                                 "(a web viewer connects) | spawn (opens a viewer) | connect (to a "
                                                 "running viewer); default: \\[viz] rerun")] = None,
    viz_address: Annotated[str | None, typer.Option(help="serve: the address to bind; connect: the viewer's host "
                                                         "(default: \\[viz] address)")] = None,
    viz_port: Annotated[int | None, typer.Option(help="serve: the gRPC port to bind; connect/spawn: the viewer's "
                                                      "port (default: \\[viz] port)")] = None,
    bag: Annotated[Path | None, typer.Option(help="drive a recorded ROS 2 bag (directory, .db3, .mcap) or ROS 1 "
                                                 ".bag instead of the simulator (needs the ros extra)")] = None,
    lidar_topic: Annotated[str | None, typer.Option(help="with --bag: the PointCloud2 topic (default: the bag's "
                                                         "only one)")] = None,
    detections_topic: Annotated[str | None, typer.Option(help="with --bag: the vision_msgs/Detection3DArray topic "
                                                              "(default: the bag's only one, if any)")] = None,
    kitti: Annotated[Path | None, typer.Option(help="drive a KITTI odometry sequence instead of the simulator: the "
                                                   "dataset root (DIR/sequences/NN/velodyne/*.bin, times.txt; "
                                                   "optional DIR/poses/NN.txt)")] = None,
    sequence: Annotated[str | None, typer.Option(help="with --kitti: the sequence number, e.g. 00 or 7")] = None,
    sets: SetOpt = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Drive, map and learn; writes a run directory. Progress: a panel on a terminal, else a line every 10 s."""
    console = Console(stderr=True)  # the panel and the log lines share it (core/cli_support.py)
    setup_logging(verbose, console)
    flags = {"agent.sim.world": world, "agent.sim.seed": seed, "agent.sim.pace": pace, "viz.rerun": viz,
             "viz.address": viz_address, "viz.port": viz_port}
    flags |= bag_flags(bag, lidar_topic, detections_topic)
    if bag is not None and kitti is not None:
        raise typer.BadParameter("--bag and --kitti each replace the simulator: give one")
    with exit_on_errors("dslp-agent"):
        flags |= kitti_flags(kitti, sequence)
        overrides = parse_sets(sets) | {k: v for k, v in flags.items() if v is not None}
        from agent.config import load_agent_settings
        from agent.learner_link import LearnerPlan
        from agent.pipeline import run_agent
        from agent.status_view import make_status_view
        from agent.weights.prior import weights_choice

        path = default_config(config)
        settings = load_agent_settings(path, overrides)
        duration_s = parse_duration_s(duration) if duration is not None else None
        if settings.agent.source == "sim":  # before any child starts: a wrong --world fails here
            from agent.sources.sim.worlds import check_world

            check_world(settings.agent.sim.world)
        start = weights_choice(weights)
        # the learner child's rounds start from the weights the agent starts from (one lineage)
        plan = LearnerPlan(path, tuple(sets or ()), init=start) if learner else None
        run_dir, summary = run_agent(settings, out=out, duration_s=duration_s, weights=start, learner=plan,
                                     view=make_status_view(console))
        print_summary(summary, run_dir)
        if summary.stopped_by == "error":  # a thread or child that ended the run: not a success for scripts
            console.print(f"[red]the run ended on an error:[/] {summary.error} (summary.json `error`)")
            raise typer.Exit(1)


def print_summary(summary: RunSummary, run_dir: Path) -> None:
    """The end-of-run tables: driving, data, closures, model versions; lane-map quality per version."""
    from rich.table import Table

    run = Table(title=f"dslp-agent run -> {run_dir}", show_header=False)
    for name, value in _run_rows(summary).items():
        run.add_row(name, value)
    console = Console()
    console.print(run)
    by_version = summary.live.lane_map_by_version if summary.live is not None else ()
    if by_version:  # the first and the last version's own maps against ground truth (agent/eval/version_maps.py)
        picked = [("first", by_version[0])] + ([("last", by_version[-1])] if len(by_version) > 1 else [])
        lanes = Table("lane map vs GT", *(f"{label}: {e['version']}" for label, e in picked))
        lanes.add_row("inferences", *(str(e["inferences"]) for _, e in picked))
        lanes.add_row("area", *(f"{e['area_m2']:.0f} m²" for _, e in picked))
        lanes.add_row("GEO P/R/F1", *(_prf(e, "geo") for _, e in picked))
        lanes.add_row("TOPO P/R/F1", *(_prf(e, "topo") for _, e in picked))
        console.print(lanes)


def _run_rows(summary: RunSummary) -> dict[str, str]:
    """The run table; "-" for a stage whose close failed (the summary's `error` says why)."""
    mapping, live, replay, learner = summary.mapping, summary.live, summary.replay, summary.learner
    versions = [e["version"] for e in live.versions_live] if live is not None else []
    return {
        "simulated / wall time": f"{summary.sim_time_s:.1f} s / {summary.wall_time_s:.1f} s",
        "frames (dropped)": f"{summary.frames} ({summary.source.dropped_frames})",
        "distance driven": f"{mapping.distance_m:.1f} m" if mapping is not None else "-",
        "samples (unacked)": (f"{mapping.samples if mapping is not None else '-'} "
                              f"({replay.samples_unacked if replay is not None else '-'})"),
        "loop closures": str(mapping.loop_closures_accepted) if mapping is not None else "-",
        "model versions live": " -> ".join(str(v) for v in versions) or "-",
        "learner": learner.state.state if learner is not None else "-",
    }


def _prf(entry: dict, kind: str) -> str:
    values = (entry.get(f"{kind}_{k}") for k in ("precision", "recall", "f1"))
    return "/".join("-" if v is None else f"{v:.3f}" for v in values)


@app.command("check-config")
def check_config(config: ConfigOpt = None, sets: SetOpt = None) -> None:
    """Print the resolved configuration (defaults merged with the file and --set) and exit."""
    with exit_on_errors("dslp-agent"):
        from agent.config import load_agent_settings
        from core.config import dump_toml

        typer.echo(dump_toml(load_agent_settings(default_config(config), parse_sets(sets))), nl=False)


def main() -> None:
    """Console-script entry point."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads (docs/libraries.md §7)
    # OpenCV's own pool (read when cv2 loads; the spawned children inherit it): on 2 cores shared by the
    # simulator, the odometry and the frame loop its second thread only adds CPU time to the warps
    os.environ.setdefault("OPENCV_FOR_THREADS_NUM", "1")
    app()


if __name__ == "__main__":
    main()
