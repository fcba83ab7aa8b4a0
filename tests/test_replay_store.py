"""The LMDB store: exact round trips, indexes, dedup, map growth seen from another process, verify."""

import pickle
import platform
import subprocess
import sys
import zlib

import lmdb
import msgpack
import numpy as np
import pytest
from replay_support import ROOT, make_sample
from test_codec import _lz4_array, assert_same, bev_like

from core.errors import ReplayError
from replay.config import ReplayConfig
from replay.layout import STATE_KEY, sample_key
from replay.store import Encoded, ReplayReader, ReplayWriter
from replay.verify import verify


def write(path, samples, **cfg) -> list[bool]:
    writer = ReplayWriter(path, ReplayConfig(**cfg), rng=np.random.default_rng(0))
    try:
        return writer.append([Encoded.of(s) for s in samples])
    finally:
        writer.close()


def test_samples_come_back_exactly_by_index_key_region_and_age(tmp_path) -> None:
    samples = [make_sample("r1", i, region=f"g{i % 3}") for i in range(40)]
    samples.append(make_sample("r2", 0, region="g9"))
    assert write(tmp_path, samples, batch_samples=8) == [True] * 41
    reader = ReplayReader(tmp_path)
    assert len(reader) == 41
    by_key = {(s.robot_id, s.seq): s for s in samples}
    got = [reader.get(i) for i in range(len(reader))]
    assert sorted((s.robot_id, s.seq) for s in got) == sorted(by_key)
    for s in got:
        assert_same(s, by_key[(s.robot_id, s.seq)])
    assert_same(reader.load("r1", 17), by_key[("r1", 17)])
    assert reader.region_keys("g1") == [("r1", i) for i in range(1, 40, 3)]
    assert reader.region_keys("g9") == [("r2", 0)] and reader.region_keys("g") == []
    assert reader.newest_keys(3) == [("r2", 0), ("r1", 39), ("r1", 38)]
    stats = reader.stats()
    assert stats["robots"] == {"r1": {"count": 40, "max_seq": 39}, "r2": {"count": 1, "max_seq": 0}}
    assert stats["oldest"] == {"key": ["r1", 0], "stamp_ns": 0}
    assert stats["regions"] == {"g0": 14, "g1": 13, "g2": 13, "g9": 1}
    with pytest.raises(IndexError):
        reader.get(41)
    with pytest.raises(KeyError):
        reader.load("r1", 40)
    reader.close()
    assert verify(tmp_path) == []


def test_a_resent_sample_is_stored_once(tmp_path) -> None:
    first = [make_sample("r1", 0), make_sample("r1", 1), make_sample("r1", 0)]
    assert write(tmp_path, first) == [True, True, False]
    assert write(tmp_path, [make_sample("r1", 1), make_sample("r1", 2)]) == [False, True]
    reader = ReplayReader(tmp_path)
    assert len(reader) == 3 and reader.state().duplicates == 2
    reader.close()
    assert verify(tmp_path) == []


def test_decoded_arrays_outlive_the_read_transaction(tmp_path) -> None:
    write(tmp_path, [make_sample("r1", 0)])
    reader = ReplayReader(tmp_path)
    s = reader.get(0)
    reader.close()
    write(tmp_path, [make_sample("r1", i) for i in range(1, 30)])  # pages get reused
    assert_same(s, make_sample("r1", 0))


_READER = """
import sys
from replay.store import ReplayReader
reader = ReplayReader(sys.argv[1])
print(len(reader), flush=True)
sys.stdin.readline()
print(len(reader), sum(int(reader.get(i).seq) for i in range(len(reader))), flush=True)
"""


