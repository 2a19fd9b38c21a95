"""Result table of a design procedure: ordered entries (value, where it came from, what the thesis
printed) plus pass/fail checks, the two readings of the state sets side by side (`Readings`) and
a one-line `Verdict`, with JSON-ready and human-readable renderings (the text fits `WIDTH` columns)."""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

Value = float | list[float] | None

COMPUTED = "computed"
GIVEN = "given"

#: columns of the text rendering
WIDTH = 100

#: readings of the state sets over which the worst cases are taken (see ch5.py, ch6.py)
STATE_SETS = ("mechanical", "tube")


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

    @property
    def label(self) -> str:
        """The check as the verdict names it: equation first, e.g. "(6.44) eps lam > gamma"."""
        eq = self.equation.split(",")[-1].strip() if self.equation else ""
        return f"{eq} {self.name}" if eq.startswith("(") else self.name


@dataclass(frozen=True)
class Verdict:
    """What the design means for the run: `ok` (every check holds), the labels of the failed
    checks, whether the theorem then guarantees the bound (`guaranteed`: ok and the loop inside the
    theorem's scope), the reading of the state sets in force, and one line saying all that."""

    ok: bool
    failed: tuple[str, ...]
    guaranteed: bool
    state_set: str | None
    text: str

    def to_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "failed": list(self.failed), "guaranteed": self.guaranteed,
                "state_set": self.state_set, "text": self.text}  # fmt: skip


@dataclass
class Readings:
    """Quantities computed under both readings of the state sets, side by side; `in_force` is the
    one the checks and the run are held to (`design.state_set`)."""

    in_force: str
    rows: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.in_force not in STATE_SETS:
            raise ValueError(f"state_set must be one of {list(STATE_SETS)}, got {self.in_force!r}")

    def add(self, label: str, **values: Any) -> None:
        bad = sorted(set(values) - set(STATE_SETS))
        if bad:
            raise ValueError(f"unknown readings {bad}")
        self.rows.append((label, dict(values)))

    def set(self, label: str, **values: Any) -> None:
        for lab, vals in self.rows:
            if lab == label:
                vals.update(values)
                return
        raise KeyError(label)

    def get(self, label: str, reading: str) -> Any:
        for lab, vals in self.rows:
            if lab == label:
                return vals.get(reading)
        raise KeyError(label)

    def to_dict(self) -> dict[str, Any]:
        return {
            "in_force": self.in_force,
            "rows": [{"quantity": lab, **{k: _json(_clean_any(v)) for k, v in vals.items()}} for lab, vals in self.rows],
            "notes": list(self.notes),
        }

    def format_lines(self) -> list[str]:
        heads = [f"{r} (in force)" if r == self.in_force else r for r in STATE_SETS]
        cells = [[_cell(vals.get(r)) for r in STATE_SETS] for _, vals in self.rows]
        w0 = max([len("quantity")] + [len(lab) for lab, _ in self.rows])
        ws = [max([len(h)] + [len(c[i]) for c in cells]) for i, h in enumerate(heads)]
        out = ["", f"state sets, both readings (design.state_set = {self.in_force}):"]
        if 2 + w0 + sum(2 + w for w in ws) <= WIDTH:
            out.append(("  " + "quantity".ljust(w0) + "".join("  " + h.ljust(w) for h, w in zip(heads, ws))).rstrip())
            out.append("  " + "-" * w0 + "".join("  " + "-" * w for w in ws))
            for (lab, _), c in zip(self.rows, cells):
                out.append(("  " + lab.ljust(w0) + "".join("  " + x.ljust(w) for x, w in zip(c, ws))).rstrip())
        else:  # stacked: one line per reading
            for (lab, _), c in zip(self.rows, cells):
                out.append(_wrap(lab, "  ", "    "))
                for h, x in zip(heads, c):
                    out.append(_wrap(f"{h}: {x}", "    ", "      "))
        out.extend(_wrap(note, "  ", "    ") for note in self.notes)
        return out


