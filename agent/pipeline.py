"""The agent's frame loop: build the stages from their config sections, call them in order, shut down cleanly.

Stages slot in between the source and the bookkeeping (DESIGN.md "The agent, stage by stage").
SIGINT and SIGTERM set the shutdown Event; a second signal exits at once.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import multiprocessing as mp
import threading
import time
from pathlib import Path

import numpy as np
import psutil

from agent.config import AgentSettings
from agent.eval.gt_lanes import GroundTruthLanes
from agent.learner_link import LearnerLink, LearnerPlan
from agent.live.loop import LiveLoop
from agent.mapping import Frontend
from agent.replay_link import ReplayLink
from agent.run_dir import MetricsLog, create_run_dir, write_json
from agent.slam.odometry_worker import OdometryProcess
from agent.sources.kitti import KittiSource
from agent.sources.sim.process import SimProcess, reached
from agent.sources.zenoh import ZenohSource
from core.bus import open_session
from core.cli_support import on_stop_signals
from core.config import BusConfig
from core.errors import DslpError
from core.growable import Growable
from replay.schema import Frame

log = logging.getLogger(__name__)


def default_cache_dir(configured: str) -> Path:
    """Where built worlds are cached."""
    return Path(configured).expanduser() if configured else Path.home() / ".cache" / "dslp" / "worlds"


class Timings:
    """Per-stage timings (ms) of the frames since the last flush, and of the whole run."""

    def __init__(self) -> None:
        self.window: dict[str, list[float]] = {}
        self.total: dict[str, Growable] = {}  # float32 arrays: a list of floats per frame grew RSS (issue 3)

    def add(self, timing_ms: dict[str, float]) -> None:
        """Record one frame's stage timings."""
        for k, v in timing_ms.items():
            self.window.setdefault(k, []).append(v)
            self.total.setdefault(k, Growable((), np.float32)).append(v)

    def flush(self) -> dict[str, float]:
        """Medians of the window, then start a new window."""
        out = {f"{k}_ms": round(float(np.median(v)), 3) for k, v in self.window.items() if v}
        self.window = {}
        return out

    def summary(self) -> dict[str, dict[str, float]]:
        """Median and p95 per stage over the run."""
        return {k: {"median_ms": round(float(np.median(v.view())), 3),
                    "p95_ms": round(float(np.percentile(v.view(), 95)), 3)} for k, v in self.total.items() if len(v)}


_STALL_S = 0.5  # a frame that takes longer than this is logged with its stage times


@atexit.register  # after multiprocessing's own exit handler, so it runs first (atexit is last in, first out)
def _kill_children_left() -> None:
    """Children still alive at exit (a failed start-up built some) are killed: they ignore the SIGTERM that
    multiprocessing would send them (core/lifeline.py leave_group_signals_to_parent), and its join would hang."""
    for child in mp.active_children():
        child.kill()


