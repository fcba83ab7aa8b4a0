"""The simulator in its own process: same frames as in one process, drops counted, shutdown, errors."""

import os
import signal
import time

import numpy as np
import pytest

from agent.sources.sim.config import NetgenConfig, SimConfig, TrafficConfig
from agent.sources.sim.process import DEPTH, SimProcess
from agent.sources.sim.source import SimSource
from core.errors import SensorError
from replay import codec

CFG = SimConfig(world="grid", seed=5, pace="lockstep", netgen=NetgenConfig(grid_junctions=5),
                traffic=TrafficConfig(vehicles=40))


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    return tmp_path_factory.mktemp("worlds")


@pytest.mark.timeout(300)
def test_lockstep_frames_are_those_of_the_in_process_source_and_stop_at_the_duration(worlds, tmp_path) -> None:
    src = SimSource(CFG, worlds)
    try:
        expected = [codec.encode(src.next_frame()) for _ in range(6)]
    finally:
        src.close()
    proc = SimProcess(CFG, worlds, gt_dir=tmp_path / "gt", duration_s=0.6)
    try:
        got = [codec.encode(f) for f in proc]
    finally:
        proc.close()
    assert got == expected  # in order, bit for bit, and nothing after the 0.6 s frame
    assert (proc.stats.frames, proc.stats.dropped) == (6, 0)
    assert proc.info.world.name == "grid" and proc.info.net.lanes
    assert len((tmp_path / "gt" / "poses.tum").read_text().splitlines()) == 6


@pytest.mark.timeout(300)
def test_realtime_frames_the_agent_could_not_take_are_counted_as_dropped(worlds) -> None:
    proc = SimProcess(CFG.model_copy(update={"pace": "realtime", "driver_buffer_s": 0.5}), worlds)
    seqs = []
    try:
        for frame in proc:
            seqs.append(frame.seq)
            if len(seqs) == DEPTH + 8:
                break
            time.sleep(0.5)  # a consumer at 2 Hz behind a 10 Hz sensor: past the queue and buffer, frames are lost
        stats = proc.stats
    finally:
        proc.close()
    gaps = sum(b - a - 1 for a, b in zip(seqs, seqs[1:], strict=False)) + seqs[0]
    assert seqs == sorted(seqs) and gaps > 0
    assert stats.dropped == gaps and stats.frames == len(seqs)  # the stats sent with the last frame taken
    assert stats.late <= stats.dropped  # those lost at the handover; the others were never rendered


@pytest.mark.timeout(300)
def test_a_realtime_simulator_held_up_catches_up_within_its_driver_buffer(worlds) -> None:
    # the sleeps stand for the simulator starved of CPU: its frames wait, as in a driver's socket buffer.
    # A 3 s buffer leaves each stall ~1 s from the next threshold, so a render slowed by a busy machine
    # (CI beside other jobs) cannot push it over, as it did a 1 s buffer
    src = SimSource(CFG.model_copy(update={"pace": "realtime", "driver_buffer_s": 3.0}), worlds)
    try:
        seqs = [src.next_frame().seq]
        time.sleep(0.3)
        seqs += [src.next_frame().seq for _ in range(8)]
        assert seqs == list(range(9)) and src.stats.dropped == 0
        time.sleep(2.0)  # more than half the buffer behind: every other frame is dropped, one at a time
        more = [src.next_frame().seq for _ in range(6)]
        steps = np.diff([seqs[-1], *more])
        assert set(steps) == {1, 2} and src.stats.dropped == int((steps - 1).sum())
        time.sleep(5.0)  # beyond the buffer: the frames due more than 3.1 s ago are lost
        last = src.next_frame().seq
        assert last - more[-1] > 10
    finally:
        src.close()


@pytest.mark.timeout(300)
def test_capped_pacing_gives_the_lockstep_frames_never_ahead_of_the_wall_clock(worlds) -> None:
    src = SimSource(CFG, worlds)
    try:
        expected = [codec.encode(src.next_frame()) for _ in range(6)]
    finally:
        src.close()
    src = SimSource(CFG.model_copy(update={"pace": "capped"}), worlds)
    try:
        t0 = time.monotonic()  # frame 0 anchors the schedule at its call
        got = [codec.encode(src.next_frame()) for _ in range(6)]
        took = time.monotonic() - t0
        time.sleep(0.5)  # a consumer late by 5 frames: nothing is dropped and no burst follows
        t1 = time.monotonic()
        more = [src.next_frame().seq for _ in range(3)]
        after = time.monotonic() - t1
    finally:
        src.close()
    assert got == expected and src.stats.dropped == 0
    assert took >= 5 * 0.1 - 1e-3  # frame 5 waits for its sensor time, 0.5 s after frame 0: 10 Hz
    assert more == [6, 7, 8] and after >= 2 * 0.1 - 1e-3  # re-anchored at the late frame 6, then 10 Hz again


@pytest.mark.timeout(300)
def test_close_mid_run_stops_the_child(worlds) -> None:
    proc = SimProcess(CFG, worlds)
    frames = iter(proc)
    assert [next(frames).seq for _ in range(3)] == [0, 1, 2]
    proc.close()
    assert proc._worker.exitcode == 0


@pytest.mark.timeout(300)
def test_an_error_in_the_child_is_raised_with_its_message(worlds) -> None:
    with pytest.raises(SensorError, match="'no-such-world': not one of"):
        SimProcess(CFG.model_copy(update={"world": "no-such-world"}), worlds)


@pytest.mark.timeout(300)
def test_a_child_that_dies_silently_ends_the_iteration_with_an_error(worlds) -> None:
    proc = SimProcess(CFG, worlds)
    frames = iter(proc)
    next(frames)
    os.kill(proc._worker.pid, signal.SIGKILL)
    try:
        with pytest.raises(SensorError, match=r"exited \(code -9\)"):
            for _ in range(10):  # at most the frames already queued, then the error
                next(frames)
    finally:
        proc.close()
