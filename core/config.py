"""Loading `config.toml` into frozen pydantic models, with errors that name the key and its line.

Every daemon reads the same file but validates only its own tables (`agent`, `learner`, `replay`,
`bus`, `viz`); a table none of them knows, or a misspelt key inside a known one, stops start-up.
"""

from __future__ import annotations

import math
import numbers
import re
import tomllib
import types
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from core.errors import ConfigError

KNOWN_TABLES = ("agent", "learner", "replay", "bus", "viz")

M = TypeVar("M", bound=BaseModel)


class Section(BaseModel):
    """Base of every config table: frozen, a key the model does not know is an error, and no value is coerced.

    pydantic's lax mode turns `true` into 1, `"123"` into 123 and `"no"` into false; here a bool field takes
    only a bool, an int field only an int, a float field an int or a finite float (TOML's `rate_hz = 2`).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _exact_types(cls, value: Any, info: ValidationInfo) -> Any:
        _check_exact(cls.model_fields[info.field_name].annotation, value)
        return value


class BusConfig(Section):
    """`[bus]`: the zenoh session every dslp process opens (docs/libraries.md §1)."""

    mode: Literal["peer", "client", "router"] = "peer"
    hub_endpoint: str = "tcp/127.0.0.1:7447"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    zenoh_config_file: str = ""


def _check_exact(hint: Any, value: Any) -> None:
    """Raise ValueError when `value` is a scalar pydantic would coerce into `hint` (bool, int, float), at any depth
    of tuples, lists and optionals."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"expected true or false, got {value!r}")
    elif hint is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ValueError(f"expected an integer, got {value!r}")
    elif hint is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ValueError(f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"expected a finite number, got {value!r}")
    elif origin in (typing.Union, types.UnionType):
        if value is not None and len(members := [a for a in args if a is not type(None)]) == 1:
            _check_exact(members[0], value)
    elif origin in (tuple, list) and isinstance(value, list | tuple):
        repeated = origin is list or (len(args) == 2 and args[1] is Ellipsis)  # list[X], tuple[X, ...]
        items = args[:1] * len(value) if repeated else args
        for item_hint, item in zip(items, value, strict=False):
            _check_exact(item_hint, item)


def default_config(path: Path | None) -> Path | None:
    """The config file a daemon reads: the given one, else ./config.toml when it exists."""
    if path is not None:
        return path
    here = Path("config.toml")
    return here if here.is_file() else None


def load_toml(path: Path | None) -> tuple[dict[str, Any], str]:
    """Read a TOML file; return its data and text ({} and "" when `path` is None)."""
    if path is None:
        return {}, ""
    try:
        text = path.read_text()
    except OSError as e:
        msg = f"cannot read config file {path}: {e.strerror}; pass --config PATH to an existing file"
        raise ConfigError(msg) from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


def validate(model: type[M], data: dict[str, Any], *, path: Path | None, text: str) -> M:
    """Validate `data` with `model`; a failure names the dotted key, the file and its line."""
    unknown = sorted(set(data) - set(KNOWN_TABLES))
    if unknown:
        loc = (unknown[0],)
        raise ConfigError(f"{_where(path, text, loc)}: unknown table [{unknown[0]}]; known: {', '.join(KNOWN_TABLES)}")
    try:
        return model.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        loc = tuple(str(p) for p in err["loc"] if not isinstance(p, int))
        key = ".".join(loc)
        if err["type"] == "extra_forbidden":
            known = _known_keys(model, loc[:-1])
            hint = f"; known keys here: {', '.join(known)}" if known else ""
            raise ConfigError(f"{_where(path, text, loc)}: unknown key '{key}'{hint}") from None
        raise ConfigError(f"{_where(path, text, loc)}: '{key}': {err['msg']}") from None


def load(model: type[M], path: Path | None, overrides: dict[str, Any] | None = None) -> M:
    """Load `path` (or only defaults when None) into `model`, keeping the tables `model` declares."""
    data, text = load_toml(path)
    validate(_Tables, data, path=path, text=text)
    own = {k: v for k, v in data.items() if k in model.model_fields}
    for dotted, value in (overrides or {}).items():
        _set(own, dotted.split("."), value)
    return validate(model, own, path=path, text=text)


def dump_toml(cfg: BaseModel) -> str:
    """The resolved config as TOML text (written into every run directory)."""
    lines: list[str] = []
    _dump(cfg.model_dump(mode="json"), [], lines)
    return "\n".join(lines).lstrip() + "\n"


class _Tables(BaseModel):
    model_config = ConfigDict(extra="forbid")
    agent: dict[str, Any] = Field(default_factory=dict)
    learner: dict[str, Any] = Field(default_factory=dict)
    replay: dict[str, Any] = Field(default_factory=dict)
    bus: dict[str, Any] = Field(default_factory=dict)
    viz: dict[str, Any] = Field(default_factory=dict)


def _set(tree: dict[str, Any], keys: list[str], value: Any) -> None:
    for k in keys[:-1]:
        tree = tree.setdefault(k, {})
    tree[keys[-1]] = value


def _known_keys(model: type[BaseModel], loc: Iterable[str]) -> list[str]:
    cls: Any = model
    for part in loc:
        field = cls.model_fields.get(part) if isinstance(cls, type) and issubclass(cls, BaseModel) else None
        if field is None:
            return []
        cls = field.annotation
    return sorted(cls.model_fields) if isinstance(cls, type) and issubclass(cls, BaseModel) else []


_HEADER = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\-\s\"]+?)\s*\]\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-\"]+)\s*=")


def _line_of(text: str, loc: tuple[str, ...]) -> int | None:
    """1-based line of the dotted key `loc` in TOML `text` (its table header if the key is absent)."""
    table: tuple[str, ...] = ()
    header_line = None
    for i, line in enumerate(text.splitlines(), start=1):
        if m := _HEADER.match(line):
            table = tuple(p.strip().strip('"') for p in m.group(1).split("."))
            if table == loc:
                header_line = i
            continue
        if (m := _KEY.match(line)) and table + (m.group(1).strip('"'),) == loc:
            return i
    if header_line is None and len(loc) > 1:
        return _line_of(text, loc[:-1])
    return header_line


def _where(path: Path | None, text: str, loc: tuple[str, ...]) -> str:
    if path is None:
        return "config (defaults and command-line values)"
    line = _line_of(text, loc)
    return f"{path}:{line}" if line else str(path)


def _dump(tree: dict[str, Any], prefix: list[str], lines: list[str]) -> None:
    scalars = {k: v for k, v in tree.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in tree.items() if isinstance(v, dict)}
    if prefix and scalars:
        lines.append(f"\n[{'.'.join(prefix)}]")
    for k, v in scalars.items():
        lines.append(f"{k} = {_toml_value(v)}")
    for k, v in tables.items():
        _dump(v, prefix + [k], lines)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if v is None:
        raise ConfigError("None cannot be written to TOML; give the key a value")
    raise ConfigError(f"cannot write {type(v).__name__} to TOML")