def run_agent(settings: AgentSettings, *, out: Path | None, duration_s: float | None,
              weights: Path | None = None, learner: LearnerPlan | None = None) -> Path:
    """Drive until `duration_s` of sensor time (or a signal, or the source's end); returns the run directory."""
    run_dir = create_run_dir(out, settings)
    stop = threading.Event()
    # Until everything is built, a failure closes what was built so far (the replay daemon and learner children
    # with it, which would otherwise outlive the agent); after that the `finally` below closes all, in order.
    restore = on_stop_signals(stop, "frame")
    with contextlib.ExitStack() as built:
        built.callback(restore)
        source = _make_source(settings.agent, run_dir, settings.bus, stop, duration_s)
        built.callback(_close, source)

        def is_last(frame: Frame) -> bool:
            return reached(frame.stamp_ns, duration_s)

        # each frame is registered in a child process as soon as the source has it, while the loop
        # below is still busy with the frame before (agent/slam/odometry_worker.py, issue 3)
        frames = OdometryProcess(settings.agent.odometry, source, is_last=is_last)
        built.callback(frames.close)
        metrics = MetricsLog(run_dir / "metrics.jsonl")
        built.callback(metrics.close)
        lanes = (GroundTruthLanes(source.info.net, source.info.T_world_net) if isinstance(source, SimProcess)
                 else source.lanes if isinstance(source, ZenohSource) else None)
        session = open_session(settings.bus)
        built.callback(session.close)
        link = ReplayLink(session, settings.bus, settings.replay, settings.agent.robot_id, run_dir)
        built.callback(link.close)
        frontend = Frontend(settings.agent, settings.agent.robot_id, link, run_dir, lanes, first_seq=link.first_seq)
        learners = LearnerLink(session, learner, link.store_path, run_dir)
        built.callback(learners.close)
        live = LiveLoop(settings, session, run_dir, weights, stop, learners=learners, replay=link,
                        source_counts=lambda: _source_counts(source))
        built.pop_all()  # built: the `finally` below takes over
    slam: dict = {}
    timings = Timings()
    points = Growable((), np.int32)
    wall_start = time.monotonic()
    sensor_s = 0.0
    error: str | None = None
    try:
        for registered in frames:
            # stage order (DESIGN.md): odometry -> pose graph -> tracker -> BEV -> samples -> inference
            frame = registered.frame
            t0, c0 = time.monotonic(), time.thread_time()
            stage_s = frontend.step(frame, registered)
            if stage_s:
                live.step(frame, frontend)
            if (took := time.monotonic() - t0) > _STALL_S:  # realtime frames are dropped meanwhile (issue 3)
                log.warning("frame %d took %.2f s: %s", frame.seq, took,
                            ", ".join(f"{k} {1e3 * v:.0f} ms" for k, v in stage_s.items()))
            # the loop's wall time against its own CPU time: the gap is time spent waiting for a core or the GIL
            loop_ms = {"loop": 1e3 * took, "loop_cpu": 1e3 * (time.thread_time() - c0)}
            timings.add({**_source_timing_ms(source), **{k: v * 1e3 for k, v in stage_s.items()}, **loop_ms})
            points.append(len(frame.sweep.points))
            sensor_s = frame.stamp_ns * 1e-9  # sensor clocks start at 0 (the sim's, KITTI's times.txt)
            if metrics.due():
                metrics.write({"wall_s": round(time.monotonic() - wall_start, 3), "sim_s": round(sensor_s, 3),
                               **_source_counts(source), "rss_mib": _rss_mib(), **timings.flush()})
            if stop.is_set() or is_last(frame):
                break
    except Exception as e:  # recorded in the summary, then handled by the CLI
        error = str(e) if isinstance(e, DslpError) else f"{type(e).__name__}: {e}"
        raise
    finally:
        # in this order, each step even when one before it failed (a full disk failed poses.tum, and the
        # threads and children that the later steps stop kept the agent from ever exiting)
        steps = (("source", frames.close), ("source", lambda: _close(source)), ("metrics", metrics.close),
                 ("samples", frontend.samples.close),  # the samples in the making go to the replay link
                 ("front end", frontend.finish), ("live loop", lambda: live.close(frontend)),
                 ("learner", learners.close),  # before the replay daemon it reads from
                 ("replay link", link.close), ("bus", session.close), ("signals", restore))
        for name, close in steps:
            try:
                slam |= close() or {}
            except Exception as e:
                log.exception("closing the %s failed; closing the rest", name)
                error = error or f"closing the {name} failed: {type(e).__name__}: {e}"
        write_json(run_dir / "summary.json", {
            **_source_summary(source, settings.agent), "sim_time_s": round(sensor_s, 3),
            "wall_time_s": round(time.monotonic() - wall_start, 3), "rss_mib": _rss_mib(),
            "points_per_sweep_median": int(np.median(points.view())) if len(points) else 0,
            "timings": timings.summary(),
            "stopped_by": "error" if error else ("signal" if stop.is_set() else "duration"), "error": error,
            **slam,
        })
    log.info("done: %s, %.1f s of sensor time -> %s", _source_counts(source), sensor_s, run_dir)
    return run_dir


def _make_source(cfg, run_dir: Path, bus: BusConfig, stop: threading.Event,
                 duration_s: float | None) -> SimProcess | KittiSource | ZenohSource:
    """`[agent] source`: the simulated world (default), a KITTI-layout sequence or a robot on zenoh."""
    if cfg.source == "kitti":
        log.info("run directory %s; KITTI sequence %s", run_dir, cfg.kitti.sequence_dir)
        return KittiSource(cfg.kitti)
    if cfg.source == "zenoh":
        log.info("run directory %s; robot %s on zenoh", run_dir, cfg.robot_id)
        return ZenohSource(cfg.zenoh_source, cfg.robot_id, bus, stop, gt_dir=run_dir / "gt")
    sim = cfg.sim
    log.info("run directory %s; world %s, seed %d, %s pacing", run_dir, sim.world, sim.seed, sim.pace)
    return SimProcess(sim, default_cache_dir(sim.cache_dir), gt_dir=run_dir / "gt", duration_s=duration_s)


def _source_timing_ms(source) -> dict[str, float]:
    return dict(source.stats.timing_ms) if isinstance(source, SimProcess) else {}


def _source_counts(source) -> dict[str, int]:
    if isinstance(source, ZenohSource):
        return source.counts()
    if isinstance(source, SimProcess):
        return {"frames": source.stats.frames, "dropped": source.stats.dropped, "points": source.stats.points_last}
    return {}


def _close(source) -> None:
    if isinstance(source, ZenohSource | SimProcess):
        source.close()  # its zenoh session or simulator process; the reader thread is the OdometryProcess feeder


def _source_summary(source, cfg) -> dict:
    """The summary entries that describe the source."""
    if isinstance(source, ZenohSource):
        return source.summary()
    if not isinstance(source, SimProcess):
        return {"source": "kitti", "sequence_dir": cfg.kitti.sequence_dir, "frames": len(source),
                "dropped_frames": 0}
    info = source.info
    return {"source": "sim", "world": info.world.name, "world_key": info.world.key, "seed": cfg.sim.seed,
            "pace": cfg.sim.pace, "frames": source.stats.frames, "dropped_frames": source.stats.dropped,
            "dropped_frames_at_handover": source.stats.late,
            "ego_loop_m": round(info.ego_loop_m, 1), "gt_lanes": len(info.net.lanes), "buildings": info.buildings}


def _rss_mib() -> float:
    """Resident memory of this process and its children (simulator, loop closure, replay daemon), MiB."""
    me = psutil.Process()
    total = me.memory_info().rss
    for child in me.children(recursive=True):
        try:
            total += child.memory_info().rss
        except psutil.NoSuchProcess:
            continue
    return round(total / 2**20, 1)
