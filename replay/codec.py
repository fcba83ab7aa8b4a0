"""The one serialiser for records: msgpack, with numpy arrays as raw bytes + dtype + shape.

A message is a msgpack map {"codec": CODEC_VERSION, "schema": SCHEMA_VERSION, "type": name,
"body": fields}. Arrays are msgpack ext type 1 holding a 1-byte length, msgpack([dtype, shape]), then the raw
little-endian bytes; decoding is zero-copy (read-only views into the message). Every array is
checked against its field's `Array` annotation on the way out and on the way in, and anything
unexpected (truncation, another version, an unknown type, a wrong dtype, shape or size) raises
`CodecError`, never a guess.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from functools import cache
from typing import Any, TypeVar

import msgpack
import numpy as np

from replay.errors import CodecError
from replay.schema import RECORDS, SCHEMA_VERSION, Array

CODEC_VERSION = 2  # 2: arrays carry a 1-byte header length (no streaming unpacker per array)
MAX_MESSAGE_BYTES = 64 << 20  # a 256² sample is ~1.5 MB; anything near this is a fault
_EXT_ARRAY = 1
_DTYPES = {"bool", "uint8", "uint16", "uint32", "uint64", "int8", "int16", "int32", "int64",
           "float16", "float32", "float64"}
_LE_DTYPES = {name: np.dtype(name).newbyteorder("<") for name in _DTYPES}

T = TypeVar("T")


def encode(record: Any) -> bytes:
    """Serialise a record of `replay.schema` to bytes."""
    name = type(record).__name__
    if RECORDS.get(name) is not type(record):
        raise CodecError(f"{name} is not a record of replay.schema; add it to RECORDS to send it")
    body = _to_plain(record)
    blob = msgpack.packb(
        {"codec": CODEC_VERSION, "schema": SCHEMA_VERSION, "type": name, "body": body},
        default=_pack_array, use_bin_type=True,
    )
    if len(blob) > MAX_MESSAGE_BYTES:
        raise CodecError(f"{name} encodes to {len(blob)} bytes, over the {MAX_MESSAGE_BYTES}-byte limit")
    return blob


def decode(blob: bytes | bytearray | memoryview, expect: type[T] | None = None) -> T:
    """Parse bytes from `encode` back into a record; `expect` rejects any other record type."""
    if len(blob) > MAX_MESSAGE_BYTES:
        raise CodecError(f"message of {len(blob)} bytes is over the {MAX_MESSAGE_BYTES}-byte limit")
    try:
        msg = msgpack.unpackb(blob, ext_hook=_unpack_array, raw=False, strict_map_key=True,
                              max_bin_len=MAX_MESSAGE_BYTES, max_ext_len=MAX_MESSAGE_BYTES)
    except CodecError:
        raise
    except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, TypeError) as e:
        raise CodecError(f"not a dslp message (truncated or corrupt): {e}") from None
    if not isinstance(msg, dict) or not {"codec", "schema", "type", "body"} <= msg.keys():
        raise CodecError("not a dslp message: the header is missing")
    if msg["codec"] != CODEC_VERSION or msg["schema"] != SCHEMA_VERSION:
        raise CodecError(
            f"message has codec {msg['codec']} / schema {msg['schema']}, this program reads codec "
            f"{CODEC_VERSION} / schema {SCHEMA_VERSION}: run the same dslp version on both ends"
        )
    cls = RECORDS.get(msg["type"]) if isinstance(msg["type"], str) else None
    if cls is None:
        raise CodecError(f"unknown record type {msg['type']!r}; known: {', '.join(RECORDS)}")
    if expect is not None and cls is not expect:
        raise CodecError(f"expected a {expect.__name__} message, got {cls.__name__}")
    return _from_plain(cls, msg["body"], cls.__name__)


def _pack_array(obj: Any) -> msgpack.ExtType:
    if not isinstance(obj, np.ndarray):
        raise CodecError(f"cannot encode {type(obj).__name__}")
    if obj.dtype.name not in _DTYPES:
        raise CodecError(f"cannot encode arrays of dtype {obj.dtype}")
    arr = np.ascontiguousarray(obj, dtype=obj.dtype.newbyteorder("<"))
    head = msgpack.packb([arr.dtype.name, list(arr.shape)])
    return msgpack.ExtType(_EXT_ARRAY, bytes([len(head)]) + head + arr.tobytes())


def _unpack_array(code: int, data: bytes) -> np.ndarray:
    # layout: 1 byte header length L, L bytes msgpack [dtype, shape], then the raw little-endian bytes
    if code != _EXT_ARRAY:
        raise CodecError(f"unknown msgpack extension type {code}")
    try:
        offset = 1 + data[0]
        dtype_name, shape = msgpack.unpackb(data[1:offset])
    except (IndexError, ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as e:
        raise CodecError(f"corrupt array header: {e}") from None
    dtype = _LE_DTYPES.get(dtype_name) if isinstance(dtype_name, str) else None
    if dtype is None:
        raise CodecError(f"array of dtype {dtype_name!r} refused; allowed: {', '.join(sorted(_DTYPES))}")
    if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise CodecError(f"corrupt array shape {shape!r}")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) - offset != expected:
        raise CodecError(f"array {dtype_name}{tuple(shape)} needs {expected} bytes, message has {len(data) - offset}")
    return np.frombuffer(data, dtype=dtype, offset=offset).reshape(shape)


# A field's plan, compiled once per annotation: ("array", Array, dtype) | ("scalar", type) | ("record", cls)
# | ("tuple", plan) | ("optional", plan) | ("any",). Decoding a 256² sample with 10 trajectories went from
# 0.79 ms to about a third of that once typing introspection left the per-message path.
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
    name_of = type(record).__name__
    for name, plan in _fields(type(record)):
        value = getattr(record, name)
        _check(plan, value, f"{name_of}.{name}")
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


def _from_plain(cls: type, body: Any, where: str) -> Any:
    if not isinstance(body, dict):
        raise CodecError(f"{where}: expected a map of fields, got {type(body).__name__}")
    fields = _fields(cls)
    if len(body) != len(fields) or any(n not in body for n, _ in fields):
        missing = [n for n, _ in fields if n not in body]
        extra = sorted(set(body) - {n for n, _ in fields})
        raise CodecError(f"{where}: fields do not match schema {SCHEMA_VERSION} (missing {missing}, unknown {extra})")
    return cls(**{name: _value(plan, body[name], where, name) for name, plan in fields})


def _value(plan: tuple, raw: Any, where: str, name: str = "") -> Any:
    kind = plan[0]
    if kind == "record":
        return _from_plain(plan[1], raw, f"{where}.{name}")
    if kind == "tuple":
        if not isinstance(raw, list):
            raise CodecError(f"{where}.{name}: expected a list, got {type(raw).__name__}")
        return tuple(_value(plan[1], v, f"{where}.{name}[{i}]") for i, v in enumerate(raw))
    if kind == "optional":
        return None if raw is None else _value(plan[1], raw, where, name)
    _check(plan, raw, f"{where}.{name}" if name else where)
    return raw


def _check(plan: tuple, value: Any, where: str) -> None:
    """Raise CodecError unless `value` fits the field's plan (containers are checked element by element)."""
    kind = plan[0]
    if kind == "array":
        _check_array(plan[1], plan[2], value, where)
    elif kind == "scalar":
        hint = plan[1]
        if hint is float:
            ok = isinstance(value, int | float | np.floating) and not isinstance(value, bool)
        elif hint is int:
            ok = isinstance(value, int | np.integer) and not isinstance(value, bool)
        else:
            ok = isinstance(value, hint)
        if not ok:
            raise CodecError(f"{where}: expected {hint.__name__}, got {type(value).__name__}")


def _check_array(spec: Array, dtype: np.dtype, value: Any, where: str) -> None:
    if not isinstance(value, np.ndarray):
        raise CodecError(f"{where}: expected an ndarray, got {type(value).__name__}")
    if value.dtype != dtype:
        raise CodecError(f"{where}: dtype {value.dtype} but the schema says {spec.dtype}")
    shape = value.shape
    if len(shape) != len(spec.shape) or any(w is not None and g != w for g, w in zip(shape, spec.shape, strict=True)):
        want = tuple("N" if s is None else s for s in spec.shape)
        raise CodecError(f"{where}: shape {shape} but the schema says {want}")
