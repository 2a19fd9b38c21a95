"""Sweep files: which base config, which keys to vary, how many seeds, which executor.

A sweep file is one YAML mapping, validated strictly (hil.schema), every mistake one line naming the
sweep file and the field:

    name: ch5_delay_small            # optional, default: the file's stem
    base: ch5_fig5_4                 # config path relative to this file, or a shipped example name
                                     # (or vary the base itself: `vary: {base: [...]}`, below)
    mode: virtual                    # virtual (hil simulate, points in parallel) | realtime (one at a time)
    seeds: 3                         # N -> seeds 1..N, or an explicit list [4, 8, 15]
    seed_key: null                   # where the seed goes; default timing.seed if the config schema has a
                                     # `timing` section, else design.seed
    set:                             # fixed overrides applied to every point (dotted keys)
      duration_s: 0.2
      design.samples: 200
    vary:                            # the cartesian product of these, in this order (last fastest)
      firmware.computation_delay_s: [0, 0.25T, 0.5T, 0.75T]       # list; "0.25T" = 0.25 x firmware.period_s
      firmware.w: {grid: [0.9, 1.1, 3]}                           # grid: [start, stop, num] (linspace)
      arm.initial_error: {random: uniform, range: [0, 0.04], count: 3, seed: 7}
    executor:
      kind: local                    # local (processes, all CPUs of this process's affinity) | dask
      workers: null                  # local: number of processes (default: all allowed CPUs)
      scheduler: null                # dask: scheduler address, e.g. tcp://127.0.0.1:8786
      outputs: all                   # all: each run writes its full outputs (time series, trace) into
                                     # runs/<key>/; summary: only summary.json (clusters without a shared
                                     # filesystem: the worker returns the summary, this process writes it)

The base config may itself be an axis (then without a top-level `base:`): a list of configs, or a
mapping from each config to the fixed overrides of its own points (applied after `set:`; a key may not
be both in `set:` and a base's overrides, nor in `vary`):

    vary:
      base: [ch6_case_i, ch6_case_ii]
      # or:  base: {ch6_case_i: {firmware.period_s: 0.0021}, ch6_case_ii: {firmware.period_s: 0.0004}}

results.csv then has a `base` column (the name as written); each run's key is still the hash of its
resolved config and seed, so a sweep resumes as before.

Values with a unit suffix `T` ("0.25T", "T", "1.5 T") are allowed for keys ending in `_s` and mean
multiples of the point's `firmware.period_s` (after the point's other overrides, so sweeping the
period and a delay in T together works). `grid` start/stop may use it too (both or neither).
Random values: `uniform` or `loguniform` over `range`, `count` draws from numpy's default_rng(seed)
(seed default 0), in draw order. Keys whose schema field is an integer get integer values.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..errors import ConfigError
from ..schema import Field, validate
from . import point as pt

F = Field

_T_RE = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)?\s*\*?\s*T\s*$")


def _seeds_check(v: Any) -> str | None:
    if isinstance(v, bool):
        return "expected a positive integer N or a list of integers"
    if isinstance(v, int):
        return None if v >= 1 else f"must be >= 1, got {v}"
    if isinstance(v, list) and v and all(isinstance(s, int) and not isinstance(s, bool) for s in v):
        return None if len(set(v)) == len(v) else "seeds must be distinct"
    return "expected a positive integer N or a non-empty list of integers"


SWEEP_SCHEMA = F(
    "map",
    children={
        "name": F("str", default=None, nullable=True),
        "description": F("str", default="", nullable=True),
        "base": F("str", default=None, nullable=True,
                  doc="base config: a path relative to the sweep file, or a shipped example name"),
        "mode": F("enum", choices=("virtual", "realtime"), default="virtual"),
        "seeds": F("any", default=1, check=_seeds_check, doc="N (seeds 1..N) or a list of integers"),
        "seed_key": F("str", default=None, nullable=True),
        "set": F("map", default={}, open_keys=True, values=F("any")),
        "vary": F("map", default={}, open_keys=True, values=F("any")),
        "executor": F(
            "map",
            default={},
            children={
                "kind": F("enum", choices=("local", "dask"), default="local"),
                "workers": F("int", default=None, nullable=True, minimum=1),
                "scheduler": F("str", default=None, nullable=True, doc="dask scheduler address"),
                "outputs": F("enum", choices=("all", "summary"), default="all"),
            },
        ),
    },
)


@dataclass(frozen=True)
class TMultiple:
    """A time given as a multiple of the point's firmware.period_s ("0.25T")."""

    factor: float

    def __str__(self) -> str:
        return f"{self.factor:g}T"


@dataclass
class Axis:
    key: str
    values: list[Any]  # numbers, strings, ... or TMultiple

    @property
    def in_T(self) -> bool:
        return any(isinstance(v, TMultiple) for v in self.values)


BASE_KEY = "base"  # the axis that varies the base config itself


@dataclass
class Base:
    """One base config of a sweep: its name as written, where it is, its mapping, its own overrides."""

    name: str
    path: Path
    doc: dict[str, Any]
    fixed: dict[str, Any] = field(default_factory=dict)


