"""Operation-count model of the computation time: Table 6.1 of the thesis (sec. 6.5).

Table 6.1 gives, for an n-joint arm with rotational joints (Newton-Euler formulation), the number
of multiplications and additions per sample of each loop:

=================================  ========================  ======================
method / loop                       multiplications           additions
=================================  ========================  ======================
hierarchical, upper level loop      12 n^2 + 190 n - 71       7 n^2 + 174 n - 97
hierarchical, lower level loop      n^2 + 5 n + 5 + p         n^2 + 9 n + 2
non-hierarchical (its one loop)     137 n - 15 + p            112 n - 20
=================================  ========================  ======================

`p` is the number of extra multiplications of the weighting function (6.22), W = (||s~|| / delta)^p
(p multiplications for an integer exponent p): a config value, not derived here. The thesis does not
count the desired trajectory and the switching gain g (they depend on the trajectory and on g).

Table 6.2 prints these for n = 3 and n = 6; `TABLE_6_2_PRINTED` holds the printed numbers and the
tests recompute them from the formulas (every count matches; the printed ratio 16.5 for the upper
loop at n = 6 is 2700 / 163 = 16.56, i.e. truncated, while 9.0 for the non-hierarchical law at
n = 6 is 1459 / 163 = 8.95 rounded: the table's ratios use no single rounding rule).

The computation time of a loop is `mul * t_mul + add * t_add` (integer ns per operation). Chapter 2
gives no operation counts for its laws: the one timing figure of the thesis's rig, the 1.36 ms
sampling period of sec. 2.5 (adaptive robust law, 2-link DD arm, NEC PC-9801DA with an 80387), is
calibrated here on the non-hierarchical Ch.6 law at n = 2 (`thesis_rig_time_per_operation`), under
the assumption that the computation filled the sampling period (so it is an upper bound on the
time per operation of that rig).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

# schemes of hil.config.SCHEMES that Table 6.1 covers, and their loops
TABLE_SCHEMES = {
    "ch6_hierarchical": ("upper", "lower"),
    "ch6_nonhierarchical": ("lower",),
}

SEC_2_5_SAMPLE_NS = 1_360_000  # sec. 2.5: "Sampling period is 1.36 ms" (adaptive robust law)


@dataclass(frozen=True)
class OpCount:
    mul: int
    add: int

    @property
    def total(self) -> int:
        return self.mul + self.add

    def time_ns(self, time_per_mul_ns: int, time_per_add_ns: int) -> int:
        """Computation time of these operations at the given (integer ns) time per operation."""
        return self.mul * time_per_mul_ns + self.add * time_per_add_ns


def hierarchical_upper(n: int) -> OpCount:
    """Table 6.1: linearizing input (6.14) and the inertia estimate (6.24), Newton-Euler."""
    return OpCount(12 * n * n + 190 * n - 71, 7 * n * n + 174 * n - 97)


def hierarchical_lower(n: int, p: int) -> OpCount:
    """Table 6.1: approximated desired trajectory (6.11)-(6.12), switching input (6.25), weighting
    function (6.22), total input (6.13)."""
    return OpCount(n * n + 5 * n + 5 + p, n * n + 9 * n + 2)


def nonhierarchical(n: int, p: int) -> OpCount:
    """Table 6.1: (6.14) and (6.23) combined into one Newton-Euler pass (footnote of sec. 6.5)."""
    return OpCount(137 * n - 15 + p, 112 * n - 20)


def counts(scheme: str, loop: str, n: int, p: int = 0) -> OpCount:
    """Operation counts of one sample of `loop` ("upper" | "lower") of `scheme` for n joints.

    Raises ValueError for a scheme or loop Table 6.1 does not cover (Ch.2 and Ch.5 laws)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if isinstance(p, bool) or not isinstance(p, int) or p < 0:
        raise ValueError(f"p must be a non-negative integer, got {p!r}")
    loops = TABLE_SCHEMES.get(scheme)
    if loops is None:
        raise ValueError(
            f"Table 6.1 gives operation counts for {', '.join(TABLE_SCHEMES)} only, not {scheme}"
        )
    if loop not in loops:
        raise ValueError(f"{scheme} has no {loop} loop (its loops: {', '.join(loops)})")
    if scheme == "ch6_nonhierarchical":
        return nonhierarchical(n, p)
    return hierarchical_upper(n) if loop == "upper" else hierarchical_lower(n, p)


def calibrate(target_ns: int, ops: OpCount, mul_to_add_ratio: Fraction | int = 1) -> tuple[Fraction, Fraction]:
    """Times per multiplication and per addition (exact ns, as Fractions) that make `ops` take
    exactly `target_ns`, with t_mul = mul_to_add_ratio * t_add (1: one time per operation).

    Round them (e.g. `round(t)`) to get integer-ns config values."""
    ratio = Fraction(mul_to_add_ratio)
    if ratio <= 0:
        raise ValueError(f"mul_to_add_ratio must be > 0, got {mul_to_add_ratio}")
    if target_ns <= 0:
        raise ValueError(f"target_ns must be > 0, got {target_ns}")
    t_add = Fraction(target_ns) / (ratio * ops.mul + ops.add)
    return ratio * t_add, t_add


