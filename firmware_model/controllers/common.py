"""Small plain-float helpers shared by the controllers (hot path: no numpy, n <= 3 typical)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any


def norm(v: Sequence[float]) -> float:
    # hypot does not underflow: psi(s) stays a unit vector however small s gets
    return math.hypot(*v)


def switching_function(s: Sequence[float]) -> list[float]:
    """psi(s) of (5.43) / (6.25): s/||s||, and exactly zero at s = 0 (no sign flip-flop at rest)."""
    ns = norm(s)
    if ns == 0.0:
        return [0.0] * len(s)
    if ns < _SCALE_BELOW:
        # subnormal components have too few bits for s/||s|| to be a unit vector (s = [5e-324, 5e-324] gave
        # [1.0, 1.0]): scale by the largest component first (never taken by a normal-sized s, so the
        # closed loops' numbers are unchanged)
        m = max(abs(x) for x in s)
        s = [x / m for x in s]
        ns = norm(s)
    return [x / ns for x in s]


_SCALE_BELOW = 1e-290  # well above the subnormal range (< 2.2e-308), where the division loses bits


def weight_z(norm_e: float, zeta: float, kappa: float) -> float:
    """z(e) of (5.107): 1 outside the ball ||e|| >= zeta, (||e||/zeta)^kappa inside."""
    if norm_e >= zeta:
        return 1.0
    return (norm_e / zeta) ** kappa


def weight_W(norm_s: float, delta: float, p: float) -> float:
    """W(s~, delta, p) of (6.22): 1 for ||s~|| > delta, (||s~||/delta)^p for ||s~|| <= delta."""
    if norm_s > delta:
        return 1.0
    return (norm_s / delta) ** p


def matvec_sum(M: Sequence[Sequence[float]], v: Sequence[float]) -> list[float]:
    """[sum(M[r][c] * v[c] for c) for r]: the same additions in the same order as that built-in sum()
    (0.0 + M[r][0] v[0] + M[r][1] v[1] + ..., left to right), without a generator per row."""
    n = len(v)
    # 2x2 and 3x3 (the arms here) written out: a controller tick takes one or two, and the loop form spent
    # two thirds of its time iterating (tests/firmware_model/test_common_matvec checks both forms)
    if n == 3 and len(M) == 3:
        a, b, c = v
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = M
        return [0.0 + m00 * a + m01 * b + m02 * c, 0.0 + m10 * a + m11 * b + m12 * c, 0.0 + m20 * a + m21 * b + m22 * c]
    if n == 2 and len(M) == 2:
        a, b = v
        (m00, m01), (m10, m11) = M
        return [0.0 + m00 * a + m01 * b, 0.0 + m10 * a + m11 * b]
    out = []
    for row in M:
        acc = 0.0
        for a, b in zip(row, v):
            acc += a * b
        out.append(acc)
    return out


def sparse_rows(E: Sequence[Sequence[float]]) -> tuple[tuple[tuple[int, float], ...], ...]:
    """Nonzero (column, value) pairs per row: E(phi_hat) of the 3-DOF arm is 2/3 zeros, and it is
    constant, so u_L = E y only touches the nonzeros."""
    return tuple(tuple((j, float(v)) for j, v in enumerate(row) if v != 0.0) for row in E)


def sparse_matvec(rows: tuple[tuple[tuple[int, float], ...], ...], y: Sequence[float]) -> list[float]:
    return [sum(v * y[j] for j, v in row) for row in rows]


def block_norms_gain(y: Sequence[float], blocks: Sequence[tuple[int, int]], a: Sequence[float]) -> float:
    """g(y^) = sum_k a_k ||y^_k|| + a_last of (6.53), y_k the model's regressor blocks."""
    g = a[-1]
    for ak, (lo, hi) in zip(a[:-1], blocks, strict=True):
        g += ak * math.hypot(*y[lo:hi])
    return g


def check_period(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} must be a positive integer number of nanoseconds, got {value!r}")
    return value


def check_positive(name: str, value: float) -> float:
    if not (value > 0.0) or math.isinf(value):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def check_nonnegative(name: str, value: float) -> float:
    if not (value >= 0.0) or math.isinf(value):
        raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
    return float(value)


def bind_model(ctrl: Any, model: Any, phi_hat: Sequence[float], trajectory: Any, period_ns: int) -> None:
    """The attributes every controller has: the injected model at phi_hat, the desired trajectory,
    n and the (lower-loop) period; refuses a trajectory for another number of joints."""
    if trajectory.n != model.n:
        raise ValueError(f"trajectory has {trajectory.n} joints, the model {model.n}")
    ctrl.model = model
    ctrl.phi_hat = tuple(float(v) for v in phi_hat)
    ctrl.trajectory = trajectory
    ctrl.n = model.n
    ctrl.lower_period_ns = period_ns