@dataclass
class SweepSpec:
    path: str
    name: str
    base_path: Path  # the (first) base config
    base_doc: dict[str, Any]
    mode: str
    seeds: list[int]
    seed_key: str
    fixed: dict[str, Any]
    axes: list[Axis]
    executor: dict[str, Any]
    description: str = ""
    raw: dict[str, Any] = field(default_factory=dict)
    bases: dict[str, Base] = field(default_factory=dict)  # name -> base; one entry unless vary.base

    def base_of(self, values: dict[str, Any]) -> Base:
        """The base config of a point (its `base` value when the base is swept)."""
        name = values.get(BASE_KEY)
        if name is None:
            return next(iter(self.bases.values())) if self.bases else Base("", self.base_path, self.base_doc)
        return self.bases[name]

    def overrides_of(self, values: dict[str, Any]) -> dict[str, Any]:
        """The dotted overrides of a point: `set:`, then its base's own, then its swept values."""
        return {**self.fixed, **self.base_of(values).fixed, **{k: v for k, v in values.items() if k != BASE_KEY}}

    def points(self) -> list[dict[str, Any]]:
        """The cartesian product of the axes, in order (last axis fastest): one {key: given value} each."""
        if not self.axes:
            return [{}]
        return [dict(zip((a.key for a in self.axes), combo)) for combo in product(*(a.values for a in self.axes))]

    def axis(self, key: str) -> Axis:
        for a in self.axes:
            if a.key == key:
                return a
        raise ConfigError(f"{self.path}: {key}: not one of the keys in vary ({', '.join(a.key for a in self.axes) or 'none'})")


def parse_time_value(v: Any, key: str, where: str) -> Any:
    """"0.25T" -> TMultiple(0.25) for a `*_s` key; anything else unchanged."""
    if isinstance(v, str) and _T_RE.match(v):
        if not key.endswith("_s"):
            raise ConfigError(f"{where}: {v!r}: the T suffix (x firmware.period_s) is only for keys ending in _s")
        m = _T_RE.match(v)
        return TMultiple(float(m.group(1)) if m.group(1) else 1.0)
    return v


def _number(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise ConfigError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _axis_values(key: str, entry: Any, where: str, kind: str) -> list[Any]:
    as_int = kind == "int"

    def coerce(x: float) -> Any:
        return int(round(x)) if as_int else float(x)

    if isinstance(entry, list):
        if not entry:
            raise ConfigError(f"{where}: empty list of values")
        vals = [parse_time_value(v, key, f"{where}[{i}]") for i, v in enumerate(entry)]
        if any(isinstance(v, TMultiple) for v in vals):
            for i, v in enumerate(vals):
                if isinstance(v, TMultiple):
                    continue
                if isinstance(v, int | float) and not isinstance(v, bool) and v == 0:
                    vals[i] = TMultiple(0.0)  # 0 is 0 in either unit
                else:
                    raise ConfigError(f"{where}[{i}]: {v!r}: give all values of an axis in T or all in seconds")
        return vals
    if not isinstance(entry, dict):
        return [parse_time_value(entry, key, where)]  # one fixed value
    if "grid" in entry:
        extra = set(entry) - {"grid"}
        if extra:
            raise ConfigError(f"{where}.{sorted(extra)[0]}: unknown key (a grid is {{grid: [start, stop, num]}})")
        g = entry["grid"]
        if not isinstance(g, list) or len(g) != 3:
            raise ConfigError(f"{where}.grid: expected [start, stop, num]")
        a = parse_time_value(g[0], key, f"{where}.grid[0]")
        b = parse_time_value(g[1], key, f"{where}.grid[1]")
        num = g[2]
        if isinstance(num, bool) or not isinstance(num, int) or num < 1:
            raise ConfigError(f"{where}.grid[2]: num must be a positive integer, got {num!r}")
        if isinstance(a, TMultiple) != isinstance(b, TMultiple):
            raise ConfigError(f"{where}.grid: give start and stop both in T or both in seconds")
        if isinstance(a, TMultiple):
            return [TMultiple(float(x)) for x in np.linspace(a.factor, b.factor, num)]
        lo, hi = _number(a, f"{where}.grid[0]"), _number(b, f"{where}.grid[1]")
        return [coerce(x) for x in np.linspace(lo, hi, num)]
    if "random" in entry:
        spec = F(
            "map",
            children={
                "random": F("enum", choices=("uniform", "loguniform")),
                "range": F("floats", length=2),
                "count": F("int", minimum=1),
                "seed": F("int", default=0),
            },
        )
        d = validate(entry, spec, where)
        lo, hi = d["range"]
        if lo > hi:
            raise ConfigError(f"{where}.range: min {lo} is above max {hi}")
        rng = np.random.default_rng(d["seed"])
        if d["random"] == "uniform":
            xs = rng.uniform(lo, hi, d["count"])
        else:
            if lo <= 0:
                raise ConfigError(f"{where}.range: loguniform needs a positive range, got [{lo}, {hi}]")
            xs = np.exp(rng.uniform(math.log(lo), math.log(hi), d["count"]))
        return [coerce(x) for x in xs]
    raise ConfigError(f"{where}: expected a list of values, {{grid: [start, stop, num]}} or {{random: uniform, range, count, seed}}")


def load(path: str | Path) -> SweepSpec:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"{path}{where}: YAML syntax error: {problem}") from None
    return from_mapping(doc, str(path))


