"""The agent's frame loop: build the stages from their config sections, call them in order, shut down cleanly.

Stages slot in between the source and the bookkeeping (docs/architecture.md, "The agent, stage by stage"). The
loop only calls the `Source` protocol (agent/sources/base.py): it never asks which source it has.
SIGINT and SIGTERM set the shutdown Event; a second signal exits at once.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import multiprocessing as mp
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np
import psutil
import zenoh

from agent.config import AgentSettings
from agent.learner_link import LearnerLink, LearnerPlan
from agent.live.loop import LiveLoop
from agent.mapping import Mapping
from agent.records import MetricsLine, RunSummary, StageTiming
from agent.replay_link import ReplayLink
from agent.run_dir import MetricsLog, create_run_dir, write_json
from agent.slam.odometry_worker import OdometryProcess
from agent.sources.base import Source, reached
from agent.sources.factory import make_source
from agent.status_view import NullView, RunProgress
from agent.weights.watch import hmac_key_from_env
from core.bus import open_session, require_secure_bus
from core.cli_support import on_stop_signals
from core.errors import DslpError
from core.growable import Growable

log = logging.getLogger(__name__)

T = TypeVar("T")


class Timings:
    """Per-stage timings (ms) of the frames since the last flush, and of the whole run."""

    def __init__(self) -> None:
        self.window: dict[str, list[float]] = {}
        self.total: dict[str, Growable] = {}  # float32 arrays: a list of floats per frame grew RSS

    def add(self, timing_ms: dict[str, float]) -> None:
        """Record one frame's stage timings."""
        for k, v in timing_ms.items():
            self.window.setdefault(k, []).append(v)
            self.total.setdefault(k, Growable((), np.float32)).append(v)

    def flush(self) -> dict[str, float]:
        """Median ms per stage over the window, then start a new window."""
        out = {k: round(float(np.median(v)), 3) for k, v in self.window.items() if v}
        self.window = {}
        return out

    def summary(self) -> dict[str, StageTiming]:
        """Median and p95 per stage over the run."""
        return {k: StageTiming(round(float(np.median(v.view())), 3), round(float(np.percentile(v.view(), 95)), 3))
                for k, v in self.total.items() if len(v)}


_STALL_S = 0.5  # a frame that takes longer than this is logged with its stage times


@atexit.register  # after multiprocessing's own exit handler, so it runs first (atexit is last in, first out)
def _kill_children_left() -> None:
    """Children still alive at exit (a failed start-up built some) are killed: they ignore the SIGTERM that
    multiprocessing would send them (core/lifeline.py leave_group_signals_to_parent), and its join would hang."""
    for child in mp.active_children():
        child.kill()


@dataclass(frozen=True, slots=True)
class _Stages:
    """What `run_agent` built, in the order it was built."""

    source: Source
    frames: OdometryProcess  # the source's frames, registered in a child process
    metrics: MetricsLog
    session: zenoh.Session
    link: ReplayLink
    mapping: Mapping
    learners: LearnerLink
    live: LiveLoop
    view: NullView  # the live status display (agent/status_view.py)
    restore: Callable[[], None]  # the signal handlers from before


@dataclass
class _Progress:
    """What the frame loop has seen so far: stage timings, points per sweep, the sensor time reached."""

    timings: Timings = field(default_factory=Timings)
    points: Growable = field(default_factory=lambda: Growable((), np.int32))
    wall_start: float = field(default_factory=time.monotonic)
    sensor_s: float = 0.0
    rss_mib: _TreeRss = field(default_factory=lambda: _TreeRss())


