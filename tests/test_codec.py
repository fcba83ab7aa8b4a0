"""Codec round trips for every record, and refusal of bad input."""

import dataclasses

import lz4.block
import msgpack
import numpy as np
import pytest

from core.errors import CodecError
from replay import codec, schema


def make_sweep(n: int = 7) -> schema.Sweep:
    rng = np.random.default_rng(0)
    return schema.Sweep(
        stamp_ns=123_456_789,
        points=rng.normal(size=(n, 3)),
        point_time_s=np.linspace(0, 0.1, n),
        intensity=rng.random(n).astype(np.float32),
        ring=np.arange(n, dtype=np.uint8),
        rgb=rng.integers(0, 255, (n, 3), dtype=np.uint8),
        road_prob=np.where(np.arange(n) % 2 == 0, 0.9, np.nan).astype(np.float32),
    )


def make_frame() -> schema.Frame:
    det = schema.Detection(np.array([5.0, 1.0, 0.8]), np.array([4.5, 1.8, 1.5]), 0.3, "car", 0.8)
    truth = schema.SimTruth(np.eye(4), ("v1", "v2"), np.array([[1.0, 2.0, 0.5], [3.0, 4.0, 1.0]]))
    return schema.Frame(seq=3, stamp_ns=10, sweep=make_sweep(), detections=(det, det), T_base_lidar=np.eye(4),
                        truth=truth)


def make_sample(n: int = 8) -> schema.Sample:
    traj = schema.Trajectory(-1, "ego", np.zeros((4, 2), np.float32), np.arange(4, dtype=np.float32),
                             np.zeros(4, np.float32))
    return schema.Sample(
        robot_id="r1", seq=9, stamp_ns=5, region="0_0", resolution_m=0.2, T_world_sample=np.eye(4),
        present=np.full((9, n, n), 128, np.uint8), full=np.zeros((9, n, n), np.uint8),
        present_count=np.ones((n, n), np.uint8), full_count=np.ones((n, n), np.uint8),
        static_vehicles=np.zeros((n, n), np.uint8), trajectories=(traj,),
        gt_lanes=(schema.LanePolyline("e1_0", np.ones((3, 2), np.float32)),),
    )


RECORDS = [
    make_sweep(),
    make_frame(),
    dataclasses.replace(make_frame(), truth=None, detections=()),
    schema.Detections(10, make_frame().detections, make_frame().truth),
    schema.Detections(11, ()),
    schema.Pose(1, np.eye(4)),
    make_sample(),
    schema.Ack("r1", np.array([3, 4, 9], np.int64)),
    schema.Field(5, np.eye(4), 0.2, "v3", np.arange(16, dtype=np.uint8).reshape(4, 4),
                 np.full((36, 4, 4), 7, np.uint8)),
    dataclasses.replace(make_sample(), gt_lanes=(
        schema.LanePolyline("e1_0", np.array([[0.0, -5.0], [0.5, 5.0]], np.float32), ("e2_0", ":j1_0_0")),)),
]


def assert_same(a, b) -> None:
    assert type(a) is type(b)
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name))
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    else:
        assert a == b


@pytest.mark.parametrize("record", RECORDS, ids=lambda r: type(r).__name__)
def test_round_trip(record) -> None:
    assert_same(record, codec.decode(codec.encode(record), type(record)))


def test_every_schema_record_has_a_round_trip() -> None:
    assert {type(r) for r in RECORDS} == set(schema.RECORDS.values()) - {schema.Detection, schema.SimTruth,
                                                                            schema.Trajectory, schema.LanePolyline}


