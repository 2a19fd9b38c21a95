"""Hierarchical robust control of Ch.6, (6.11)-(6.25), and its single-rate counterpart (case (i), Table 6.5).

Upper loop (slow, period T = upper_ratio * T_high): u_L = E(phi_hat) y^ (6.14), M^ (6.24) and the
uncertainty bound g(y^) of (6.53); lower loop (fast, T_high): interpolated desired values
(6.11)-(6.12), s~ (6.21), W (6.22) and u_R (6.23).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import hypot as _hypot
from typing import Any

from firmware_model.trajectory import Trajectory

from .common import (
    bind_model,
    block_norms_gain,
    check_nonnegative,
    check_period,
    check_positive,
    matvec_sum,
    norm,
    sparse_matvec,
    sparse_rows,
    weight_W,
)


def _check_common(p: Any) -> None:
    check_positive("lam", p.lam)
    check_positive("alpha", p.alpha)
    check_nonnegative("k", p.k)
    check_positive("eps", p.eps)
    check_nonnegative("rho", p.rho)
    check_nonnegative("p", p.p)
    for v in p.a:
        check_nonnegative("a_k", v)
    if p.eps * p.lam - p.rho <= 0.0:
        raise ValueError(f"delta = eps*lam - rho (6.45) must be positive, got {p.eps * p.lam - p.rho!r}")


@dataclass(frozen=True)
class Ch6Params:
    lower_period_ns: int  # T_high, the fast loop (0.5 ms in Table 6.5)
    upper_ratio: int  # T (= T_low of Table 6.5) / T_high
    lam: float
    alpha: float  # (6.8)
    a: tuple[float, ...]  # a_1..a_K, a_{K+1} of (6.53): one per regressor block, then the constant
    k: float  # (6.23)
    eps: float  # specified precision (6.44)
    rho: float  # (6.27), interpolation error bound
    p: float  # exponent of W (6.22)

    def __post_init__(self):
        check_period("lower_period_ns", self.lower_period_ns)
        if (
            isinstance(self.upper_ratio, bool)
            or not isinstance(self.upper_ratio, int)
            or self.upper_ratio < 1
        ):
            raise ValueError(f"upper_ratio must be a positive integer, got {self.upper_ratio!r}")
        object.__setattr__(self, "a", tuple(float(v) for v in self.a))
        _check_common(self)

    @property
    def upper_period_ns(self) -> int:
        return self.lower_period_ns * self.upper_ratio

    @property
    def delta(self) -> float:
        return self.eps * self.lam - self.rho  # (6.45)


@dataclass(frozen=True)
class Ch6NonHierarchicalParams:
    period_ns: int  # T (5 ms in case (i))
    lam: float
    alpha: float
    a: tuple[float, ...]
    k: float
    eps: float
    rho: float  # no interpolation here, so 0 is the consistent value; kept for (6.45)
    p: float
    computation_lag: bool = False  # True: u_L, M^, g from theta_{i-1} as in (6.14)

    def __post_init__(self):
        check_period("period_ns", self.period_ns)
        object.__setattr__(self, "a", tuple(float(v) for v in self.a))
        _check_common(self)

    @property
    def delta(self) -> float:
        return self.eps * self.lam - self.rho  # (6.45)


class _UpperLoop:
    """What the upper loop computes from one sample (theta, dtheta) for the interval starting at t_d:
    u_L = E(phi_hat) y(theta, dtheta, r), r = ddtheta_d(t_d) - lam (dtheta - dtheta_d(t_d)) (6.14)-(6.16),
    M^ = M(phi_hat, theta) (6.24) and g(y^) (6.53)."""

    def __init__(self, model: Any, phi_hat: tuple[float, ...], lam: float, a: tuple[float, ...]):
        if len(a) != len(model.blocks) + 1:
            raise ValueError(
                f"a must have len(model.blocks) + 1 = {len(model.blocks) + 1} entries (6.53), got {len(a)}"
            )
        self.model = model
        self.phi_hat = phi_hat
        self.lam = lam
        self.a = a
        self.blocks = tuple(model.blocks)
        self.E_rows = sparse_rows(model.E(phi_hat))

    def compute(self, q: Sequence[float], dq: Sequence[float], dqd: Sequence[float], ddqd: Sequence[float]):
        lam = self.lam
        r = [ddqd[j] - lam * (dq[j] - dqd[j]) for j in range(len(q))]  # (6.16)
        y = self.model.regressor(q, dq, r)  # y^ (6.15)
        u_L = sparse_matvec(self.E_rows, y)  # (6.14)
        M = self.model.mass_matrix(self.phi_hat, q)  # (6.24)
        g = block_norms_gain(y, self.blocks, self.a)  # (6.53)
        return u_L, M, g


def _robust(M, s, ns: float, W_gain: float, n: int) -> list[float]:
    """u_R = -W (g + k)/alpha M^ psi(s) (6.23), with W_gain = W (g + k)/alpha and ns = ||s||."""
    if ns == 0.0:  # psi(0) = 0 (6.25)
        return [0.0] * n
    f = -W_gain / ns
    return [f * x for x in matvec_sum(M, s)]


def _bind_robust(ctrl: Any, params: Any) -> None:
    """What both Ch.6 schemes take from their parameters: the upper-loop computation (6.14)-(6.16),
    (6.24), (6.53) and the constants of u_R (6.22)-(6.23)."""
    ctrl.params = params
    ctrl._upper = _UpperLoop(ctrl.model, ctrl.phi_hat, params.lam, params.a)
    ctrl._lam = params.lam
    ctrl._delta = params.delta
    ctrl._p = params.p
    ctrl._k = params.k
    ctrl._inv_alpha = 1.0 / params.alpha


class Ch6Hierarchical:
    """Two-rate controller of Fig. 6.1.

    Upper tick i (t = iT) reads theta_i, dtheta_i and computes u_L, M^, g for the interval
    [(i+1)T, (i+2)T) (one upper sample of computation lag, (6.14)-(6.16)), using the desired values
    at (i+1)T; at that same tick the values computed at tick i-1 become active. At i = 0 there is
    no earlier sample, so the active set is computed from theta_0 with the desired values at 0.
    The upper tick also fixes the interpolation endpoints theta_d(iT), theta_d((i+1)T) (6.11)-(6.12).
    """

    scheme = "ch6_hierarchical"
    params_type = Ch6Params

    def __init__(self, model: Any, phi_hat: Sequence[float], trajectory: Trajectory, params: Ch6Params):
        bind_model(self, model, phi_hat, trajectory, params.lower_period_ns)
        self.upper_ratio = params.upper_ratio
        self.upper_period_ns = params.upper_period_ns
        _bind_robust(self, params)
        self.reset()

    def reset(self) -> None:
        n = self.n
        self._active = None  # (u_L, M^, g) used in the current upper interval
        self._pending = None  # computed at the last upper tick, for the next interval
        self._t_up_ns: int | None = None  # start of the current upper interval
        self._xd0: tuple[list[float], list[float]] | None = None  # theta_d, dtheta_d at iT
        self._dxd: tuple[list[float], list[float]] | None = None  # increments to (i+1)T
        self._cache: tuple[int, tuple[list[float], list[float], list[float]]] | None = None
        z = [0.0] * n
        # (t_ns, q, dq) of the last lower tick, for e and de computed in telemetry()
        self._last_meas: tuple[int, list[float], list[float]] | None = None
        self._last: tuple = (z, 0.0, 0.0, z, z, z)

    def _eval(self, t_ns: int):
        c = self._cache
        if c is not None and c[0] == t_ns:
            return c[1]
        return self.trajectory.eval(t_ns * 1e-9)

    def update_upper(self, i: int, t_ns: int, q: Sequence[float], dq: Sequence[float]) -> None:
        qd0, dqd0, ddqd0 = self._eval(t_ns)
        t_next = t_ns + self.upper_period_ns
        qd1, dqd1, ddqd1 = nxt = self.trajectory.eval(t_next * 1e-9)
        self._cache = (t_next, nxt)
        if self._pending is None:
            self._active = self._upper.compute(q, dq, dqd0, ddqd0)
        else:
            self._active = self._pending
        self._pending = self._upper.compute(q, dq, dqd1, ddqd1)
        n = self.n
        self._t_up_ns = t_ns
        self._xd0 = (qd0, dqd0)
        self._dxd = ([qd1[j] - qd0[j] for j in range(n)], [dqd1[j] - dqd0[j] for j in range(n)])

    def desired_interpolated(self, t_ns: int) -> tuple[list[float], list[float]]:
        """theta~_d(t), dtheta~_d(t) of (6.11)-(6.12) in the current upper interval (t may be its end)."""
        if self._t_up_ns is None:
            raise RuntimeError("update_upper must run before the lower loop (no upper sample yet)")
        frac = (t_ns - self._t_up_ns) / self.upper_period_ns
        (qd0, dqd0), (dq_, ddq_) = self._xd0, self._dxd  # type: ignore[misc]
        n = self.n
        return [qd0[j] + dq_[j] * frac for j in range(n)], [dqd0[j] + ddq_[j] * frac for j in range(n)]

    def update_lower(self, k: int, t_ns: int, q: Sequence[float], dq: Sequence[float]) -> list[float]:
        t_up = self._t_up_ns
        if t_up is None:
            raise RuntimeError("update_upper must run before the lower loop (no upper sample yet)")
        lam = self._lam
        # desired_interpolated inlined (the lower loop's hot path): theta~_d = qd0 + dq_ frac,
        # dtheta~_d = dqd0 + ddq_ frac (6.11)-(6.12), then s~ (6.21), the same operations in the same order
        frac = (t_ns - t_up) / self.upper_period_ns
        (qd0, dqd0), (dq_, ddq_) = self._xd0, self._dxd  # type: ignore[misc]
        u_L, M, g = self._active  # type: ignore[misc]
        delta = self._delta
        if self.n == 3:
            return self._lower3(t_ns, q, dq, lam, frac, qd0, dqd0, dq_, ddq_, u_L, M, g, delta)
        s = [(v - (b + db * frac)) + lam * (x - (a + da * frac))
             for x, v, a, da, b, db in zip(q, dq, qd0, dq_, dqd0, ddq_)]  # fmt: skip
        ns = norm(s)
        # weight_W (6.22) and _robust (6.23) inlined: the same operations (tests/firmware_model/test_hot_paths)
        W = 1.0 if ns > delta else (ns / delta) ** self._p
        W_gain = W * (g + self._k) * self._inv_alpha
        if ns == 0.0:  # psi(0) = 0 (6.25)
            u_R = [0.0] * self.n
        else:
            f = -W_gain / ns
            u_R = [f * x for x in matvec_sum(M, s)]
        u = [a + b for a, b in zip(u_L, u_R)]  # (6.13)
        self._last_meas = (t_ns, list(q), list(dq))
        self._last = (s, W_gain, W, u_L, u_R, u)
        return list(u)

    def _lower3(self, t_ns, q, dq, lam, frac, qd0, dqd0, dq_, ddq_, u_L, M, g, delta) -> list[float]:
        """update_lower's vector part written out for 3 joints (the 3-DOF arm of sec. 6.6): the zip
        comprehensions took half of the lower loop. Expression for expression the general form above
        (tests/firmware_model/test_hot_paths checks both against the plain law bit for bit)."""
        x0, x1, x2 = q
        v0, v1, v2 = dq
        a0, a1, a2 = qd0
        da0, da1, da2 = dq_
        b0, b1, b2 = dqd0
        db0, db1, db2 = ddq_
        s0 = (v0 - (b0 + db0 * frac)) + lam * (x0 - (a0 + da0 * frac))
        s1 = (v1 - (b1 + db1 * frac)) + lam * (x1 - (a1 + da1 * frac))
        s2 = (v2 - (b2 + db2 * frac)) + lam * (x2 - (a2 + da2 * frac))
        ns = _hypot(s0, s1, s2)
        W = 1.0 if ns > delta else (ns / delta) ** self._p
        W_gain = W * (g + self._k) * self._inv_alpha
        l0, l1, l2 = u_L
        if ns == 0.0:  # psi(0) = 0 (6.25)
            u_R = [0.0, 0.0, 0.0]
        else:
            f = -W_gain / ns
            (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = M
            u_R = [f * (0.0 + m00 * s0 + m01 * s1 + m02 * s2), f * (0.0 + m10 * s0 + m11 * s1 + m12 * s2),
                   f * (0.0 + m20 * s0 + m21 * s1 + m22 * s2)]  # fmt: skip
        r0, r1, r2 = u_R
        u = [l0 + r0, l1 + r1, l2 + r2]  # (6.13)
        self._last_meas = (t_ns, [x0, x1, x2], [v0, v1, v2])
        self._last = ([s0, s1, s2], W_gain, W, u_L, u_R, u)
        return [l0 + r0, l1 + r1, l2 + r2]

    def telemetry(self) -> dict[str, Any]:
        """e, de against the true theta_d(t) (not the interpolation), evaluated here and not in the
        lower loop, which the interpolation exists to keep cheap."""
        meas = self._last_meas
        if meas is None:
            e = de = [0.0] * self.n
        else:
            t_ns, q, dq = meas
            qd, dqd = self.trajectory.position_velocity(t_ns * 1e-9)
            if self.n == 3:  # written out as in _lower3 (the comprehensions' overhead was most of the cost)
                (x0, x1, x2), (v0, v1, v2), (a0, a1, a2), (b0, b1, b2) = q, dq, qd, dqd
                e, de = [x0 - a0, x1 - a1, x2 - a2], [v0 - b0, v1 - b1, v2 - b2]
            else:
                e = [a - b for a, b in zip(q, qd)]
                de = [a - b for a, b in zip(dq, dqd)]
        # no copies: s, u_R and u are new lists every lower tick and u_L every upper tick, never changed afterwards
        s, W_gain, W, u_L, u_R, u = self._last
        return {"e": e, "de": de, "s": s, "switching_gain": W_gain, "weight": W, "u_linearizing": u_L, "u_robust": u_R, "u": u}


def _telemetry(e: list[float], de: list[float], last: tuple) -> dict[str, Any]:
    # no copies: s, u_R and u are new lists every lower tick and u_L every upper tick, never changed afterwards
    s, W_gain, W, u_L, u_R, u = last
    return {"e": e, "de": de, "s": s, "switching_gain": W_gain, "weight": W, "u_linearizing": u_L, "u_robust": u_R, "u": u}


class Ch6NonHierarchical:
    """Single-rate version of the Ch.6 law (case (i) of Table 6.5): at each sample i, u_L = E(phi_hat)
    y(theta, dtheta, r) and u_R of (6.23) with s at the sample from the exact desired values.

    computation_lag=False (default): u_L, M^ and g from theta_i with the desired values at iT (no
    computation lag, the reading taken for eps = 0.0295 of case (i)); True: from theta_{i-1} with the
    desired values at iT, as (6.14)-(6.16) (theta_0 at i = 0).
    """

    scheme = "ch6_nonhierarchical"
    params_type = Ch6NonHierarchicalParams
    upper_ratio = 1

    def __init__(
        self, model: Any, phi_hat: Sequence[float], trajectory: Trajectory, params: Ch6NonHierarchicalParams
    ):
        bind_model(self, model, phi_hat, trajectory, params.period_ns)
        _bind_robust(self, params)
        self._lag = bool(params.computation_lag)
        self.reset()

    def reset(self) -> None:
        z = [0.0] * self.n
        self._pending = None
        self._cache: tuple[int, tuple[list[float], list[float], list[float]]] | None = None
        self._last: tuple = (z, z, (z, 0.0, 0.0, z, z, z))

    def update_upper(self, i: int, t_ns: int, q: Sequence[float], dq: Sequence[float]) -> None:
        pass  # single rate

    def update_lower(self, k: int, t_ns: int, q: Sequence[float], dq: Sequence[float]) -> list[float]:
        n, lam = self.n, self._lam
        c = self._cache
        if c is not None and c[0] == t_ns:
            qd, dqd, ddqd = c[1]
        else:
            qd, dqd, ddqd = self.trajectory.eval(t_ns * 1e-9)
        if self._lag:
            active = self._pending if self._pending is not None else self._upper.compute(q, dq, dqd, ddqd)
            t_next = t_ns + self.lower_period_ns
            nxt = self.trajectory.eval(t_next * 1e-9)
            self._cache = (t_next, nxt)
            self._pending = self._upper.compute(q, dq, nxt[1], nxt[2])
        else:
            active = self._upper.compute(q, dq, dqd, ddqd)
        u_L, M, g = active
        e = [q[j] - qd[j] for j in range(n)]
        de = [dq[j] - dqd[j] for j in range(n)]
        s = [de[j] + lam * e[j] for j in range(n)]  # s of (6.26) at the sample
        ns = norm(s)
        W = weight_W(ns, self._delta, self._p)  # (6.22)
        W_gain = W * (g + self._k) * self._inv_alpha
        u_R = _robust(M, s, ns, W_gain, n)  # (6.23)
        u = [u_L[j] + u_R[j] for j in range(n)]
        self._last = (e, de, (s, W_gain, W, u_L, u_R, u))
        return list(u)

    def telemetry(self) -> dict[str, Any]:
        e, de, rest = self._last
        return _telemetry(list(e), list(de), rest)
