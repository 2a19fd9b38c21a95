"""The sweep engine: plan the runs of a sweep (points x seeds), skip those already done, run the
others on an executor, and write results.csv, failures.json, plots and (with find_margin) margin.json.

Layout of an output directory:

    OUT/runs/<key>/summary.json    one per completed run (key: point.run_key), plus point.json (the
                                   swept values, seed, mode, host fingerprint of real-time runs) and,
                                   with executor.outputs: all, everything `hil simulate` writes
    OUT/results.csv                one row per completed run
    OUT/failures.json              the runs that failed, with one line each
    OUT/margin_<key>.png           margin to the bound against each swept key
    OUT/margin.json                find_margin: the bracket per combination of the other keys
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from . import executors, results
from . import point as pt
from .spec import BASE_KEY, Axis, SweepSpec, TMultiple, parse_time_value


@dataclass
class Run:
    values: dict[str, Any]  # the point's values as given (TMultiple for "0.25T")
    seed: int
    resolved: dict[str, Any] = field(default_factory=dict)  # the values as set in the config (seconds)
    in_T: dict[str, float] = field(default_factory=dict)  # resolved / the point's firmware.period_s
    key: str | None = None
    status: str = "pending"  # pending | done (executed now) | skipped (done before) | failed
    summary: dict[str, Any] | None = None
    error: str | None = None
    host: dict[str, Any] | None = None

    @property
    def label(self) -> str:
        vals = ", ".join(f"{k}={v}" for k, v in self.values.items())
        return f"{vals + ', ' if vals else ''}seed {self.seed}"

    @property
    def host_text(self) -> str:
        return pt.fingerprint_text(self.host)


class Progress:
    """A one-line bar on stderr when it is a terminal; otherwise a line every 10 % and per failure."""

    def __init__(self, total: int, label: str, stream=None, enabled: bool = True) -> None:
        self.total, self.label = total, label
        self.stream = stream or sys.stderr
        self.enabled = enabled and total > 0
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.n = self.failed = 0
        self.t0 = time.monotonic()
        self._last_decile = -1

    def update(self, run: Run) -> None:
        self.n += 1
        if run.status == "failed":
            self.failed += 1
        if not self.enabled:
            return
        if run.status == "failed":
            self._clear()
            print(f"hil sweep: run failed: {run.label}: {run.error}", file=self.stream, flush=True)
        frac = self.n / self.total
        elapsed = time.monotonic() - self.t0
        eta = elapsed / frac - elapsed if frac > 0 else 0.0
        text = (f"{self.label} {self.n}/{self.total}" + (f", {self.failed} failed" if self.failed else "")
                + f", {elapsed:.0f} s" + (f", ~{eta:.0f} s left" if self.n < self.total else ""))  # fmt: skip
        if self.tty:
            width = 30
            fill = int(round(width * frac))
            self.stream.write(f"\r[{'#' * fill}{'.' * (width - fill)}] {text}\x1b[K")
            if self.n == self.total:
                self.stream.write("\n")
            self.stream.flush()
        else:
            decile = int(10 * frac)
            if decile != self._last_decile:
                self._last_decile = decile
                print(text, file=self.stream, flush=True)

    def _clear(self) -> None:
        if self.tty:
            self.stream.write("\r\x1b[K")


def _get(doc: dict[str, Any], key: str) -> Any:
    node: Any = doc
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def plan(spec: SweepSpec, points: list[dict[str, Any]]) -> list[Run]:
    """One Run per point and seed, resolved and keyed; a point whose config does not validate is a
    failed run right away (one line naming it), the others are unaffected."""
    runs = []
    for values in points:
        for seed in spec.seeds:
            r = Run(values=dict(values), seed=seed)
            try:
                base = spec.base_of(values)
                doc, cfg = pt.resolve(base.doc, str(base.path), spec.overrides_of(values), seed, spec.seed_key,
                                      where=spec.path)  # fmt: skip
                for k in values:
                    r.resolved[k] = values[k] if k == BASE_KEY else _get(doc, k)
                    if isinstance(values[k], TMultiple):
                        r.in_T[k] = round(r.resolved[k] * 1e9) / cfg.lower_period_ns  # ns / ns: 0.9, not 0.8999...
                r.key = pt.run_key(cfg, seed, spec.mode)
            except Exception as e:  # noqa: BLE001 - one bad point must not stop the others
                r.status, r.error = "failed", pt.error_line(e)
                for k in values:
                    r.resolved.setdefault(k, values[k])
            runs.append(r)
    return runs


def _load_done(out: Path, key: str) -> dict[str, Any] | None:
    p = out / "runs" / key / "summary.json"
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def execute(spec: SweepSpec, runs: list[Run], out: Path, executor, progress: Progress | None = None) -> None:
    """Run the pending runs not already done in `out` (same key: done once, shared)."""
    todo: dict[str, list[Run]] = {}
    for r in runs:
        if r.status != "pending":
            if progress is not None and r.status == "failed":
                progress.update(r)
            continue
        s = _load_done(out, r.key)
        if s is not None:
            r.status, r.summary = "skipped", s
            r.host = _load_point_host(out, r.key)
            if progress is not None:
                progress.update(r)
            continue
        todo.setdefault(r.key, []).append(r)
    keys = list(todo)
    tasks = []
    for key in keys:
        r = todo[key][0]
        base = spec.base_of(r.values)
        tasks.append({
            "base_doc": base.doc, "base_path": str(base.path), "overrides": spec.overrides_of(r.values),
            "seed": r.seed, "seed_key": spec.seed_key, "mode": spec.mode,
            "outputs": "all" if spec.mode == "realtime" else spec.executor["outputs"],
            "out_dir": str((out / "runs" / key).resolve()),
        })  # fmt: skip

    def done(i: int, result: dict[str, Any]) -> None:
        key = keys[i]
        group = todo[key]
        if result.get("ok"):
            d = out / "runs" / key
            d.mkdir(parents=True, exist_ok=True)
            summary = result["summary"]
            head = group[0]
            pt.write_json(d / "point.json", {
                "sweep": spec.name, "base": str(spec.base_of(head.values).path), "values": {k: str(v) if isinstance(v, TMultiple) else v
                                                                            for k, v in head.values.items()},
                "resolved": head.resolved, "seed": head.seed, "seed_key": spec.seed_key, "mode": spec.mode,
                "key": key, "host": result.get("host")})  # fmt: skip
            if not (d / "summary.json").exists():  # outputs: summary, or a worker without our filesystem
                pt.write_json(d / "summary.json", summary)
            for r in group:
                r.status, r.summary, r.host = "done", summary, result.get("host")
        else:
            for r in group:
                r.status, r.error = "failed", f"{result.get('error')}"
        for r in group:
            if progress is not None:
                progress.update(r)

    executor.run(tasks, done)


def _load_point_host(out: Path, key: str) -> dict[str, Any] | None:
    try:
        return json.loads((out / "runs" / key / "point.json").read_text()).get("host")
    except (OSError, ValueError, AttributeError):
        return None


# --- find the margin -------------------------------------------------------------------------------


def _holds_all(rs: list[Run]) -> tuple[bool | None, str | None]:
    """(True/False, None) when every seed ran and has a bound; (None, why) otherwise."""
    for r in rs:
        if r.status == "failed":
            return None, f"{r.label}: {r.error}"
        if r.summary.get("bound_holds") is None:
            return None, f"{r.label}: the run has no error bound"
    return all(r.summary["bound_holds"] for r in rs), None


def _worst_margin(rs: list[Run]) -> float | None:
    ms = [results.metrics(r.summary)["margin"] for r in rs if r.summary]
    ms = [m for m in ms if m is not None]
    return min(ms) if ms else None


def parse_tolerance(text: str | float, axis: Axis, where: str) -> float:
    """In the axis's unit: multiples of T for an axis given in T ("0.01T" or 0.01), else its own."""
    v = parse_time_value(text, axis.key, where) if isinstance(text, str) else text
    if isinstance(v, TMultiple):
        if not axis.in_T:
            raise ConfigError(f"{where}: {text!r}: {axis.key} is swept in seconds, give the tolerance in seconds")
        return v.factor
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: {text!r}: expected a number") from None
    if not math.isfinite(x) or x <= 0:
        raise ConfigError(f"{where}: {text!r}: the tolerance must be a positive number")
    return x