def test_truncated_message_is_refused() -> None:
    blob = codec.encode(make_frame())
    for cut in (1, 10, len(blob) // 2, len(blob) - 1):
        with pytest.raises(CodecError):
            codec.decode(blob[:cut])


def test_garbage_is_refused() -> None:
    for blob in (b"", b"\x00\x01\x02", b"hello world", msgpack.packb([1, 2, 3])):
        with pytest.raises(CodecError):
            codec.decode(blob)


def _rewrite(blob: bytes, **header) -> bytes:
    msg = msgpack.unpackb(blob, raw=False, ext_hook=lambda c, d: msgpack.ExtType(c, d))
    msg.update(header)
    return msgpack.packb(msg, use_bin_type=True)


def test_other_versions_are_refused_with_the_fix() -> None:
    blob = codec.encode(schema.Pose(1, np.eye(4)))
    for header in ({"schema": schema.SCHEMA_VERSION + 1}, {"codec": codec.CODEC_VERSION + 1}):
        with pytest.raises(CodecError, match="same dslp version"):
            codec.decode(_rewrite(blob, **header))


def test_unknown_or_unexpected_type_is_refused() -> None:
    blob = codec.encode(schema.Pose(1, np.eye(4)))
    with pytest.raises(CodecError, match="unknown record type"):
        codec.decode(_rewrite(blob, type="Mystery"))
    with pytest.raises(CodecError, match="expected a Frame"):
        codec.decode(blob, schema.Frame)


def test_wrong_dtype_is_refused_both_ways() -> None:
    bad = dataclasses.replace(make_sweep(), intensity=np.zeros(7, np.float64))
    with pytest.raises(CodecError, match="dtype"):
        codec.encode(bad)
    # A float64 array smuggled into a float32 field on the wire.
    good = codec.encode(make_sweep())
    msg = msgpack.unpackb(good, raw=False, ext_hook=lambda c, d: msgpack.ExtType(c, d))
    msg["body"]["intensity"] = codec._pack_array(np.zeros(7, np.float64))
    with pytest.raises(CodecError, match="dtype"):
        codec.decode(msgpack.packb(msg, use_bin_type=True))


def test_object_arrays_and_bad_shapes_are_refused() -> None:
    with pytest.raises(CodecError):
        codec._pack_array(np.array([object()]))
    with pytest.raises(CodecError, match="shape"):
        codec.encode(dataclasses.replace(make_sweep(), points=np.zeros((7, 2))))
    head = msgpack.packb(["float32", [4]])
    with pytest.raises(CodecError, match="needs 16 bytes"):
        codec._Unpacker()(1, bytes([len(head)]) + head + b"\x00" * 12)
    head = msgpack.packb(["object", [1]])
    with pytest.raises(CodecError, match="refused"):
        codec._Unpacker()(1, bytes([len(head)]) + head + b"\x00" * 8)
    with pytest.raises(CodecError, match="corrupt array header"):
        codec._Unpacker()(1, b"\x09\x00")


def test_oversize_is_refused(monkeypatch) -> None:
    monkeypatch.setattr(codec, "MAX_MESSAGE_BYTES", 1000)
    with pytest.raises(CodecError, match="limit"):
        codec.encode(make_sample(16))
    with pytest.raises(CodecError, match="limit"):
        codec.decode(b"\x00" * 1001)


def test_missing_field_is_refused() -> None:
    blob = codec.encode(schema.Pose(1, np.eye(4)))
    msg = msgpack.unpackb(blob, raw=False, ext_hook=lambda c, d: msgpack.ExtType(c, d))
    del msg["body"]["stamp_ns"]
    with pytest.raises(CodecError, match="missing"):
        codec.decode(msgpack.packb(msg, use_bin_type=True))


def test_decoded_arrays_are_zero_copy_views() -> None:
    frame = codec.decode(codec.encode(make_frame()), schema.Frame)
    assert not frame.sweep.points.flags.writeable


def _ext_types(blob: bytes) -> dict[str, int]:
    """Extension type of each top-level array field of a message's body."""
    msg = msgpack.unpackb(blob, raw=False, ext_hook=lambda c, d: msgpack.ExtType(c, d))
    return {k: v.code for k, v in msg["body"].items() if isinstance(v, msgpack.ExtType)}


def bev_like(n: int = 64) -> schema.Sample:
    """A sample whose layers compress as BEV crops do: zero where unseen, noisy values where seen."""
    rng = np.random.default_rng(1)
    seen = rng.random((n, n)) < 0.5
    noisy = np.where(seen, rng.integers(90, 160, (9, n, n)), 0).astype(np.uint8)
    return dataclasses.replace(make_sample(n), present=noisy, full=noisy[::-1].copy(),
                               present_count=np.where(seen, 3, 0).astype(np.uint8),
                               static_vehicles=rng.integers(0, 256, (n, n), dtype=np.uint8))


def test_compressed_round_trip_is_exact() -> None:
    s = bev_like()
    blob = codec.encode(s)
    assert_same(s, codec.decode(blob, schema.Sample))
    kinds = _ext_types(blob)
    # compressible uint8 layers travel as LZ4; uniform noise (it would not shrink) and small arrays stay raw
    assert kinds["present"] == kinds["full"] == kinds["present_count"] == kinds["full_count"] == 2
    assert kinds["static_vehicles"] == 1 and kinds["T_world_sample"] == 1
    raw = codec.encode(s, compress=False)
    assert set(_ext_types(raw).values()) == {1} and len(blob) < len(raw)
    assert_same(s, codec.decode(raw, schema.Sample))
    back = codec.decode(blob, schema.Sample)
    assert not back.present.flags.writeable
    assert codec.encode(back) == blob  # read-only views re-encode (the spool, export) to the same bytes


def test_codec_2_messages_still_decode() -> None:
    s = make_sample(64)
    old = _rewrite(codec.encode(s, compress=False), codec=2)  # what stores written before LZ4 hold
    assert_same(s, codec.decode(old, schema.Sample))


def _lz4_array(blob: bytes, field: str) -> tuple[dict, bytes]:
    msg = msgpack.unpackb(blob, raw=False, ext_hook=lambda c, d: msgpack.ExtType(c, d))
    ext = msg["body"][field]
    assert ext.code == 2
    return msg, ext.data


def test_corrupt_or_bomb_lz4_blocks_are_refused() -> None:
    msg, data = _lz4_array(codec.encode(bev_like()), "present")
    head = data[: 1 + data[0]]
    for block, match in ((data[len(head):-7], "corrupt LZ4 block"), (b"\xff" * 40, "corrupt LZ4 block")):
        msg["body"]["present"] = msgpack.ExtType(2, head + block)
        with pytest.raises(CodecError, match=match):
            codec.decode(msgpack.packb(msg, use_bin_type=True), schema.Sample)
    # a block that inflates to fewer bytes than the shape needs
    small = np.zeros((9, 64, 32), np.uint8)
    msg["body"]["present"] = msgpack.ExtType(2, head + lz4.block.compress(small, store_size=False))
    with pytest.raises(CodecError, match="needs 36864 bytes, message has 18432"):
        codec.decode(msgpack.packb(msg, use_bin_type=True), schema.Sample)
    # a few bytes that claim to inflate past the message limit are refused before any inflating
    huge = msgpack.packb(["uint8", [codec.MAX_MESSAGE_BYTES + 1]])
    with pytest.raises(CodecError, match="inflate to over"):
        codec._Unpacker()(2, bytes([len(huge)]) + huge + b"\x00" * 8)
