"""Table 6.1's operation counts against Table 6.2's printed numbers, and the calibration helper."""

from fractions import Fraction

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.timing import opcount

ROWS = {
    "hierarchical_upper": lambda n, p: opcount.counts("ch6_hierarchical", "upper", n, p),
    "hierarchical_lower": lambda n, p: opcount.counts("ch6_hierarchical", "lower", n, p),
    "nonhierarchical": lambda n, p: opcount.counts("ch6_nonhierarchical", "lower", n, p),
}


@pytest.mark.parametrize("n", [3, 6])
@pytest.mark.parametrize("row", list(ROWS))
def test_table_6_1_formulas_give_table_6_2_counts(n, row):
    printed = opcount.TABLE_6_2_PRINTED[n][row]
    c0 = ROWS[row](n, 0)
    c5 = ROWS[row](n, 5)
    # constant parts and the coefficient of p, read off two values of p
    assert (c0.mul, (c5.mul - c0.mul) / 5) == printed["mul"]
    assert c0.add == printed["add"] and c5.add == c0.add
    assert (c0.total, (c5.total - c0.total) / 5) == printed["total"]


@pytest.mark.parametrize("n", [3, 6])
@pytest.mark.parametrize("row", list(ROWS))
def test_table_6_2_ratios_within_its_last_printed_digit(n, row):
    """The printed ratio to the lower loop (p = 0): 1095/67 = 16.34 (16.3), 712/67 = 10.63 (10.6),
    1459/163 = 8.95 (9.0), but 2700/163 = 16.56 printed 16.5 (truncated, not rounded): the table
    uses no single rounding rule, so the check is to within one unit of the last digit."""
    ratio = ROWS[row](n, 0).total / ROWS["hierarchical_lower"](n, 0).total
    printed = opcount.TABLE_6_2_PRINTED[n][row]["ratio"]
    assert abs(ratio - printed) < 0.1
    if (n, row) == (6, "hierarchical_upper"):
        assert round(ratio, 1) == 16.6 and int(ratio * 10) / 10 == printed  # the one truncated entry


def test_section_6_5_claims():
    # "the sampling period for computing the switching input in the hierarchical control case is about
    # 1/9 times as small as that in the non-hierarchical control case" (n = 6: 8.95)
    for n in (3, 6):
        low = opcount.hierarchical_lower(n, 0).total
        assert 8.5 < opcount.nonhierarchical(n, 0).total / low
    # "the computational amount in the upper level loop is about 2 times as large as that of the
    # non-hierarchical control case"
    for n in (3, 6):
        r = opcount.hierarchical_upper(n).total / opcount.nonhierarchical(n, 0).total
        assert 1.5 < r < 2.0


@given(n=st.integers(1, 50), p=st.integers(0, 10))
def test_counts_are_the_polynomials(n, p):
    assert opcount.hierarchical_upper(n) == opcount.OpCount(12 * n**2 + 190 * n - 71, 7 * n**2 + 174 * n - 97)
    assert opcount.hierarchical_lower(n, p) == opcount.OpCount(n**2 + 5 * n + 5 + p, n**2 + 9 * n + 2)
    assert opcount.nonhierarchical(n, p) == opcount.OpCount(137 * n - 15 + p, 112 * n - 20)


def test_counts_reject_schemes_without_a_table():
    for scheme in ("ch5_digital_robust", "ch2_robust", "ch2_adaptive_robust"):
        with pytest.raises(ValueError, match="Table 6.1"):
            opcount.counts(scheme, "lower", 2, 0)
    with pytest.raises(ValueError, match="no upper loop"):
        opcount.counts("ch6_nonhierarchical", "upper", 3, 0)
    with pytest.raises(ValueError):
        opcount.counts("ch6_hierarchical", "lower", 3, -1)


@given(target=st.integers(1, 10**9), mul=st.integers(0, 5000), add=st.integers(1, 5000),
       ratio=st.fractions(min_value=Fraction(1, 10), max_value=10))
def test_calibrate_makes_the_law_take_the_target(target, mul, add, ratio):
    ops = opcount.OpCount(mul, add)
    t_mul, t_add = opcount.calibrate(target, ops, ratio)
    assert t_mul == ratio * t_add
    assert mul * t_mul + add * t_add == target


def test_thesis_rig_time_per_operation():
    # sec. 2.5: 1.36 ms per sample; non-hierarchical law at n = 2: 259 mul + 204 add (+ p mul)
    assert opcount.nonhierarchical(2, 0) == opcount.OpCount(259, 204)
    t = opcount.thesis_rig_time_per_operation(0)
    assert t == Fraction(1_360_000, 463)
    assert 2937 < t < 2938  # ns per operation
    assert opcount.thesis_rig_time_per_operation(1) == Fraction(1_360_000, 464)
    # at that speed, n = 3: the hierarchical lower loop affords 0.2 ms, the non-hierarchical law 2.1 ms
    t_int = round(t)
    assert opcount.hierarchical_lower(3, 1).time_ns(t_int, t_int) == 68 * 2937
    assert opcount.nonhierarchical(3, 1).time_ns(t_int, t_int) == 713 * 2937


@given(st.integers(1, 12), st.integers(0, 6), st.integers(1, 64), st.integers(1, 10_000))
def test_the_affordable_period_is_the_shortest_one_processor_sustains(n, p, ratio, t):
    """Brute force over one upper period of `ratio` lower periods: the work is ratio lower loops plus one
    upper loop (per kind); the period is the least whole number of ops per kind that covers it, times t."""
    lo, up = opcount.hierarchical_lower(n, p), opcount.hierarchical_upper(n)
    share = opcount.per_lower_period("ch6_hierarchical", n, p, ratio)
    for kind in ("mul", "add"):
        need = ratio * getattr(lo, kind) + getattr(up, kind)
        got = getattr(share, kind)
        assert ratio * got >= need > ratio * (got - 1)
    assert opcount.affordable_period_ns("ch6_hierarchical", n, p, t, ratio) == share.total * t
    single = opcount.nonhierarchical(n, p)
    assert opcount.affordable_period_ns("ch6_nonhierarchical", n, p, t) == single.total * t


def test_affordable_table_for_n_3_and_6_at_the_rig_and_the_hil_opcount_command(capsys):
    import json

    from hil.cli import main

    rows = opcount.affordable_table((3, 6), p=1, upper_ratio=16)
    t = round(opcount.thesis_rig_time_per_operation(1))
    for r in rows:
        assert r["time_per_op_ns"] == t
        assert r["nonhierarchical_period_ns"] == (opcount.nonhierarchical(r["n"], 1).total) * t
        assert r["hierarchical_upper_period_ns"] == 16 * r["hierarchical_lower_period_ns"]
        assert r["speedup"] > 1  # the hierarchical lower loop is faster, with the upper loop's share in it
        # Table 6.2's ratio leaves the upper loop's share out: larger than the sustained speed-up
        assert r["table_6_2_ratio"] == pytest.approx(opcount.TABLE_6_2_PRINTED[r["n"]]["nonhierarchical"]["ratio"], abs=0.6)
        assert r["table_6_2_ratio"] > r["speedup"]
    assert main(["opcount", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == {"rows": rows}
    assert main(["opcount", "--joints", "3", "--time-per-op-us", "1"]) == 0
    assert "| 3 | 713 | 0.7130 ms |" in capsys.readouterr().out
    assert main(["opcount", "--upper-ratio", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "upper_ratio must be a positive integer" in err[0]
