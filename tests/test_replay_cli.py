"""`dslp-replay stats|verify|export|import`, and `ensure_daemon` starting a real child when none answers."""

import dataclasses
import json

import lmdb
import numpy as np
import pytest
from replay_support import bus_config, make_sample, wait_for
from test_codec import assert_same
from typer.testing import CliRunner

from core.bus import open_session
from replay.cli import app
from replay.client import ReplayClient
from replay.config import ReplayConfig
from replay.launcher import daemon_alive, ensure_daemon, stop_daemon
from replay.layout import sample_key
from replay.npz import from_npz, to_npz
from replay.store import Encoded, ReplayReader, ReplayWriter

runner = CliRunner()


def fill(path, n: int = 6) -> list:
    samples = [make_sample("r1", i, region=f"g{i % 2}") for i in range(n)]
    writer = ReplayWriter(path, ReplayConfig())
    writer.append([Encoded.of(s) for s in samples])
    writer.close()
    return samples


def test_npz_round_trip_keeps_every_field() -> None:
    s = make_sample("r7", 3)
    assert_same(from_npz(to_npz(s)), s)
    bare = dataclasses.replace(s, trajectories=())
    assert_same(from_npz(to_npz(bare)), bare)


def test_stats_export_import_verify(tmp_path) -> None:
    store, out, copy = tmp_path / "store", tmp_path / "npz", tmp_path / "copy"
    samples = fill(store)
    result = runner.invoke(app, ["stats", "--replay", str(store)])
    assert result.exit_code == 0 and json.loads(result.output)["regions"] == {"g0": 3, "g1": 3}
    result = runner.invoke(app, ["export", "--replay", str(store), "--out", str(out)])
    assert result.exit_code == 0 and len(list(out.glob("*.npz"))) == 6
    result = runner.invoke(app, ["import", "--replay", str(copy), str(out)])
    assert result.exit_code == 0 and "imported 6 samples" in result.output
    result = runner.invoke(app, ["import", "--replay", str(copy), str(out)])
    assert "imported 0 samples" in result.output and "(6 were already there)" in result.output
    reader = ReplayReader(copy)
    for s in samples:
        assert_same(reader.load("r1", s.seq), s)
    reader.close()
    result = runner.invoke(app, ["verify", "--replay", str(copy)])
    assert result.exit_code == 0 and result.output.endswith(": ok\n")


def test_verify_exits_1_on_a_corrupted_record(tmp_path) -> None:
    fill(tmp_path)
    env = lmdb.open(str(tmp_path), max_dbs=8)
    with env.begin(write=True) as txn:
        txn.put(sample_key("r1", 2), b"not a sample", db=env.open_db(b"samples", txn=txn))
    env.close()
    result = runner.invoke(app, ["verify", "--replay", str(tmp_path)])
    assert result.exit_code == 1 and "('r1', 2) does not decode" in result.output


def test_a_missing_store_is_one_line_and_exit_1(tmp_path) -> None:
    result = runner.invoke(app, ["stats", "--replay", str(tmp_path / "nope")])
    assert result.exit_code == 1 and "no replay store at" in result.output


@pytest.mark.timeout(60)
def test_ensure_daemon_starts_a_child_only_when_none_answers(tmp_path) -> None:
    bus = bus_config()
    child = ensure_daemon(bus, tmp_path / "replay", ReplayConfig(resend_after_s=0.5))
    try:
        assert child is not None and child.poll() is None
        assert ensure_daemon(bus, tmp_path / "other") is None  # the child answers
        assert not (tmp_path / "other").exists()
        with open_session(bus) as session:
            client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", ReplayConfig(resend_after_s=0.5))
            for i in range(5):
                client.send(make_sample("r1", i))
            wait_for(lambda: client.pending == 0, what="acks from the child")
            client.close()
    finally:
        assert stop_daemon(child) == 0
    with open_session(bus) as session:
        assert not daemon_alive(session, 0.3)
    reader = ReplayReader(tmp_path / "replay")
    assert len(reader) == 5 and np.array_equal(reader.load("r1", 4).full, make_sample("r1", 4).full)
    reader.close()


def test_the_repo_config_loads_through_the_daemon_model() -> None:
    from pathlib import Path

    from core.config import load
    from replay.config import ReplaySettings

    assert load(ReplaySettings, Path(__file__).resolve().parents[1] / "config.toml") == ReplaySettings()
