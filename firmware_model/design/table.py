"""Result table of a design procedure: ordered entries (value, where it came from, what the thesis
printed) plus pass/fail checks, with JSON-ready and human-readable renderings."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

Value = float | list[float] | None

COMPUTED = "computed"
GIVEN = "given"


class DesignError(ValueError):
    """The specification cannot be met (e.g. precision below eps_min); `table` holds what was computed."""

    def __init__(self, message: str, table: DesignTable | None = None):
        super().__init__(message)
        self.table = table


@dataclass
class Entry:
    name: str
    symbol: str
    equation: str
    value: Value
    source: str = COMPUTED
    computed_value: Value = None
    printed_value: Value = None
    note: str = ""


@dataclass
class Check:
    name: str
    holds: bool
    detail: str
    equation: str = ""


@dataclass
class DesignTable:
    title: str
    entries: list[Entry] = field(default_factory=list)
    checks: list[Check] = field(default_factory=list)
    #: how the worst cases were sampled (counts, seed, sets), for the record
    info: dict[str, Any] = field(default_factory=dict)

    def add(
        self,
        name: str,
        symbol: str,
        equation: str,
        computed: Value,
        *,
        given: Value = None,
        printed: Value = None,
        note: str = "",
        worst_case: bool = False,
    ) -> Entry:
        if any(e.name == name for e in self.entries):
            raise ValueError(f"duplicate entry {name!r}")
        computed = _clean(computed)
        given = _clean(given)
        printed = _clean(printed)
        notes = [note] if note else []
        if given is not None:
            value, source = given, GIVEN
        else:
            value, source = computed, COMPUTED
        cmp = compare_note(computed, printed, label="computed worst case" if worst_case else "computed")
        if cmp:
            notes.append(cmp)
        entry = Entry(name, symbol, equation, value, source, computed, printed, "; ".join(notes))
        self.entries.append(entry)
        return entry

    def check(self, name: str, holds: bool, detail: str, equation: str = "") -> Check:
        c = Check(name, bool(holds), detail, equation)
        self.checks.append(c)
        return c

    def __getitem__(self, name: str) -> Entry:
        for e in self.entries:
            if e.name == name:
                return e
        raise KeyError(name)

    def __contains__(self, name: str) -> bool:
        return any(e.name == name for e in self.entries)

    def value(self, name: str) -> Any:
        return self[name].value

    def get_check(self, name: str) -> Check:
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(name)

    @property
    def ok(self) -> bool:
        return all(c.holds for c in self.checks)

    def to_dict(self) -> dict[str, Any]:
        return {
            "title": self.title,
            "entries": [
                {
                    "name": e.name,
                    "symbol": e.symbol,
                    "equation": e.equation,
                    "value": _json(e.value),
                    "source": e.source,
                    "computed_value": _json(e.computed_value),
                    "printed_value": _json(e.printed_value),
                    "note": e.note,
                }
                for e in self.entries
            ],
            "checks": [
                {"name": c.name, "equation": c.equation, "holds": c.holds, "detail": c.detail}
                for c in self.checks
            ],
            "ok": self.ok,
            "info": _json(self.info),
        }

    def format_text(self) -> str:
        rows = [("name", "eq.", "value", "source", "computed", "printed", "note")]
        for e in self.entries:
            rows.append(
                (
                    f"{e.name} ({e.symbol})" if e.symbol and e.symbol != e.name else e.name,
                    e.equation,
                    fmt(e.value),
                    e.source,
                    fmt(e.computed_value) if e.source == GIVEN else "",
                    fmt(e.printed_value) if e.printed_value is not None else "",
                    e.note,
                )
            )
        widths = [max(len(r[i]) for r in rows) for i in range(6)]
        lines = [self.title, "=" * len(self.title)]
        for k, r in enumerate(rows):
            lines.append("  ".join(r[i].ljust(widths[i]) for i in range(6)) + ("  " + r[6] if r[6] else ""))
            if k == 0:
                lines.append("  ".join("-" * w for w in widths))
        if self.checks:
            lines.append("")
            lines.append("checks:")
            for c in self.checks:
                eq = f" {c.equation}" if c.equation else ""
                lines.append(f"  [{'ok' if c.holds else 'FAIL'}] {c.name}{eq}: {c.detail}")
        return "\n".join(lines)


def fmt(v: Value, digits: int = 5) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return "[" + ", ".join(fmt(x, digits) for x in v) + "]"
    if math.isnan(v) or math.isinf(v):
        return str(v)
    return f"{v:.{digits}g}"


def compare_note(computed: Value, printed: Value, rel_tol: float = 0.01, label: str = "computed") -> str:
    """Say how the computed value relates to the printed one (empty when either is missing)."""
    if computed is None or printed is None:
        return ""
    if isinstance(printed, list) or isinstance(computed, list):
        cs = computed if isinstance(computed, list) else [computed]
        ps = printed if isinstance(printed, list) else [printed]
        if len(cs) != len(ps):
            return f"computed has {len(cs)} elements, printed {len(ps)}"
        off = [i for i, (c, p) in enumerate(zip(cs, ps)) if not _close(c, p, rel_tol)]
        if not off:
            return f"computed agrees with printed within {rel_tol:.0%} element-wise"
        parts = ", ".join(f"[{i}] {fmt(cs[i], 4)} vs {fmt(ps[i], 4)}" for i in off)
        return f"computed differs from printed at {parts}"
    rel = _rel(computed, printed)
    if _close(computed, printed, rel_tol):
        return f"computed {fmt(computed, 5)} vs printed {fmt(printed, 5)} ({rel:+.2%})"
    return f"{label} {fmt(computed, 4)} differs from printed {fmt(printed, 4)} ({rel:+.1%})"


def _rel(c: float, p: float) -> float:
    if p == 0.0:
        return 0.0 if c == 0.0 else math.inf
    return (c - p) / abs(p)


def _close(c: float, p: float, rel_tol: float) -> bool:
    return math.isfinite(c) and abs(_rel(c, p)) <= rel_tol


def _clean(v: Any) -> Value:
    if v is None:
        return None
    if isinstance(v, (list, tuple)) or (hasattr(v, "tolist") and getattr(v, "ndim", 0) > 0):
        return [float(x) for x in (v.tolist() if hasattr(v, "tolist") else v)]
    return float(v)


def _json(v: Any) -> Any:
    # JSON has no inf/nan: spell them out rather than silently dropping the information
    if isinstance(v, float):
        return v if math.isfinite(v) else str(v)
    if isinstance(v, dict):
        return {str(k): _json(x) for k, x in v.items()}
    if isinstance(v, Sequence) and not isinstance(v, str):
        return [_json(x) for x in v]
    if hasattr(v, "tolist"):
        return _json(v.tolist())
    return v