def from_mapping(doc: Any, path: str = "<sweep>") -> SweepSpec:
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    raw = validate(doc, SWEEP_SCHEMA, path)
    seed_key = raw["seed_key"] or pt.default_seed_key()
    pt.check_key(seed_key, f"{path}: seed_key")
    fixed: dict[str, Any] = {}
    for key, v in raw["set"].items():
        pt.check_key(key, f"{path}: set.{key}")
        fixed[key] = parse_time_value(v, key, f"{path}: set.{key}")
    bases = _bases(raw, path, fixed, seed_key)
    axes = []
    for key, entry in raw["vary"].items():
        if key == BASE_KEY:
            axes.append(Axis(key, list(bases)))
            continue
        for b in bases.values():
            if key in b.fixed:
                raise ConfigError(f"{path}: vary.{key}: also given in vary.base.{b.name}")
        field_ = pt.check_key(key, f"{path}: vary.{key}")
        if key == seed_key:
            raise ConfigError(f"{path}: vary.{key}: this is the seed key; give the seeds with `seeds:`")
        if key in fixed:
            raise ConfigError(f"{path}: vary.{key}: also given in set")
        kind = field_.kind if field_ is not None else "any"
        axes.append(Axis(key, _axis_values(key, entry, f"{path}: vary.{key}", kind)))
    seeds = list(range(1, raw["seeds"] + 1)) if isinstance(raw["seeds"], int) else list(raw["seeds"])
    if seed_key in fixed:
        raise ConfigError(f"{path}: set.{seed_key}: this is the seed key; give the seeds with `seeds:`")
    ex = raw["executor"]
    if ex["kind"] == "local" and ex["scheduler"] is not None:
        raise ConfigError(f"{path}: executor.scheduler: only for kind dask")
    first = next(iter(bases.values()))
    return SweepSpec(
        path=path,
        name=raw["name"] or Path(path).stem,
        base_path=first.path,
        base_doc=first.doc,
        mode=raw["mode"],
        seeds=seeds,
        seed_key=seed_key,
        fixed=fixed,
        axes=axes,
        executor=dict(ex),
        description=raw["description"] or "",
        raw=raw,
        bases=bases,
    )


def _bases(raw: dict[str, Any], path: str, fixed: dict[str, Any], seed_key: str) -> dict[str, Base]:
    """The top-level `base:`, or the values of `vary.base` (a list, or a mapping to each one's overrides)."""
    sweep_dir = Path(path).parent
    entry = raw["vary"].get(BASE_KEY)
    if entry is None:
        if raw["base"] is None:
            raise ConfigError(f"{path}: base: missing (a config path or example name, or a list in vary.base)")
        p = _resolve_base(raw["base"], sweep_dir, path)
        return {raw["base"]: Base(raw["base"], p, pt.read_config_doc(p))}
    where = f"{path}: vary.{BASE_KEY}"
    if raw["base"] is not None:
        raise ConfigError(f"{path}: base: give the base config here or in vary.{BASE_KEY}, not both")
    if isinstance(entry, list):
        items = [(name, None) for name in entry]
    elif isinstance(entry, dict):
        items = list(entry.items())
    else:
        raise ConfigError(f"{where}: expected a list of configs, or a mapping from each config to its overrides")
    if not items:
        raise ConfigError(f"{where}: empty list of configs")
    bases: dict[str, Base] = {}
    for i, (name, over) in enumerate(items):
        w = f"{where}[{i}]" if isinstance(entry, list) else f"{where}.{name}"
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{w}: expected a config path or example name, got {name!r}")
        if name in bases:
            raise ConfigError(f"{w}: {name} is given twice")
        if over is None:
            over = {}
        if not isinstance(over, dict):
            raise ConfigError(f"{w}: expected a mapping of dotted config keys to values (this base's overrides), got {over!r}")
        own: dict[str, Any] = {}
        for key, v in over.items():
            if not isinstance(key, str):
                raise ConfigError(f"{w}: {key!r} is not a dotted config key")
            pt.check_key(key, f"{w}.{key}")
            if key in fixed:
                raise ConfigError(f"{w}.{key}: also given in set")
            if key == seed_key:
                raise ConfigError(f"{w}.{key}: this is the seed key; give the seeds with `seeds:`")
            own[key] = parse_time_value(v, key, f"{w}.{key}")
        p = _resolve_base(name, sweep_dir, w, label="")
        bases[name] = Base(name, p, pt.read_config_doc(p), own)
    return bases


def _resolve_base(base: str, sweep_dir: Path, where: str, label: str = "base: ") -> Path:
    from ..config import resolve_path

    local = sweep_dir / base
    if local.is_file():
        return local
    try:
        return resolve_path(base)
    except ConfigError:
        raise ConfigError(f"{where}: {label}{base}: no such config (relative to the sweep file, or a shipped example)") from None
