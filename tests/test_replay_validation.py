"""Samples that decode and make no sense are refused before anything is stored, counted by reason; verify finds them."""

import dataclasses
import json

import numpy as np
import pytest
import zenoh
from replay_support import make_sample, start_daemon, stop, wait_for

from core.errors import ReplayError, SampleError
from replay import codec
from replay.client import ReplayClient
from replay.config import ReplayConfig
from replay.daemon import MAX_SEQ_JUMP
from replay.launcher import daemon_alive
from replay.schema import REPLAY_SAMPLES, REPLAY_STATS, Trajectory, key
from replay.store import Encoded, ReplayReader, ReplayWriter
from replay.validate import refusal
from replay.verify import verify

pytestmark = pytest.mark.timeout(120)

FAST = ReplayConfig(resend_after_s=0.5)
BLOCK = zenoh.CongestionControl.BLOCK


def poisoned(kind: str, seq: int = 0):
    """A sample of r1 broken in one way."""
    s = make_sample("r1", seq)
    tr = s.trajectories[0]
    pose = np.eye(4)
    match kind:
        case "nan_pose":
            pose[0, 3] = np.nan
            return dataclasses.replace(s, T_world_sample=pose)
        case "inf_pose":
            pose[1, 1] = np.inf
            return dataclasses.replace(s, T_world_sample=pose)
        case "sheared_pose":
            pose[0, 1] = 0.7
            return dataclasses.replace(s, T_world_sample=pose)
        case "negative_stamp":
            return dataclasses.replace(s, stamp_ns=-5)
        case "negative_resolution":
            return dataclasses.replace(s, resolution_m=-0.2)
        case "nan_resolution":
            return dataclasses.replace(s, resolution_m=float("nan"))
        case "zero_resolution":
            return dataclasses.replace(s, resolution_m=0.0)
        case "layers_disagree":
            return dataclasses.replace(s, full=s.full[:, :8, :8].copy())
        case "counts_disagree":
            return dataclasses.replace(s, present_count=s.present_count[:8].copy())
        case "not_square":
            return dataclasses.replace(s, present=s.present[:, :, :8].copy())
        case "zero_size":
            z = np.zeros((9, 0, 0), np.uint8)
            return dataclasses.replace(s, present=z, full=z, present_count=z[0], full_count=z[0],
                                       static_vehicles=z[0])
        case "trajectory_lengths":
            return dataclasses.replace(s, trajectories=(dataclasses.replace(tr, t_s=tr.t_s[:2].copy()),))
        case "empty_trajectory":
            e = np.zeros(0, np.float32)
            return dataclasses.replace(s, trajectories=(Trajectory(1, "car", np.zeros((0, 2), np.float32), e, e),))
        case "nan_trajectory":
            xy = tr.xy_m.copy()
            xy[1, 0] = np.nan
            return dataclasses.replace(s, trajectories=(dataclasses.replace(tr, xy_m=xy),))
        case "robot_newline":
            return dataclasses.replace(s, robot_id="r1\n")
        case "region_600":
            return dataclasses.replace(s, region="x" * 600)
        case "region_nul":
            return dataclasses.replace(s, region="a\0b")
        case "label_newline":
            return dataclasses.replace(s, trajectories=(dataclasses.replace(tr, label="car\n"),))
    raise AssertionError(kind)


REASONS = {
    "nan_pose": "non_finite", "inf_pose": "non_finite", "sheared_pose": "bad_pose", "negative_stamp": "non_finite",
    "negative_resolution": "bad_resolution", "nan_resolution": "bad_resolution", "zero_resolution": "bad_resolution",
    "layers_disagree": "bad_shape", "counts_disagree": "bad_shape", "not_square": "bad_shape", "zero_size": "empty",
    "trajectory_lengths": "bad_shape", "empty_trajectory": "empty", "nan_trajectory": "non_finite",
    "robot_newline": "bad_id", "region_600": "bad_id", "region_nul": "bad_id", "label_newline": "bad_id",
}


@pytest.mark.parametrize("kind", sorted(REASONS))
def test_a_sample_that_makes_no_sense_is_refused_with_its_reason(kind) -> None:
    blob = codec.encode(poisoned(kind))  # it decodes: only the rules across fields refuse it
    with pytest.raises(SampleError) as e:
        Encoded.parse(blob)
    assert e.value.reason == REASONS[kind]


def test_a_sensible_sample_passes() -> None:
    assert refusal(make_sample("r1", 3, region="run0/3_-1")) is None
    assert Encoded.parse(codec.encode(make_sample("r1", 3))).seq == 3


def test_a_key_over_lmdbs_limit_is_the_samples_fault_not_a_full_disk(tmp_path) -> None:
    writer = ReplayWriter(tmp_path / "store", ReplayConfig())
    try:
        with pytest.raises(SampleError) as e:  # MDB_BAD_VALSIZE, not a ReplayError the daemon takes for the disk
            writer.append([Encoded.of(make_sample("r1", 0, region="x" * 600))])
        assert not isinstance(e.value, ReplayError) and e.value.reason == "bad_key"
        assert writer.append([Encoded.of(make_sample("r1", 1))]) == [True]  # the store is still sound
    finally:
        writer.close()
    assert verify(tmp_path / "store") == []


def test_verify_reports_samples_an_older_daemon_stored(tmp_path) -> None:
    writer = ReplayWriter(tmp_path, ReplayConfig())
    writer.append([Encoded.of(poisoned("nan_pose", 0)), Encoded.of(poisoned("layers_disagree", 1)),
                   Encoded.of(make_sample("r1", 2))])  # Encoded.of does not check: as a store from before the rules
    writer.close()
    problems = verify(tmp_path)
    assert len(problems) == 2
    assert "(non_finite)" in problems[0] and "(bad_shape)" in problems[1]


