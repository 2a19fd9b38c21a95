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
