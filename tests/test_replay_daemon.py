"""The daemon as a real process on a private loopback bus: client -> daemon -> LMDB -> reader; faults."""

import json
import signal
import threading

import msgpack
import numpy as np
import pytest
import zenoh
from replay_support import make_sample, start_daemon, stop, wait_for
from test_codec import assert_same

from core.bus import open_session
from replay import codec
from replay.client import ReplayClient
from replay.config import ReplayConfig
from replay.launcher import daemon_alive
from replay.schema import REPLAY_ACK, REPLAY_SAMPLES, REPLAY_STATS, Ack, key
from replay.store import ReplayReader
from replay.verify import verify

pytestmark = pytest.mark.timeout(120)

FAST = ReplayConfig(resend_after_s=0.5)


def up(proc, session) -> None:
    """Wait until the daemon child holds its liveliness token."""
    wait_for(lambda: proc.poll() is not None or daemon_alive(session, 0.2), what="the daemon")
    assert proc.poll() is None, "the daemon exited"


def query_stats(session) -> dict:
    replies = [r.ok for r in session.get(REPLAY_STATS, timeout=5.0) if r.ok is not None]
    assert len(replies) == 1
    return json.loads(replies[0].payload.to_string())


def stored_seqs(store, robot="r1") -> list[int]:
    reader = ReplayReader(store)
    keys = reader.newest_keys(len(reader))
    reader.close()
    return sorted(seq for r, seq in keys if r == robot)


def test_client_daemon_store_reader_end_to_end(tmp_path, bus, session) -> None:
    store = tmp_path / "store"
    proc = start_daemon(store, bus)
    client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", FAST)
    try:
        up(proc, session)
        samples = [make_sample("r1", i, region=f"g{i % 2}", n=64) for i in range(40)]
        for s in samples:
            client.send(s)
        wait_for(lambda: client.pending == 0, what="all acks")
        assert client.acked == 40
        stats = query_stats(session)
        assert stats["count"] == 40 and stats["acked"] == 40 + stats["duplicates"]  # re-sends are acked again
        assert stats["robots"] == {"r1": {"count": 40, "max_seq": 39}}
        assert client.resume_seq() == 40
    finally:
        client.close()
        assert stop(proc) == 0
    reader = ReplayReader(store)
    for s in samples:
        assert_same(reader.load("r1", s.seq), s)
    assert sorted(reader.region_keys("g1")) == [("r1", i) for i in range(1, 40, 2)]
    reader.close()
    assert verify(store) == []


def test_a_sample_being_encoded_still_counts_as_pending(tmp_path, session, monkeypatch) -> None:
    """The worker holds a sample outside both the outbox and the spool while it encodes it (a race seen on CI)."""
    entered, release = threading.Event(), threading.Event()
    encode = codec.encode

    def held_encode(sample):
        entered.set()
        release.wait(10.0)
        return encode(sample)

    monkeypatch.setattr(codec, "encode", held_encode)
    client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", FAST)
    try:
        client.send(make_sample("r1", 0, n=64))
        assert entered.wait(10.0)
        assert client.pending == 1
        release.set()
        wait_for(lambda: len(client._spool) == 1, what="the spool")
        assert client.pending == 1 and client.acked == 0  # no daemon: spooled, not acked
    finally:
        release.set()
        client.close()


def test_a_daemon_restart_mid_stream_loses_nothing_and_duplicates_nothing(tmp_path, bus, session) -> None:
    store = tmp_path / "store"
    proc = start_daemon(store, bus, FAST)
    client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", FAST)
    try:
        up(proc, session)
        for i in range(20):
            client.send(make_sample("r1", i))
        wait_for(lambda: client.acked == 20, what="the first acks")
        assert stop(proc) == 0
        wait_for(lambda: not client.daemon_up, what="the daemon to go away")
        for i in range(20, 45):
            client.send(make_sample("r1", i))  # spooled while nobody listens
        assert client.pending == 25
        proc = start_daemon(store, bus, FAST)
        wait_for(lambda: client.pending == 0, what="the re-sent samples to be acked")
    finally:
        client.close()
        stop(proc)
    assert stored_seqs(store) == list(range(45))
    assert verify(store) == []


def test_kill_9_at_any_moment_keeps_every_acked_sample(tmp_path, bus, session) -> None:
    store = tmp_path / "store"
    acked: set[int] = set()
    def observe(smp) -> None:  # an ack observer of the test's own, beside the client
        acked.update(codec.decode(smp.payload.to_bytes(), Ack).seqs.tolist())

    acks = session.declare_subscriber(key(REPLAY_ACK, robot="r1"), observe)
    roomy = FAST.model_copy(update={"spool_max_samples": 500})
    client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", roomy)
    done, killed = threading.Event(), threading.Event()
    N = 400

    def produce() -> None:
        for i in range(N):
            if i == N - 50:
                killed.wait()  # the last 50 wait for the kills, so every kill is mid-stream however slow a restart
            client.send(make_sample("r1", i, n=32))
            if done.wait(0.01):
                return

    producer = threading.Thread(target=produce)
    rng = np.random.default_rng(4)
    proc = start_daemon(store, bus, FAST)
    try:
        up(proc, session)
        producer.start()
        for _ in range(3):  # kill -9 mid-stream, at a random moment after it is up
            seen = len(acked)
            wait_for(lambda seen=seen: len(acked) > seen, what="acks before the kill")
            done.wait(rng.uniform(0.05, 0.4))
            assert producer.is_alive()  # mid-stream
            stop(proc, signal.SIGKILL)
            assert verify(store) == []
            assert set(stored_seqs(store)) >= acked  # every acked sample is there
            proc = start_daemon(store, bus, FAST)
            up(proc, session)
        killed.set()
        producer.join()
        wait_for(lambda: client.pending == 0, timeout_s=60, what="the stream to drain")
    finally:
        done.set()
        killed.set()
        client.close()
        acks.undeclare()
        stop(proc)
    assert stored_seqs(store) == list(range(N)) and acked == set(range(N))
    assert verify(store) == []


