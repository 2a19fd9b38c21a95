"""A small declarative validator for YAML configs: unknown keys, wrong types and missing fields are
reported as `FILE: key.path: what is wrong`, one line each (the first one found)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from .errors import ConfigError

_MISSING = object()


@dataclass
class Field:
    kind: str  # "float" | "int" | "str" | "bool" | "floats" | "ints" | "map" | "any" | "enum" | "float_or_floats"
    default: Any = _MISSING
    doc: str = ""
    children: Mapping[str, Field] | None = None  # for "map"
    choices: tuple[str, ...] = ()  # for "enum"
    minimum: float | None = None
    exclusive_minimum: float | None = None
    length: int | None = None  # for lists
    nullable: bool = False
    open_keys: bool = False  # map whose keys are free (values validated by `values`)
    values: Field | None = None
    check: Callable[[Any], str | None] | None = field(default=None, repr=False)

    @property
    def required(self) -> bool:
        return self.default is _MISSING


def _type_name(v: Any) -> str:
    if v is None:
        return "null"
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list", dict: "a mapping"}.get(
        type(v), type(v).__name__
    )


def _as_float(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(f"{where}: expected a number, got {_type_name(v)} ({v!r})")
    x = float(v)
    if not math.isfinite(x):
        raise ConfigError(f"{where}: expected a finite number, got {v!r}")
    return x


def validate(value: Any, spec: Field, where: str) -> Any:
    if value is None:
        if spec.nullable:
            return None
        raise ConfigError(f"{where}: must not be empty (null)")
    k = spec.kind
    if k == "any":
        out = value
    elif k == "float":
        out = _as_float(value, where)
    elif k == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {_type_name(value)} ({value!r})")
        out = value
    elif k == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {_type_name(value)}")
        out = value
    elif k == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {_type_name(value)} ({value!r})")
        out = value
    elif k == "enum":
        if not isinstance(value, str) or value not in spec.choices:
            raise ConfigError(f"{where}: expected one of {', '.join(spec.choices)}, got {value!r}")
        out = value
    elif k in ("floats", "ints", "float_or_floats"):
        if k == "float_or_floats" and not isinstance(value, list):
            out = _as_float(value, where)
        else:
            if not isinstance(value, list):
                raise ConfigError(f"{where}: expected a list, got {_type_name(value)} ({value!r})")
            if spec.length is not None and len(value) != spec.length:
                raise ConfigError(f"{where}: expected {spec.length} values, got {len(value)}")
            if k == "ints":
                for i, v in enumerate(value):
                    if isinstance(v, bool) or not isinstance(v, int):
                        raise ConfigError(f"{where}[{i}]: expected an integer, got {_type_name(v)}")
                out = list(value)
            else:
                out = [_as_float(v, f"{where}[{i}]") for i, v in enumerate(value)]
    elif k == "map":
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {_type_name(value)}")
        out = {}
        if spec.open_keys:
            for key, v in value.items():
                out[str(key)] = validate(v, spec.values or Field("any"), f"{where}.{key}")
        else:
            children = spec.children or {}
            for key in value:
                if key not in children:
                    known = ", ".join(children)
                    raise ConfigError(f"{where}.{key}: unknown key (known here: {known})")
            for key, child in children.items():
                if key in value:
                    out[key] = validate(value[key], child, f"{where}.{key}")
                elif child.kind == "map" and isinstance(child.default, dict) and not child.open_keys:
                    out[key] = validate(dict(child.default), child, f"{where}.{key}")
                elif child.required:
                    raise ConfigError(f"{where}.{key}: missing required field" + (f" ({child.doc})" if child.doc else ""))
                else:
                    out[key] = child.default
    else:  # pragma: no cover - programming error in a spec
        raise AssertionError(f"unknown field kind {k}")
    for bound_check in _numeric_checks(spec):
        msg = bound_check(out)
        if msg:
            raise ConfigError(f"{where}: {msg}")
    if spec.check is not None and out is not None:
        msg = spec.check(out)
        if msg:
            raise ConfigError(f"{where}: {msg}")
    return out


def _numeric_checks(spec: Field):
    def values(x):
        if isinstance(x, list):
            return x
        if isinstance(x, int | float) and not isinstance(x, bool):
            return [x]
        return []

    if spec.minimum is not None:
        yield lambda x: next((f"must be >= {spec.minimum}, got {v}" for v in values(x) if v < spec.minimum), None)
    if spec.exclusive_minimum is not None:
        yield lambda x: next(
            (f"must be > {spec.exclusive_minimum}, got {v}" for v in values(x) if v <= spec.exclusive_minimum), None
        )