def _axis_number(v: Any, axis: Axis, where: str) -> float:
    if isinstance(v, TMultiple):
        return v.factor
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(f"{where}: {axis.key} has a non-numeric value {v!r}: cannot bisect on it")
    return float(v)


def find_margin(spec: SweepSpec, key: str, out: Path, executor, tolerance: float | None = None,
                progress: bool = True) -> tuple[dict[str, Any], list[Run]]:  # fmt: skip
    """Bisection on one swept key for the largest value at which the bound holds for every seed,
    separately for each combination of the other swept keys; the range is [min, max] of the key's
    values in the sweep file. Returns (margin document, every run made)."""
    axis = spec.axis(key)
    where = f"{spec.path}: vary.{key}"
    nums = [_axis_number(v, axis, where) for v in axis.values]
    lo0, hi0 = min(nums), max(nums)
    if not hi0 > lo0:
        raise ConfigError(f"{where}: --find-margin needs at least two different values (the bisection range)")
    integer = all(isinstance(v, int) and not isinstance(v, bool) for v in axis.values)
    tol = tolerance if tolerance is not None else (hi0 - lo0) / 32.0
    if integer:
        tol = max(1.0, tol)
    others = [a for a in spec.axes if a.key != key]
    fixed_points = SweepSpec.points(_with_axes(spec, others))

    def value(x: float) -> Any:
        if axis.in_T:
            return TMultiple(x)
        return int(round(x)) if integer else x

    states = [{"fixed": f, "lo": lo0, "hi": hi0, "status": "pending", "evaluations": [], "error": None} for f in fixed_points]
    all_runs: list[Run] = []
    rnd = 0
    while True:
        want: list[tuple[dict, float]] = []
        for s in states:
            if s["status"] == "pending":
                want += [(s, lo0), (s, hi0)]
            elif s["status"] == "bracketed" and s["hi"] - s["lo"] > tol:
                mid = 0.5 * (s["lo"] + s["hi"])
                if integer:
                    mid = float(math.floor(mid))
                    if mid <= s["lo"]:
                        continue
                want.append((s, mid))
        if not want:
            break
        rnd += 1
        batch = [(s, x, plan(spec, [{**s["fixed"], key: value(x)}])) for s, x in want]
        runs = [r for _, _, rs in batch for r in rs]
        bar = Progress(len(runs), f"hil sweep: find-margin {key} round {rnd}", enabled=progress)
        execute(spec, runs, out, executor, bar)
        all_runs += runs
        first: dict[int, dict[float, bool]] = {}
        for s, x, rs in batch:
            holds, why = _holds_all(rs)
            s["evaluations"].append({"value": int(x) if integer else x, "holds_all_seeds": holds, "worst_margin": _worst_margin(rs),
                                     "keys": [r.key for r in rs]})  # fmt: skip
            if s["status"] == "error":
                continue
            if holds is None:
                s["status"], s["error"] = "error", why
            elif s["status"] == "pending":
                first.setdefault(id(s), {})[x] = holds
            elif holds:
                s["lo"] = x
            else:
                s["hi"] = x
        for s in states:
            if s["status"] == "pending":
                ends = first[id(s)]
                if not ends[lo0]:
                    s["status"] = "fails_at_low_end"
                elif ends[hi0]:
                    s["status"] = "holds_at_high_end"
                else:
                    s["status"] = "bracketed"
    out_results = []
    for s in states:
        st = s["status"]
        unit = "T" if axis.in_T else None
        out_results.append({
            "fixed": {k: _jsonable(v) for k, v in s["fixed"].items()},
            "status": st,
            "largest_holding": s["lo"] if st == "bracketed" else (hi0 if st == "holds_at_high_end" else None),
            "bracket": [s["lo"], s["hi"]] if st == "bracketed" else None,
            "unit": unit,
            "error": s["error"],
            "evaluations": s["evaluations"],
        })  # fmt: skip
    doc = {"key": key, "unit": "T (x firmware.period_s)" if axis.in_T else "as in the config", "range": [lo0, hi0],
           "tolerance": tol, "seeds": spec.seeds, "rounds": rnd, "results": out_results,
           "note": "bracket [lo, hi]: the bound holds for every seed at lo and fails for at least one at hi; "
                   "hi - lo <= tolerance"}  # fmt: skip
    return doc, all_runs


