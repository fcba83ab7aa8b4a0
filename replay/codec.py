"""The one serialiser for records: msgpack, with numpy arrays as raw (or LZ4) bytes + dtype + shape.

A message is a msgpack map {"codec": CODEC_VERSION, "schema": SCHEMA_VERSION, "type": name,
"body": fields}. Arrays are msgpack ext type 1 holding a 1-byte length, msgpack([dtype, shape]), then the raw
little-endian bytes; decoding is zero-copy (read-only views into the message). uint8 arrays of at least
`COMPRESS_MIN_BYTES` (the quantised BEV layers, counts, fields) are ext type 2 instead, the same header then an
LZ4 block, wherever that saves at least a tenth of their bytes (see tools/bench_replay.py). Every array is
checked against its field's `Array` annotation on the way out and on the way in, and anything
unexpected (truncation, another version, an unknown type, a wrong dtype, shape or size) raises
`CodecError`, never a guess.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from functools import cache, lru_cache
from typing import Any, TypeVar

import lz4.block
import msgpack
import numpy as np

from core.errors import CodecError
from replay.schema import RECORDS, SCHEMA_VERSION, Array

CODEC_VERSION = 3  # 2: arrays carry a 1-byte header length (no streaming unpacker per array); 3: LZ4 arrays
_DECODES = (2, 3)  # codec 2 messages are codec 3 messages without LZ4 arrays: stores written by 2 still read
MAX_MESSAGE_BYTES = 64 << 20  # a 256² sample is ~1.5 MB; anything near this is a fault
_EXT_ARRAY = 1
_EXT_LZ4_ARRAY = 2
COMPRESS_MIN_BYTES = 4096  # smaller arrays stay raw: their LZ4 call would cost more than the bytes it saves
_COMPRESS_KEEP = 0.9  # keep the LZ4 block only if it is at most this share of the raw bytes
_DTYPES = {"bool", "uint8", "uint16", "uint32", "uint64", "int8", "int16", "int32", "int64",
           "float16", "float32", "float64"}
_LE_DTYPES = {name: np.dtype(name).newbyteorder("<") for name in _DTYPES}

T = TypeVar("T")


def encode(record: Any, *, compress: bool = True) -> bytes:
    """Serialise a record of `replay.schema` to bytes; `compress=False` keeps every array raw (benchmarks)."""
    name = type(record).__name__
    if RECORDS.get(name) is not type(record):
        raise CodecError(f"{name} is not a record of replay.schema; add it to RECORDS to send it")
    body = _to_plain(record)
    blob = msgpack.packb(
        {"codec": CODEC_VERSION, "schema": SCHEMA_VERSION, "type": name, "body": body},
        default=_pack_array if compress else _pack_raw_array, use_bin_type=True,
    )
    if len(blob) > MAX_MESSAGE_BYTES:
        raise CodecError(f"{name} encodes to {len(blob)} bytes, over the {MAX_MESSAGE_BYTES}-byte limit")
    return blob


def decode(blob: bytes | bytearray | memoryview, expect: type[T] | None = None) -> T:
    """Parse bytes from `encode` back into a record; `expect` rejects any other record type."""
    if len(blob) > MAX_MESSAGE_BYTES:
        raise CodecError(f"message of {len(blob)} bytes is over the {MAX_MESSAGE_BYTES}-byte limit")
    try:
        msg = msgpack.unpackb(blob, ext_hook=_Unpacker(), raw=False, strict_map_key=True,
                              max_bin_len=MAX_MESSAGE_BYTES, max_ext_len=MAX_MESSAGE_BYTES)
    except CodecError:
        raise
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, TypeError) as e:
        raise CodecError(f"not a dslp message (truncated or corrupt): {e}") from None
    if not isinstance(msg, dict) or not {"codec", "schema", "type", "body"} <= msg.keys():
        raise CodecError("not a dslp message: the header is missing")
    if msg["codec"] not in _DECODES or msg["schema"] != SCHEMA_VERSION:
        raise CodecError(
            f"message has codec {msg['codec']} / schema {msg['schema']}, this program reads codec "
            f"{' or '.join(map(str, _DECODES))} / schema {SCHEMA_VERSION}: run the same dslp version on both ends"
        )
    cls = RECORDS.get(msg["type"]) if isinstance(msg["type"], str) else None
    if cls is None:
        raise CodecError(f"unknown record type {msg['type']!r}; known: {', '.join(RECORDS)}")
    if expect is not None and cls is not expect:
        raise CodecError(f"expected a {expect.__name__} message, got {cls.__name__}")
    try:
        return _read_record(cls, msg["body"])
    except _FieldError as e:
        raise CodecError(f"{cls.__name__}{e.path}: {e}") from None


def _pack_array(obj: Any) -> msgpack.ExtType:
    arr, head = _array_bytes(obj)
    if arr.dtype == np.uint8 and arr.nbytes >= COMPRESS_MIN_BYTES:
        packed = lz4.block.compress(arr, store_size=False)  # the size is in the header's shape
        if len(packed) <= _COMPRESS_KEEP * arr.nbytes:
            return msgpack.ExtType(_EXT_LZ4_ARRAY, head + packed)
    return msgpack.ExtType(_EXT_ARRAY, head + arr.tobytes())


def _pack_raw_array(obj: Any) -> msgpack.ExtType:
    arr, head = _array_bytes(obj)
    return msgpack.ExtType(_EXT_ARRAY, head + arr.tobytes())


def _array_bytes(obj: Any) -> tuple[np.ndarray, bytes]:
    """The array as contiguous little-endian memory, and its header: 1 byte length L, L bytes [dtype, shape]."""
    if not isinstance(obj, np.ndarray):
        raise CodecError(f"cannot encode {type(obj).__name__}")
    if obj.dtype.name not in _DTYPES:
        raise CodecError(f"cannot encode arrays of dtype {obj.dtype}")
    arr = np.ascontiguousarray(obj, dtype=obj.dtype.newbyteorder("<"))
    head = msgpack.packb([arr.dtype.name, list(arr.shape)])
    return arr, bytes([len(head)]) + head


class _Unpacker:
    """The ext hook of one `decode`: turns array extensions into arrays, and caps what LZ4 blocks may inflate to
    (a few bytes of LZ4 can claim gigabytes) at MAX_MESSAGE_BYTES per message."""

    __slots__ = ("inflate_left",)

    def __init__(self) -> None:
        self.inflate_left = MAX_MESSAGE_BYTES

    def __call__(self, code: int, data: bytes) -> np.ndarray:
        # layout: 1 byte header length L, L bytes msgpack [dtype, shape], then the raw little-endian bytes
        # (type 1) or an LZ4 block of them (type 2)
        if code not in (_EXT_ARRAY, _EXT_LZ4_ARRAY):
            raise CodecError(f"unknown msgpack extension type {code}")
        if not data:
            raise CodecError("corrupt array header: no header length")
        offset = 1 + data[0]
        dtype, shape, nbytes = _array_header(data[1:offset])
        if code == _EXT_LZ4_ARRAY:
            data, offset = self._inflate(memoryview(data)[offset:], dtype, shape, nbytes), 0
        if len(data) - offset != nbytes:
            raise CodecError(f"array {dtype.name}{shape} needs {nbytes} bytes, message has {len(data) - offset}")
        return np.ndarray(shape, dtype, data, offset)  # a read-only view (cheaper than frombuffer + reshape)

    def _inflate(self, block: memoryview, dtype: np.dtype, shape: tuple[int, ...], nbytes: int) -> bytes:
        self.inflate_left -= nbytes
        if self.inflate_left < 0:
            raise CodecError(f"LZ4 arrays inflate to over the {MAX_MESSAGE_BYTES}-byte message limit")
        try:
            return lz4.block.decompress(block, uncompressed_size=nbytes)
        except lz4.block.LZ4BlockError as e:
            raise CodecError(f"array {dtype.name}{shape}: corrupt LZ4 block ({e})") from None


@lru_cache(maxsize=1024)
def _array_header(head: bytes) -> tuple[np.dtype, tuple[int, ...], int]:
    """dtype, shape and byte size of an array header; cached, as a stream repeats the same few."""
    try:
        dtype_name, shape = msgpack.unpackb(head)
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as e:
        raise CodecError(f"corrupt array header: {e}") from None
    dtype = _LE_DTYPES.get(dtype_name) if isinstance(dtype_name, str) else None
    if dtype is None:
        raise CodecError(f"array of dtype {dtype_name!r} refused; allowed: {', '.join(sorted(_DTYPES))}")
    if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise CodecError(f"corrupt array shape {shape!r}")
    return dtype, tuple(shape), math.prod(shape) * dtype.itemsize


class _FieldError(Exception):
    """A value that does not fit its field; `path` (".field", "[i]") grows as it propagates up to `decode`."""

    def __init__(self, problem: str) -> None:
        super().__init__(problem)
        self.path = ""

    def at(self, part: str) -> _FieldError:
        self.path = part + self.path
        return self


# A field's plan, compiled once per annotation: ("array", Array, dtype) | ("scalar", type) | ("record", cls)
# | ("tuple", plan) | ("optional", plan) | ("any",), so that typing introspection stays off the per-message path.
@cache
def _plan(hint: Any) -> tuple:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Annotated:
        spec = next((a for a in args[1:] if isinstance(a, Array)), None)
        return ("array", spec, np.dtype(spec.dtype)) if spec is not None else _plan(args[0])
    if origin in (types.UnionType, typing.Union):
        (inner,) = [a for a in args if a is not type(None)]
        return ("optional", _plan(inner))
    if origin is tuple:
        return ("tuple", _plan(args[0]))
    if dataclasses.is_dataclass(hint):
        return ("record", hint)
    if hint in (float, int, str, bool):
        return ("scalar", hint)
    return ("any",)


@cache
def _fields(cls: type) -> tuple[tuple[str, tuple], ...]:
    hints = typing.get_type_hints(cls, include_extras=True)
    return tuple((f.name, _plan(hints[f.name])) for f in dataclasses.fields(cls))


def _to_plain(record: Any) -> dict[str, Any]:
    out = {}
    for name, plan in _fields(type(record)):
        value = getattr(record, name)
        try:
            _checker(plan)(value)
        except _FieldError as e:
            raise CodecError(f"{type(record).__name__}.{name}: {e}") from None
        out[name] = _plain_value(value)
    return out


def _plain_value(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return _to_plain(value)
    if isinstance(value, tuple | list):
        return [_plain_value(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


# Decoding runs one reader function per field, built once per plan; a sample with 10 trajectories is ~80 fields,
# and the generic walk over plans cost a large share of a replay read.
@cache
def _record_readers(cls: type) -> tuple[frozenset[str], tuple[tuple[str, Callable[[Any], Any]], ...]]:
    fields = _fields(cls)
    return frozenset(name for name, _ in fields), tuple((name, _reader(plan)) for name, plan in fields)


def _read_record(cls: type, body: Any) -> Any:
    if not isinstance(body, dict):
        raise _FieldError(f"expected a map of fields, got {type(body).__name__}")
    names, readers = _record_readers(cls)
    if body.keys() != names:
        missing = [n for n, _ in readers if n not in body]
        raise _FieldError(f"fields do not match schema {SCHEMA_VERSION} (missing {missing}, "
                        f"unknown {sorted(set(body) - names)})")
    values = {}
    for name, read in readers:
        try:
            values[name] = read(body[name])
        except _FieldError as e:
            raise e.at(f".{name}") from None
    return cls(**values)


@cache
def _reader(plan: tuple) -> Callable[[Any], Any]:
    """The function that turns a field's decoded msgpack value into the field's value (raises _FieldError)."""
    kind = plan[0]
    if kind == "record":
        cls = plan[1]
        return lambda raw: _read_record(cls, raw)
    if kind == "tuple":
        return _tuple_reader(_reader(plan[1]))
    if kind == "optional":
        inner = _reader(plan[1])
        return lambda raw: None if raw is None else inner(raw)
    check = _checker(plan)

    def read(raw: Any) -> Any:
        check(raw)
        return raw

    return read


def _tuple_reader(item: Callable[[Any], Any]) -> Callable[[Any], tuple]:
    def read(raw: Any) -> tuple:
        if not isinstance(raw, list):
            raise _FieldError(f"expected a list, got {type(raw).__name__}")
        out = []
        for i, v in enumerate(raw):
            try:
                out.append(item(v))
            except _FieldError as e:
                raise e.at(f"[{i}]") from None
        return tuple(out)

    return read


@cache
def _checker(plan: tuple) -> Callable[[Any], None]:
    """A function that raises _FieldError unless a value fits the plan of an array or scalar field (else no check)."""
    kind = plan[0]
    if kind == "array":
        return _array_checker(plan[1], plan[2])
    if kind == "scalar":
        return _scalar_checker(plan[1])
    return lambda value: None


def _scalar_checker(hint: type) -> Callable[[Any], None]:
    if hint is float:
        accepted: tuple[type, ...] = (int, float, np.floating)
    elif hint is int:
        accepted = (int, np.integer)
    else:
        accepted = (hint,)
    refuse_bool = hint in (float, int)  # bool is an int subclass, and never a number here

    def check(value: Any) -> None:
        if not isinstance(value, accepted) or (refuse_bool and isinstance(value, bool)):
            raise _FieldError(f"expected {hint.__name__}, got {type(value).__name__}")

    return check


def _array_checker(spec: Array, dtype: np.dtype) -> Callable[[Any], None]:
    rank = len(spec.shape)
    fixed = tuple((axis, n) for axis, n in enumerate(spec.shape) if n is not None)
    want = tuple("N" if n is None else n for n in spec.shape)

    def check(value: Any) -> None:
        if not isinstance(value, np.ndarray):
            raise _FieldError(f"expected an ndarray, got {type(value).__name__}")
        if value.dtype != dtype:
            raise _FieldError(f"dtype {value.dtype} but the schema says {spec.dtype}")
        shape = value.shape
        if len(shape) != rank or any(shape[axis] != n for axis, n in fixed):
            raise _FieldError(f"shape {shape} but the schema says {want}")

    return check