def run_agent(settings: AgentSettings, *, out: Path | None, duration_s: float | None,
              weights: Path | None = None, learner: LearnerPlan | None = None,
              view: NullView | None = None) -> tuple[Path, RunSummary]:
    """Drive until `duration_s` of sensor time (or a signal, or the source's end); returns the run directory
    and the summary written to its summary.json. `view` shows the run's progress while it drives."""
    inference = settings.agent.inference  # an open bus beyond loopback: refused before anything starts
    require_secure_bus(settings.bus, hmac_key_from_env(inference.hmac_key_env), inference.hmac_key_env)
    run_dir = create_run_dir(out, settings)
    stop = threading.Event()
    stages = _build(settings, run_dir, stop, duration_s, weights, learner, view or NullView())
    progress = _Progress()
    error: str | None = None
    try:
        _drive(stages, progress, stop, duration_s)
    except Exception as e:  # recorded in the summary, then handled by the CLI
        error = str(e) if isinstance(e, DslpError) else f"{type(e).__name__}: {e}"
        raise
    finally:
        summary = _finish(stages, progress, stop, error)
        write_json(run_dir / "summary.json", summary.to_json())
    log.info("done: %s, %.1f s of sensor time -> %s", stages.source.counts().to_json(), progress.sensor_s, run_dir)
    return run_dir, summary


def _build(settings: AgentSettings, run_dir: Path, stop: threading.Event, duration_s: float | None,
           weights: Path | None, learner: LearnerPlan | None, view: NullView) -> _Stages:
    """Every stage from its own section. Until all are built, a failure closes what was built so far (the
    replay daemon and learner children with it, which would otherwise outlive the agent)."""
    restore = on_stop_signals(stop, "frame")
    with contextlib.ExitStack() as built:
        built.callback(restore)
        source = make_source(settings.agent, run_dir, settings.bus, stop, duration_s)
        built.callback(source.close)
        # each frame is registered in a child process as soon as the source has it, while the loop
        # is still busy with the frame before (agent/slam/odometry_worker.py)
        frames = OdometryProcess(settings.agent.odometry, source,
                                 is_last=lambda frame: reached(frame.stamp_ns, duration_s))
        built.callback(frames.close)
        metrics = MetricsLog(run_dir / "metrics.jsonl")
        built.callback(metrics.close)
        session = open_session(settings.bus)
        built.callback(session.close)
        link = ReplayLink(session, settings.bus, settings.replay, settings.agent.robot_id, run_dir)
        built.callback(link.close)
        mapping = Mapping(settings.agent, settings.agent.robot_id, link, run_dir, source.gt_lanes(),
                          first_seq=link.first_seq)
        learners = LearnerLink(session, learner, link.store_path, run_dir)
        built.callback(learners.close)
        live = LiveLoop(settings, session, run_dir, weights, stop, learners=learners, replay=link,
                        source_counts=source.counts, odometry_restarts=lambda: frames.restarts)
        built.pop_all()  # built: `_finish` takes over
    return _Stages(source, frames, metrics, session, link, mapping, learners, live, view, restore)


def _drive(stages: _Stages, progress: _Progress, stop: threading.Event, duration_s: float | None) -> None:
    """The frame loop, until the source ends, the duration is reached or `stop` is set."""
    for registered in stages.frames:
        # stage order (docs/architecture.md): odometry -> pose graph -> tracker -> BEV -> samples -> inference
        frame = registered.frame
        t0, c0 = time.monotonic(), time.thread_time()
        stage_s = stages.mapping.step(frame, registered)
        if stage_s:
            stages.live.step(frame, stages.mapping)
        if (took := time.monotonic() - t0) > _STALL_S:  # realtime frames are dropped meanwhile
            log.warning("frame %d took %.2f s: %s", frame.seq, took,
                        ", ".join(f"{k} {1e3 * v:.0f} ms" for k, v in stage_s.items()))
        # the loop's wall time against its own CPU time: the gap is time spent waiting for a core or the GIL
        loop_ms = {"loop": 1e3 * took, "loop_cpu": 1e3 * (time.thread_time() - c0)}
        progress.timings.add({**stages.source.timing_ms(), **{k: v * 1e3 for k, v in stage_s.items()}, **loop_ms})
        progress.points.append(len(frame.sweep.points))
        progress.sensor_s = frame.stamp_ns * 1e-9  # sensor clocks start at 0 (the sim's, KITTI's times.txt)
        if stages.metrics.due():
            stages.metrics.write(MetricsLine(round(time.monotonic() - progress.wall_start, 3),
                                             round(progress.sensor_s, 3), stages.source.counts(), progress.rss_mib(),
                                             progress.timings.flush()).to_json())
        if stages.view.due():
            stages.view.show(_run_progress(stages, progress, duration_s))
        if stop.is_set() or reached(frame.stamp_ns, duration_s):
            break


