"""The one serialiser for records: msgpack, with numpy arrays as raw bytes + dtype + shape.

A message is a msgpack map {"codec": CODEC_VERSION, "schema": SCHEMA_VERSION, "type": name,
"body": fields}. Arrays are msgpack ext type 1 holding msgpack([dtype, shape]) followed by the raw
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

CODEC_VERSION = 1
MAX_MESSAGE_BYTES = 64 << 20  # a 256² sample is ~1.5 MB; anything near this is a fault
_EXT_ARRAY = 1
_DTYPES = {"bool", "uint8", "uint16", "uint32", "uint64", "int8", "int16", "int32", "int64",
           "float16", "float32", "float64"}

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
    return msgpack.ExtType(_EXT_ARRAY, head + arr.tobytes())


def _unpack_array(code: int, data: bytes) -> np.ndarray:
    if code != _EXT_ARRAY:
        raise CodecError(f"unknown msgpack extension type {code}")
    try:
        unpacker = msgpack.Unpacker(max_buffer_size=len(data))
        unpacker.feed(data[:256])
        dtype_name, shape = unpacker.unpack()
        offset = unpacker.tell()
    except (ValueError, TypeError, msgpack.OutOfData, msgpack.FormatError, msgpack.StackError) as e:
        raise CodecError(f"corrupt array header: {e}") from None
    if dtype_name not in _DTYPES:
        raise CodecError(f"array of dtype {dtype_name!r} refused; allowed: {', '.join(sorted(_DTYPES))}")
    if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise CodecError(f"corrupt array shape {shape!r}")
    dtype = np.dtype(dtype_name).newbyteorder("<")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) - offset != expected:
        raise CodecError(f"array {dtype_name}{tuple(shape)} needs {expected} bytes, message has {len(data) - offset}")
    return np.frombuffer(data, dtype=dtype, offset=offset).reshape(shape)


@cache
def _fields(cls: type) -> tuple[tuple[str, Any], ...]:
    hints = typing.get_type_hints(cls, include_extras=True)
    return tuple((f.name, hints[f.name]) for f in dataclasses.fields(cls))


def _to_plain(record: Any) -> dict[str, Any]:
    out = {}
    for name, hint in _fields(type(record)):
        value = getattr(record, name)
        _check(hint, value, f"{type(record).__name__}.{name}")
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
    missing = [n for n, _ in fields if n not in body]
    extra = sorted(set(body) - {n for n, _ in fields})
    if missing or extra:
        raise CodecError(f"{where}: fields do not match schema {SCHEMA_VERSION} (missing {missing}, unknown {extra})")
    values = {name: _value(hint, body[name], f"{where}.{name}") for name, hint in fields}
    return cls(**values)


def _value(hint: Any, raw: Any, where: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Annotated:
        _check(hint, raw, where)
        return raw
    if origin in (types.UnionType, typing.Union):
        if raw is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _value(inner, raw, where)
    if origin is tuple:
        if not isinstance(raw, list):
            raise CodecError(f"{where}: expected a list, got {type(raw).__name__}")
        return tuple(_value(args[0], v, f"{where}[{i}]") for i, v in enumerate(raw))
    if dataclasses.is_dataclass(hint):
        return _from_plain(hint, raw, where)
    _check(hint, raw, where)
    return raw


def _check(hint: Any, value: Any, where: str) -> None:
    """Raise CodecError unless `value` fits the annotation `hint`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Annotated:
        spec = next((a for a in args[1:] if isinstance(a, Array)), None)
        if spec is not None:
            _check_array(spec, value, where)
        return
    if hint is float:
        ok = isinstance(value, int | float | np.floating) and not isinstance(value, bool)
    elif hint is int:
        ok = isinstance(value, int | np.integer) and not isinstance(value, bool)
    elif hint in (str, bool):
        ok = isinstance(value, hint)
    else:
        return  # containers and records are checked element by element
    if not ok:
        raise CodecError(f"{where}: expected {hint.__name__}, got {type(value).__name__}")


def _check_array(spec: Array, value: Any, where: str) -> None:
    if not isinstance(value, np.ndarray):
        raise CodecError(f"{where}: expected an ndarray, got {type(value).__name__}")
    if value.dtype.name != spec.dtype:
        raise CodecError(f"{where}: dtype {value.dtype} but the schema says {spec.dtype}")
    if len(value.shape) != len(spec.shape) or any(
        want is not None and got != want for got, want in zip(value.shape, spec.shape, strict=True)
    ):
        shape = tuple("N" if s is None else s for s in spec.shape)
        raise CodecError(f"{where}: shape {value.shape} but the schema says {shape}")