def _with_axes(spec: SweepSpec, axes: list[Axis]) -> SweepSpec:
    import copy

    s = copy.copy(spec)
    s.axes = axes
    return s


def _jsonable(v: Any) -> Any:
    return str(v) if isinstance(v, TMultiple) else v


# --- the whole sweep ---------------------------------------------------------------------------


@dataclass
class SweepResult:
    out: Path
    runs: list[Run]
    results_csv: Path
    failures_json: Path
    plots: list[Path]
    margin_json: Path | None = None
    margin: dict[str, Any] | None = None

    def counts(self) -> dict[str, int]:
        c = {"runs": len(self.runs), "executed": 0, "skipped": 0, "failed": 0}
        for r in self.runs:
            c[{"done": "executed", "skipped": "skipped", "failed": "failed"}[r.status]] += 1
        return c

    @property
    def failed(self) -> list[Run]:
        return [r for r in self.runs if r.status == "failed"]

    def to_json(self) -> dict[str, Any]:
        return {
            "out": str(self.out),
            "results_csv": str(self.results_csv),
            "failures_json": str(self.failures_json),
            "plots": [str(p) for p in self.plots],
            "margin_json": str(self.margin_json) if self.margin_json else None,
            "counts": self.counts(),
            "failed": [{"point": {k: _jsonable(v) for k, v in r.values.items()}, "seed": r.seed, "error": r.error}
                       for r in self.failed],  # fmt: skip
            "margin": self.margin,
        }