def _run_progress(stages: _Stages, progress: _Progress, duration_s: float | None) -> RunProgress:
    """What the status view shows: the live loop's status, the run's clock, the learner child's log, the lane F1."""
    return RunProgress(stages.live.status(stages.mapping), progress.sensor_s, duration_s,
                       time.monotonic() - progress.wall_start, stages.learners.progress(),
                       stages.live.version_maps.latest(),
                       stages.live.version_maps.has_truth)


class _Closing:
    """Runs close steps in order, each even when one before it failed; keeps the first error."""

    def __init__(self, error: str | None) -> None:
        self.error = error

    def run(self, name: str, close: Callable[[], T]) -> T | None:
        """`close()`'s result, or None when it raised (logged, and kept as the error unless one came first)."""
        try:
            return close()
        except Exception as e:
            log.exception("closing the %s failed; closing the rest", name)
            self.error = self.error or f"closing the {name} failed: {type(e).__name__}: {e}"
            return None


def _finish(stages: _Stages, progress: _Progress, stop: threading.Event, error: str | None) -> RunSummary:
    """Close every stage, then the summary. Each step runs even when one before it failed (a full disk failed
    poses.tum, and the threads and children that the later steps stop kept the agent from ever exiting)."""
    closing = _Closing(error or stages.live.inference.failure)  # a thread that ended the run says why
    closing.run("status view", stages.view.close)  # the last panel stays; the closing steps log below it
    closing.run("source", stages.frames.close)
    closing.run("source", stages.source.close)  # its zenoh session or simulator process
    closing.run("metrics", stages.metrics.close)
    closing.run("samples", stages.mapping.samples.close)  # the samples in the making go to the replay link
    mapping = closing.run("mapping stages", stages.mapping.finish)
    live = closing.run("live loop", lambda: stages.live.close(stages.mapping))
    learner = closing.run("learner", stages.learners.close)  # before the replay daemon it reads from
    replay = closing.run("replay link", stages.link.close)
    closing.run("bus", stages.session.close)
    closing.run("signals", stages.restore)
    points = progress.points.view()
    return RunSummary(
        source=stages.source.summary(), sim_time_s=round(progress.sensor_s, 3),
        wall_time_s=round(time.monotonic() - progress.wall_start, 3), rss_mib=progress.rss_mib(),
        points_per_sweep_median=int(np.median(points)) if len(points) else 0, timings=progress.timings.summary(),
        stopped_by="error" if closing.error else ("signal" if stop.is_set() else "duration"), error=closing.error,
        mapping=mapping, live=live, learner=learner, replay=replay,
        worker_restarts=stages.live.worker_restarts(stages.mapping))


class _TreeRss:
    """Resident memory of this process and its children (simulator, loop closure, replay daemon), MiB.

    The children are listed again only every `CHILDREN_EVERY_S`: listing them reads every process of the
    machine (psutil's ppid map), which at a metrics line a second cost the frame loop more than its tracker.
    """

    CHILDREN_EVERY_S = 30.0

    def __init__(self) -> None:
        self._me = psutil.Process()
        self._children: list[psutil.Process] = []
        self._listed_at = -float("inf")

    def __call__(self) -> float:
        if time.monotonic() - self._listed_at >= self.CHILDREN_EVERY_S:
            self._children, self._listed_at = self._me.children(recursive=True), time.monotonic()
        total = self._me.memory_info().rss
        for child in self._children:
            try:
                total += child.memory_info().rss
            except psutil.NoSuchProcess:  # gone since listed: listed again next time
                self._listed_at = -float("inf")
        return round(total / 2**20, 1)

