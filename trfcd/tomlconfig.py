"""Load TOML tables into frozen dataclasses, with errors that name the file and the key.

Every parameter and config object in trfcd is a frozen dataclass. `load_dataclass` checks unknown keys, missing
keys and types (int is accepted for float; nested dataclasses are tables), so a typo fails at start-up with
``configs/x.toml: body.mass_kg: expected a number, got 'heavy'`` instead of deep in the 100 Hz loop.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from trfcd.errors import ConfigError

T = TypeVar("T")


MAX_INT = 2**31 - 1  # an integer setting beyond this is a typo (and overflows a C size)


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file, turning I/O and syntax errors into a ConfigError naming the file."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a UTF-8 text file (byte {exc.start}: {exc.reason})") from None


def _type_name(tp: Any) -> str:
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is str:
        return "a string"
    if tp is bool:
        return "true or false"
    return getattr(tp, "__name__", str(tp))


def _convert(value: Any, tp: Any, where: str, file: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where, file)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{file}: {where}: unexpected value {value!r}")
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{file}: {where}: expected one of {', '.join(map(repr, allowed))}, got {value!r}")
        return value
    if origin in (tuple, list):
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{file}: {where}: expected a list, got {value!r}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]", file) for i, v in enumerate(value))
        if origin is tuple and args:
            if len(value) != len(args):
                raise ConfigError(f"{file}: {where}: expected {len(args)} values, got {len(value)}")
            return tuple(_convert(v, a, f"{where}[{i}]", file) for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        return [_convert(v, inner, f"{where}[{i}]", file) for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{file}: {where}: expected a table, got {value!r}")
        _, vt = typing.get_args(tp) or (str, Any)
        return {k: _convert(v, vt, f"{where}.{k}", file) for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{file}: {where}: expected a table, got {value!r}")
        return load_dataclass(tp, value, file=file, prefix=where)
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{file}: {where}: expected a number, got {value!r}")
        if not math.isfinite(value):  # TOML's nan and inf: no parameter or setting takes them
            raise ConfigError(f"{file}: {where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{file}: {where}: expected an integer, got {value!r}")
        if abs(value) > MAX_INT:
            raise ConfigError(f"{file}: {where}: {value} is out of range (at most {MAX_INT} in size)")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{file}: {where}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{file}: {where}: expected a string, got {value!r}")
        return value
    if not isinstance(value, tp):
        raise ConfigError(f"{file}: {where}: expected {_type_name(tp)}, got {value!r}")
    return value


def load_dataclass(cls: type[T], data: dict[str, Any], *, file: str | Path = "<config>", prefix: str = "") -> T:
    """Build the frozen dataclass `cls` from a TOML table.

    Unknown keys, missing required keys and wrong types raise ConfigError with the file and the dotted key.
    Fields with defaults may be omitted. After construction, a dataclass may define ``validate(self)`` that
    returns a list of ``(key, message)`` problems (range checks); those are raised the same way.
    """
    file = str(file)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            where = f"{prefix}.{key}" if prefix else key
            known = ", ".join(sorted(fields))
            raise ConfigError(f"{file}: {where}: unknown key (known keys: {known})")
    kwargs: dict[str, Any] = {}
    for name, field in fields.items():
        where = f"{prefix}.{name}" if prefix else name
        if name in data:
            kwargs[name] = _convert(data[name], hints[name], where, file)
        elif field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{file}: {where}: missing required key")
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        for key, message in validate():
            where = f"{prefix}.{key}" if prefix else key
            raise ConfigError(f"{file}: {where}: {message}")
    return obj


def deep_update(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """Return a copy of `base` with the nested tables of `overrides` merged in (override wins)."""
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_update(out[key], value)
        else:
            out[key] = value
    return out