@dataclass
class DesignTable:
    title: str
    entries: list[Entry] = field(default_factory=list)
    checks: list[Check] = field(default_factory=list)
    #: how the worst cases were sampled (counts, seed, sets), for the record
    info: dict[str, Any] = field(default_factory=dict)
    #: the theorem whose checks these are, e.g. "Theorem 6.1"
    theorem: str = ""
    #: what it guarantees when every check holds, e.g. "||e(t)|| < eps = 0.0045 for all t >= 0"
    guarantee: str = ""
    #: the specified precision the run is held to, e.g. "eps = 0.0045"
    target: str = ""
    #: an assumption of the theorem the loop does (in_scope) or does not (not in_scope) meet
    scope: str = ""
    in_scope: bool = True
    #: both readings of the state sets, where the procedure has them
    readings: Readings | None = None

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

    def verdict(self) -> Verdict:
        """One line on what the checks mean for the bound (see `Verdict`)."""
        failed = tuple(c.label for c in self.checks if not c.holds)
        state_set = self.readings.in_force if self.readings is not None else None
        under = f" under the {state_set} reading" if state_set else ""
        theorem = self.theorem or "the theory"
        target = self.target or "the specified precision"
        sym = target.split("=")[0].strip()
        if failed:
            names = _join(failed)
            verb = "fails" if len(failed) == 1 else "fail"
            text = (f"design: {names} {verb}{under}: {theorem} guarantees nothing for {target}; "
                    f"the run is held to {sym} as a target only")  # fmt: skip
            return Verdict(False, failed, False, state_set, text)
        n = len(self.checks)
        head = {0: "design: no checks apply", 1: f"design: the one check passes{under}"}.get(
            n, f"design: all {n} checks pass{under}")
        if not self.in_scope:
            text = f"{head}, but {self.scope}: {target} is a design target, not a guarantee"
            return Verdict(True, (), False, state_set, text)
        text = f"{head}: {theorem} guarantees {self.guarantee or target}"
        if self.scope:
            text += f" ({self.scope})"
        return Verdict(True, (), True, state_set, text)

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
            "state_set": self.readings.in_force if self.readings is not None else None,
            "readings": self.readings.to_dict() if self.readings is not None else None,
            "verdict": self.verdict().to_dict(),
            "info": _json(self.info),
        }

    def format_text(self) -> str:
        """The table in at most WIDTH columns: one line per entry (label, equation, value, source),
        then the computed value beside a given one, the printed value and the note, indented and
        wrapped; the checks; both readings of the state sets; the verdict line last."""
        labels = [f"{e.name} ({e.symbol})" if e.symbol and e.symbol != e.name else e.name for e in self.entries]
        w_label = min(40, max([len("name")] + [len(x) for x in labels]))
        w_eq = max([len("eq.")] + [len(e.equation) for e in self.entries])
        lines = _wrap(self.title, "", "").split("\n")
        lines.append("=" * min(WIDTH, len(self.title)))
        lines.append(f"{'name'.ljust(w_label)}  {'eq.'.ljust(w_eq)}  value [source]; computed / printed / note below")
        lines.append("-" * min(WIDTH, w_label + w_eq + 51))
        for label, e in zip(labels, self.entries):
            head = f"{label.ljust(w_label)}  {e.equation.ljust(w_eq)}  "
            if len(label) > w_label:  # long label on its own line
                lines.append(_wrap(label, "", "    "))
                head = " " * w_label + f"  {e.equation.ljust(w_eq)}  "
            lines.append(_wrap(f"{fmt(e.value)} [{e.source}]", head, " " * len(head)))
            detail = []
            if e.source == GIVEN and e.computed_value is not None and e.computed_value != e.value:
                detail.append(f"computed {fmt(e.computed_value)}")
            if e.printed_value is not None:
                detail.append(f"printed {fmt(e.printed_value)}")
            if e.note:
                detail.append(e.note)
            if detail:
                lines.append(_wrap("; ".join(detail), "    ", "    "))
        if self.checks:
            lines.append("")
            lines.append("checks:")
            for c in self.checks:
                eq = f" {c.equation}" if c.equation else ""
                lines.append(_wrap(f"[{'ok' if c.holds else 'FAIL'}] {c.name}{eq}: {c.detail}", "  ", "      "))
        if self.readings is not None:
            lines.extend(self.readings.format_lines())
        return "\n".join(lines)


def _wrap(text: str, first: str, rest: str) -> str:
    return textwrap.fill(text, WIDTH, initial_indent=first, subsequent_indent=rest,
                         break_long_words=True, break_on_hyphens=False)  # fmt: skip


def _join(names: Sequence[str]) -> str:
    names = list(names)
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def _cell(v: Any) -> str:
    if isinstance(v, bool):
        return "holds" if v else "fails"
    if isinstance(v, str):
        return v
    return fmt(_clean(v))


def _clean_any(v: Any) -> Any:
    return v if isinstance(v, (bool, str)) else _clean(v)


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