BLOCK = zenoh.CongestionControl.BLOCK  # the test's own puts must not be dropped under load


def _rewrite(blob: bytes, **header) -> bytes:
    msg = msgpack.unpackb(blob, raw=False, ext_hook=lambda c, d: msgpack.ExtType(c, d))
    return msgpack.packb(msg | header, use_bin_type=True)


def test_bad_messages_are_counted_and_dropped_and_the_daemon_keeps_going(tmp_path, bus, session) -> None:
    store = tmp_path / "store"
    proc = start_daemon(store, bus, ReplayConfig(max_message_mib=0.05))
    try:
        up(proc, session)
        good = codec.encode(make_sample("r1", 0))  # the n=80 one is oversize: 2 x 31 KiB of noise LZ4 leaves raw
        bad = {
            "r1": [b"", b"\x00\x01garbage", good[: len(good) // 2], _rewrite(good, schema=99),
                   codec.encode(Ack("r1", np.zeros(1, np.int64))), codec.encode(make_sample("r1", 1, n=80))],
            "r2": [good],  # r1's sample on r2's key
        }
        for robot, blobs in bad.items():
            for blob in blobs:
                session.put(key(REPLAY_SAMPLES, robot=robot), blob, congestion_control=BLOCK)
        wait_for(lambda: sum(query_stats(session)["bad_messages"].values()) == 7, what="7 bad messages")
        assert query_stats(session)["bad_messages"] == {"undecodable": 5, "oversize": 1, "bad_key": 1}
        client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", FAST)
        client.send(make_sample("r1", 2))
        wait_for(lambda: client.pending == 0, what="a good sample after the bad ones")
        client.close()
        assert query_stats(session)["count"] == 1
    finally:
        assert stop(proc) == 0


def test_two_agents_feed_one_daemon_at_once(tmp_path, bus, session) -> None:
    store = tmp_path / "store"
    proc = start_daemon(store, bus)
    try:
        up(proc, session)

        def agent(robot: str) -> None:
            with open_session(bus) as own:
                client = ReplayClient(own, robot, tmp_path / f"{robot}.lmdb", FAST)
                for i in range(50):
                    client.send(make_sample(robot, i, n=32))
                wait_for(lambda: client.pending == 0, what=f"{robot}'s acks")
                client.close()

        agents = [threading.Thread(target=agent, args=(r,)) for r in ("r1", "r2")]
        for t in agents:
            t.start()
        for t in agents:
            t.join()
    finally:
        stop(proc)
    assert stored_seqs(store, "r1") == stored_seqs(store, "r2") == list(range(50))
    reader = ReplayReader(store)
    assert_same(reader.load("r2", 17), make_sample("r2", 17, n=32))
    reader.close()


def test_a_full_disk_stops_the_acks_and_the_spool_drops_its_oldest(tmp_path, bus, session) -> None:
    store = tmp_path / "store"
    proc = start_daemon(store, bus, ReplayConfig(min_free_disk_mib=2**40))
    tiny = FAST.model_copy(update={"spool_max_samples": 5})
    client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", tiny)
    try:
        up(proc, session)
        for i in range(8):
            client.send(make_sample("r1", i))
        wait_for(lambda: "min_free_disk_mib" in query_stats(session)["disk_full"], what="disk full in stats")
        assert query_stats(session)["count"] == 0 and query_stats(session)["acked"] == 0
        wait_for(lambda: client.dropped == 3, what="the spool to drop its 3 oldest")
        assert (client.pending, client.acked) == (5, 0)
    finally:
        client.close()
        assert stop(proc) == 0



def test_an_agent_restart_resends_its_spool(tmp_path, bus, session) -> None:
    client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", FAST)
    for i in range(5):
        client.send(make_sample("r1", i))  # no daemon yet
    client.close()
    proc = start_daemon(tmp_path / "store", bus)
    client = ReplayClient(session, "r1", tmp_path / "spool.lmdb", FAST)  # the next run, same spool
    try:
        assert client.pending == 5
        wait_for(lambda: client.pending == 0, what="the old spool to drain")
        assert client.resume_seq() == 5
    finally:
        client.close()
        stop(proc)
    assert stored_seqs(tmp_path / "store") == list(range(5))