def stats(session) -> dict:
    replies = [r.ok for r in session.get(REPLAY_STATS, timeout=5.0) if r.ok is not None]
    assert len(replies) == 1
    return json.loads(replies[0].payload.to_string())


def test_the_daemon_refuses_each_by_reason_and_acks_the_good_ones_in_the_same_batches(tmp_path, bus, session) -> None:
    proc = start_daemon(tmp_path / "store", bus)
    client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", FAST)
    try:
        wait_for(lambda: daemon_alive(session, 0.2), what="the daemon")
        where = key(REPLAY_SAMPLES, robot="r1")
        for i in range(20):  # a flood of 600-char region keys interleaved with a robot's good samples
            session.put(where, codec.encode(poisoned("region_600", 1000 + i)), congestion_control=BLOCK)
            client.send(make_sample("r1", i))
        for kind in ("nan_pose", "layers_disagree", "zero_size", "nan_resolution"):
            session.put(where, codec.encode(poisoned(kind, 2000)), congestion_control=BLOCK)
        wait_for(lambda: client.pending == 0, timeout_s=10.0, what="acks for every good sample")
        wait_for(lambda: sum(stats(session)["bad_messages"].values()) == 24, what="24 refusals")
        st = stats(session)
        assert st["bad_messages"] == {"bad_id": 20, "non_finite": 1, "bad_shape": 1, "empty": 1, "bad_resolution": 1}
        assert st["disk_full"] == "" and st["count"] == 20
    finally:
        client.close()
        assert stop(proc) == 0
    assert verify(tmp_path / "store") == []


def test_a_forged_huge_seq_does_not_move_the_robots_resume(tmp_path, bus, session) -> None:
    proc = start_daemon(tmp_path / "store", bus)
    try:
        wait_for(lambda: daemon_alive(session, 0.2), what="the daemon")
        client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", FAST)
        client.send(make_sample("r1", 0))
        wait_for(lambda: client.acked == 1, what="the robot's first ack")
        client.close()
        for seq in (2**63 - 1, MAX_SEQ_JUMP + 1):
            forged = dataclasses.replace(make_sample("r1", 1), seq=seq)
            session.put(key(REPLAY_SAMPLES, robot="r1"), codec.encode(forged), congestion_control=BLOCK)
        wait_for(lambda: stats(session)["bad_messages"].get("seq_jump") == 2, what="both forged seqs refused")
        assert stats(session)["robots"]["r1"]["max_seq"] == 0
        again = ReplayClient(session, "r1", tmp_path / "spool.lmdb", FAST)  # the next run, same spool
        fresh = ReplayClient(session, "r1", tmp_path / "new_spool.lmdb", FAST)  # a new spool asks the daemon
        assert again.resume_seq() == 1 and fresh.resume_seq() == 1
        again.close()
        fresh.close()
    finally:
        assert stop(proc) == 0


def test_a_duplicate_seq_with_other_bytes_is_a_conflict_not_acked(tmp_path, bus, session) -> None:
    proc = start_daemon(tmp_path / "store", bus)
    try:
        wait_for(lambda: daemon_alive(session, 0.2), what="the daemon")
        forged = dataclasses.replace(make_sample("r1", 0), stamp_ns=123)  # a peer's (r1, 0) stored first
        session.put(key(REPLAY_SAMPLES, robot="r1"), codec.encode(forged), congestion_control=BLOCK)
        wait_for(lambda: stats(session)["count"] == 1, what="the forged sample stored")
        client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", FAST)
        client.send(make_sample("r1", 0))
        client.send(make_sample("r1", 1))
        wait_for(lambda: client.acked == 1, what="the ack of (r1, 1)")
        wait_for(lambda: stats(session)["conflicts"] >= 2, what="the re-sent (r1, 0) refused again")
        assert client.pending == 1 and client.acked == 1  # (r1, 0) stays spooled, never acked as stored
        assert stats(session)["bad_messages"]["conflict"] >= 2
        client.close()
    finally:
        assert stop(proc) == 0
    assert ReplayReader(tmp_path / "store").load("r1", 0).stamp_ns == 123


def test_the_learner_skips_and_counts_a_poisoned_sample(tmp_path) -> None:
    from learner.config import LearnerConfig
    from learner.dataset import AlphaIbMean, validation_examples
    from learner.labels import LabelMaker

    cfg = LearnerConfig()
    writer = ReplayWriter(tmp_path, ReplayConfig())  # a store from before the daemon's rules
    kinds = ("zero_size", "counts_disagree", "zero_resolution", "nan_pose")
    writer.append([Encoded.of(poisoned(k, i)) for i, k in enumerate(kinds)] + [Encoded.of(make_sample("r1", 9))])
    writer.close()
    reader = ReplayReader(tmp_path)
    keys = [("r1", i) for i in (*range(len(kinds)), 9)]
    assert len(validation_examples(reader, keys, cfg)) == 1
    assert np.isfinite(AlphaIbMean(cfg).of(reader, keys))
    maker = LabelMaker(cfg.labels, cfg.augment, train=True)
    rng = np.random.default_rng(0)
    assert [maker.make_or_skip(reader.load(*k), rng) is None for k in keys] == [True] * len(kinds) + [False]
    assert maker.skipped == {"empty": 1, "bad_shape": 1, "bad_resolution": 1, "non_finite": 1}
    reader.close()
