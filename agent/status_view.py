"""What `dslp-agent run` shows while it drives: a rich panel on a terminal, a compact log line every 10 s otherwise.

Both show one `RunProgress`: simulated time against the duration with an ETA, frames and dropped, distance, loop
closures, samples acked and pending, the learner's round, step and loss (from its log), the live model version,
inference rate and lag, and the GEO F1 against ground truth of the live lane map (scored every 30 s,
agent/eval/version_maps.py) or, before its first score, of the newest retired version's own map.
"""

from __future__ import annotations

import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.live import Live
from rich.table import Table

from agent.records import Status

log = logging.getLogger(__name__)

LINE_EVERY_S = 10.0  # a log line this often when the output is not a terminal
PANEL_EVERY_S = 1.0
_TAIL_BYTES = 16384  # the learner log's tail read for its newest progress line
# the learner's lines (learner/daemon.py): a step line during a round, one line per round at its end
_STEP = re.compile(r"round (\d+): step (\d+) of (\d+), loss ([-\d.naif]+)")
_ROUND = re.compile(r"round (\d+): (\d+) steps to step (\d+), loss ([-\d.naif]+).*?(?:-> published (v\d+))?$")
_REFUSED = re.compile(r"round (\d+) refused")


@dataclass(frozen=True, slots=True)
class LearnerProgress:
    """The learner child's newest line: the round it is in or ended, the global step and loss."""

    round: int
    step: int  # within the round while it trains, the global step once it ended
    steps: int | None  # the round's planned steps while it trains; None once it ended
    loss: float
    outcome: str  # "training", "published vN", "refused" or "ended"


@dataclass(frozen=True, slots=True)
class RunProgress:
    """One view of the run: the live loop's status plus the run's clock, the learner's log and the lane score."""

    status: Status
    sim_s: float
    duration_s: float | None
    loop_wall_s: float  # wall time since the frame loop started
    learner: LearnerProgress | None  # None without a learner child or before its first round
    lane_f1: tuple[str, float] | None  # (which map, GEO F1) of the newest map scored; None before one was
    has_truth: bool  # the source has ground-truth lanes to score against

    def eta_s(self) -> float | None:
        """Wall seconds left at the rate simulated time has advanced so far; None without a duration."""
        if self.duration_s is None or self.sim_s < 1.0:  # too early to tell
            return None
        return max(self.duration_s - self.sim_s, 0.0) * self.loop_wall_s / self.sim_s

    def fields(self) -> dict[str, str]:
        """Label -> text, the same for the panel and the line."""
        s = self.status
        lag = f", lag {s.inference_lag_s:.2f} s" if s.inference_lag_s is not None else ""
        return {
            "sim time": _sim_time(self.sim_s, self.duration_s, self.eta_s()),
            "frames": f"{s.source.frames} (dropped {s.source.dropped})",
            "distance": f"{s.distance_m:.0f} m",
            "loop closures": str(s.loop_closures),
            "samples": f"{s.samples} (acked {s.replay.acked}, pending {s.replay.pending})",
            "learner": _learner(s.learner.state, self.learner),
            "model": s.model_version + (f" ({len(s.versions_live)} versions live so far)"
                                        if len(s.versions_live) > 1 else ""),
            "inference": f"{s.inference_hz:.2f} Hz{lag}",
            "lane F1": _lane_f1(self.lane_f1, self.has_truth),
        }

    def line(self) -> str:
        """The compact one-line form."""
        return " | ".join(f"{k} {v}" for k, v in self.fields().items())


def read_learner_progress(log_path: Path) -> LearnerProgress | None:
    """The newest progress line in the learner's log; None when there is none (yet)."""
    try:
        with log_path.open("rb") as f:
            f.seek(max(f.seek(0, 2) - _TAIL_BYTES, 0))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if m := _STEP.search(line):
            return LearnerProgress(int(m[1]), int(m[2]), int(m[3]), float(m[4]), "training")
        if m := _ROUND.search(line):
            return LearnerProgress(int(m[1]), int(m[3]), None, float(m[4]),
                                   f"published {m[5]}" if m[5] else "ended")
        if m := _REFUSED.search(line):
            return LearnerProgress(int(m[1]), 0, None, float("nan"), "refused")
    return None


class NullView:
    """No live display (tests, library callers): every verb does nothing."""

    def due(self) -> bool:
        """Never."""
        return False

    def show(self, progress: RunProgress) -> None:
        """Nothing."""

    def close(self) -> None:
        """Nothing."""


class LineView(NullView):
    """Piped output: one log line every `every_s` of wall time."""

    def __init__(self, every_s: float = LINE_EVERY_S) -> None:
        self._every_s = every_s
        self._next = time.monotonic() + every_s

    def due(self) -> bool:
        """Whether the next line is due."""
        return time.monotonic() >= self._next

    def show(self, progress: RunProgress) -> None:
        """Log the line."""
        self._next = time.monotonic() + self._every_s
        log.info("%s", progress.line())


class PanelView(LineView):
    """A terminal: a rich Live panel on `console`, redrawn once a second; log lines scroll above it."""

    def __init__(self, console: Console) -> None:
        super().__init__(PANEL_EVERY_S)
        self._live = Live(Table(), console=console, refresh_per_second=2, transient=False)

    def show(self, progress: RunProgress) -> None:
        """Redraw the panel (the first call puts it up: a failed start-up leaves the terminal alone)."""
        self._next = time.monotonic() + self._every_s
        if not self._live.is_started:
            self._live.start()
        table = Table(title=f"dslp-agent {progress.status.robot_id}", show_header=False, title_justify="left")
        for name, value in progress.fields().items():
            table.add_row(name, value)
        self._live.update(table)

    def close(self) -> None:
        """Stop redrawing; the last panel stays on the screen."""
        if self._live.is_started:
            self._live.stop()


def make_status_view(console: Console | None) -> NullView:
    """`PanelView` on a terminal's console, else `LineView` (chosen once, by the CLI)."""
    return PanelView(console) if console is not None and console.is_terminal else LineView()


def _sim_time(sim_s: float, duration_s: float | None, eta_s: float | None) -> str:
    if duration_s is None:
        return f"{_clock(sim_s)} (until stopped)"
    pct = 100 * sim_s / duration_s if duration_s > 0 else 100.0
    eta = f", ETA {_clock(eta_s)}" if eta_s is not None else ""
    return f"{_clock(sim_s)} of {_clock(duration_s)} ({pct:.0f} %{eta})"


def _clock(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    return f"{m}:{s:02d}"


def _learner(state: str, progress: LearnerProgress | None) -> str:
    if progress is None:
        return f"{state}, no round yet" if state == "up" else state
    if progress.steps is not None:
        return f"{state}, round {progress.round} step {progress.step} of {progress.steps}, loss {progress.loss:.3f}"
    return f"{state}, round {progress.round} {progress.outcome} (step {progress.step}, loss {progress.loss:.3f})"


def _lane_f1(score: tuple[str, float] | None, has_truth: bool) -> str:
    if not has_truth:
        return "- (no ground truth)"
    if score is None:
        return "- (the live map is scored every 30 s)"
    return f"{score[1]:.3f} ({score[0]}, GEO)"