def run_sweep(spec: SweepSpec, out: str | Path, *, executor: str | None = None, scheduler: Any = None,
              workers: int | None = None, find_margin_key: str | None = None, tolerance: str | float | None = None,
              plots: bool = True, progress: bool = True) -> SweepResult:  # fmt: skip
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    kind = executor or spec.executor["kind"]
    sched = scheduler if scheduler is not None else spec.executor["scheduler"]
    tol = None
    if find_margin_key is not None:
        axis = spec.axis(find_margin_key)
        if tolerance is not None:
            tol = parse_tolerance(tolerance, axis, "--tolerance")
    ex = executors.make(kind, workers=workers or spec.executor["workers"], scheduler=sched, mode=spec.mode)
    try:
        margin = margin_path = None
        if find_margin_key is None:
            runs = plan(spec, spec.points())
            execute(spec, runs, out, ex, Progress(len(runs), f"hil sweep {spec.name}:", enabled=progress))
        else:
            margin, runs = find_margin(spec, find_margin_key, out, ex, tol, progress)
            margin_path = out / "margin.json"
            pt.write_json(margin_path, margin)
    finally:
        ex.close()
    csv_path = out / "results.csv"
    tmp = out / ".results.csv.tmp"
    tmp.write_text(results.csv_text(spec.axes, runs, with_host=spec.mode == "realtime"))
    tmp.replace(csv_path)
    fail_path = out / "failures.json"
    pt.write_json(fail_path, [{"point": {k: _jsonable(v) for k, v in r.values.items()}, "seed": r.seed, "error": r.error}
                              for r in runs if r.status == "failed"])  # fmt: skip
    written = results.plot_margins(spec.axes, runs, out, spec.name) if plots and spec.axes else []
    return SweepResult(out, runs, csv_path, fail_path, written, margin_path, margin)