def test_a_reader_in_another_process_survives_map_growth(tmp_path) -> None:
    write(tmp_path, [make_sample("r1", 0, n=64)], initial_map_mib=1)
    proc = subprocess.Popen([sys.executable, "-c", _READER, str(tmp_path)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stdout.readline().split() == ["1"]
        more = [make_sample("r1", i, n=64) for i in range(1, 60)]
        write(tmp_path, more, initial_map_mib=1)  # ~6 MB: the map doubles three times
        proc.stdin.write("go\n")
        proc.stdin.flush()
        assert proc.stdout.readline().split() == ["60", str(sum(range(60)))]
    finally:
        proc.kill()
        proc.wait()
    env = lmdb.open(str(tmp_path), readonly=True, lock=False, max_dbs=8)
    assert env.info()["map_size"] >= 8 << 20
    env.close()


def test_parsed_bytes_are_indexed_and_checksummed_as_the_sample_itself(tmp_path) -> None:
    item = Encoded.of(make_sample("r2", 5, region="g1"))
    parsed = Encoded.parse(memoryview(item.blob))  # as the daemon gets it: a buffer, copied once
    assert parsed == item and type(parsed.blob) is bytes
    assert (parsed.robot_id, parsed.seq, parsed.stamp_ns, parsed.region) == ("r2", 5, 5_000, "g1")
    assert parsed.crc32 == zlib.crc32(item.blob)
    writer = ReplayWriter(tmp_path, ReplayConfig())
    assert writer.append([parsed]) == [True]
    writer.close()
    assert verify(tmp_path) == []
    assert_same(ReplayReader(tmp_path).load("r2", 5), make_sample("r2", 5, region="g1"))


_FAULTS = """
import resource, sys
from pathlib import Path
from replay.store import ReplayReader
reader = ReplayReader(Path(sys.argv[1]))
for i in range(8):
    reader.get(i % 4)  # warm: the map's pages are touched and the heap has grown
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for i in range(40):
    reader.get(i % 4)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="heap thresholds are set through glibc's mallopt")
def test_warm_reads_take_no_page_faults(tmp_path) -> None:
    write(tmp_path, [make_sample("r1", i, n=256) for i in range(4)])  # 0.8 MiB each, as in the field
    out = subprocess.run([sys.executable, "-c", _FAULTS, str(tmp_path)], capture_output=True, text=True, cwd=ROOT,
                         check=True)
    assert int(out.stdout) < 40  # untuned, glibc trims the heap after each read and faults pages back in


def test_a_reader_pickles_as_its_path(tmp_path) -> None:
    write(tmp_path, [make_sample("r1", 0)])
    reader = ReplayReader(tmp_path)
    assert len(reader) == 1
    clone = pickle.loads(pickle.dumps(reader))
    assert clone.path == tmp_path and clone._env is None
    reader.close()
    assert len(clone) == 1
    clone.close()


def test_a_missing_store_names_the_fix(tmp_path) -> None:
    with pytest.raises(ReplayError, match="no replay store at .*dslp-replay serve"):
        len(ReplayReader(tmp_path / "nowhere"))


def test_another_schema_version_is_refused(tmp_path) -> None:
    write(tmp_path, [make_sample("r1", 0)])
    env = lmdb.open(str(tmp_path), max_dbs=8)
    meta = env.open_db(b"meta")
    with env.begin(write=True) as txn:
        state = msgpack.unpackb(txn.get(STATE_KEY, db=meta))
        txn.put(STATE_KEY, msgpack.packb({**state, "schema": 99}), db=meta)
    env.close()
    with pytest.raises(ReplayError, match="has schema 99"):
        ReplayWriter(tmp_path, ReplayConfig())
    with pytest.raises(ReplayError, match="has schema 99"):
        len(ReplayReader(tmp_path))


def test_verify_catches_flipped_bytes_and_a_garbage_record(tmp_path) -> None:
    samples = [make_sample("r1", i, n=32) for i in range(5)]
    write(tmp_path, samples)
    assert verify(tmp_path) == []
    # flip one byte of sample 3 inside the file: the codec cannot see it, the CRC can
    data = (tmp_path / "data.mdb").read_bytes()
    at = data.index(samples[3].full.tobytes()[:64])
    with open(tmp_path / "data.mdb", "r+b") as f:
        f.seek(at + 10)
        f.write(bytes([data[at + 10] ^ 0xFF]))
    problems = verify(tmp_path)
    assert problems == ["samples: ('r1', 3): bytes differ from those stored (CRC-32)"]
    # overwrite sample 1 with bytes that are no dslp message
    env = lmdb.open(str(tmp_path), max_dbs=8)
    with env.begin(write=True) as txn:
        txn.put(sample_key("r1", 1), b"\x93garbage", db=env.open_db(b"samples", txn=txn))
    env.close()
    problems = verify(tmp_path)
    assert len(problems) == 3
    assert "('r1', 1): bytes differ" in problems[0] and "does not decode" in problems[1]


def test_verify_catches_a_corrupt_lz4_block(tmp_path) -> None:
    sample = bev_like(64)  # its BEV layers are stored as LZ4 blocks
    item = Encoded.of(sample)
    write(tmp_path, [sample])
    assert verify(tmp_path) == []
    reader = ReplayReader(tmp_path)
    assert_same(reader.load("r1", 9), sample)
    reader.close()
    # flip a byte inside the stored block of `present`: LZ4 may even inflate it to other values; the CRC sees it
    msg, block = _lz4_array(item.blob, "present")
    data = (tmp_path / "data.mdb").read_bytes()
    at = data.index(block[-64:])
    with open(tmp_path / "data.mdb", "r+b") as f:
        f.seek(at + 10)
        f.write(bytes([data[at + 10] ^ 0xFF]))
    assert verify(tmp_path)[0] == "samples: ('r1', 9): bytes differ from those stored (CRC-32)"
    # a block cut short, as a torn or truncated record would hold it: the codec refuses it as well
    msg["body"]["present"] = msgpack.ExtType(2, block[:-7])
    env = lmdb.open(str(tmp_path), max_dbs=8)
    with env.begin(write=True) as txn:
        txn.put(sample_key("r1", 9), msgpack.packb(msg, use_bin_type=True), db=env.open_db(b"samples", txn=txn))
    env.close()
    problems = verify(tmp_path)
    assert problems[0] == "samples: ('r1', 9): bytes differ from those stored (CRC-32)"
    assert problems[1].startswith("samples: ('r1', 9) does not decode: array uint8(9, 64, 64): corrupt LZ4 block")