def thesis_rig_time_per_operation(p: int = 0) -> Fraction:
    """Time per operation (ns) of the sec. 2.5 rig: 1.36 ms per sample, calibrated on the
    non-hierarchical Ch.6 law of a 2-link arm (Ch.2 counts none for its own laws)."""
    t_mul, t_add = calibrate(SEC_2_5_SAMPLE_NS, nonhierarchical(2, p))
    assert t_mul == t_add
    return t_mul


# --- the periods a processor affords (Table 6.2's argument) -------------------------------------------


def per_lower_period(scheme: str, n: int, p: int = 0, upper_ratio: int = 1) -> OpCount:
    """The operations one processor does per lower-loop period of `scheme`.

    Non-hierarchical: its one loop. Hierarchical: the lower loop, plus the upper loop's count spread
    over the `upper_ratio` lower periods of one upper period (rounded up per kind): the upper loop's
    computation runs in the background, preempted by the lower loop, and its result is used one
    upper period later, as (6.13) does (M_(i-1), h_(i-1)). This is what a single processor sustains;
    Table 6.2's own ratio (`counts(scheme, "lower", n, p)` against the non-hierarchical law) leaves
    the upper loop's share out."""
    if isinstance(upper_ratio, bool) or not isinstance(upper_ratio, int) or upper_ratio < 1:
        raise ValueError(f"upper_ratio must be a positive integer, got {upper_ratio!r}")
    if scheme == "ch6_nonhierarchical":
        if upper_ratio != 1:
            raise ValueError("ch6_nonhierarchical is single-rate: upper_ratio must be 1")
        return counts(scheme, "lower", n, p)
    lo, up = counts(scheme, "lower", n, p), counts(scheme, "upper", n, p)
    return OpCount(lo.mul + -(-up.mul // upper_ratio), lo.add + -(-up.add // upper_ratio))


def affordable_period_ns(scheme: str, n: int, p: int, time_per_op_ns: int, upper_ratio: int = 1) -> int:
    """The shortest lower-loop period (integer ns) at which the computation of every lower period fits
    in it, at `time_per_op_ns` per operation (`per_lower_period`)."""
    if isinstance(time_per_op_ns, bool) or not isinstance(time_per_op_ns, int) or time_per_op_ns <= 0:
        raise ValueError(f"time_per_op_ns must be a positive integer, got {time_per_op_ns!r}")
    return per_lower_period(scheme, n, p, upper_ratio).time_ns(time_per_op_ns, time_per_op_ns)


def affordable_table(ns: tuple[int, ...] = (3, 6), p: int = 1, time_per_op_ns: int | None = None,
                     upper_ratio: int = 16) -> list[dict]:  # fmt: skip
    """Per n: the operations per lower period and the affordable periods of both schemes at one
    processor speed (default: the sec. 2.5 rig, `thesis_rig_time_per_operation(p)` rounded to ns)."""
    t = time_per_op_ns if time_per_op_ns is not None else round(thesis_rig_time_per_operation(p))
    rows = []
    for n in ns:
        single = per_lower_period("ch6_nonhierarchical", n, p)
        lower_alone = hierarchical_lower(n, p)
        shared = per_lower_period("ch6_hierarchical", n, p, upper_ratio)
        t_single = single.time_ns(t, t)
        t_hier = shared.time_ns(t, t)
        rows.append({
            "n": n, "p": p, "time_per_op_ns": t, "upper_ratio": upper_ratio,
            "nonhierarchical_ops": single.total, "nonhierarchical_period_ns": t_single,
            "hierarchical_lower_ops": lower_alone.total, "hierarchical_upper_ops": hierarchical_upper(n).total,
            "hierarchical_ops_per_lower_period": shared.total, "hierarchical_lower_period_ns": t_hier,
            "hierarchical_upper_period_ns": upper_ratio * t_hier,
            "speedup": t_single / t_hier,
            "table_6_2_ratio": single.total / lower_alone.total,  # the lower loop alone (the thesis's ~1/9)
        })  # fmt: skip
    return rows


# Table 6.2 as printed: per (n, row) the multiplications as (constant, coefficient of p), the
# additions, the total of both (mul + add, printed beside Mul.) as (constant, coefficient of p)
# and the printed ratio to the lower loop's total (in parentheses).
TABLE_6_2_PRINTED = {
    3: {
        "hierarchical_upper": {"mul": (607, 0), "add": 488, "total": (1095, 0), "ratio": 16.3},
        "hierarchical_lower": {"mul": (29, 1), "add": 38, "total": (67, 1), "ratio": 1.0},
        "nonhierarchical": {"mul": (396, 1), "add": 316, "total": (712, 1), "ratio": 10.6},
    },
    6: {
        "hierarchical_upper": {"mul": (1501, 0), "add": 1199, "total": (2700, 0), "ratio": 16.5},
        "hierarchical_lower": {"mul": (71, 1), "add": 92, "total": (163, 1), "ratio": 1.0},
        "nonhierarchical": {"mul": (807, 1), "add": 652, "total": (1459, 1), "ratio": 9.0},
    },
}
