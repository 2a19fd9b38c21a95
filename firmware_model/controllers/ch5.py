"""Digital robust control of Ch.5: reference model (5.32)-(5.35), u = u_L + u_R (5.37), (5.38), (5.106).

State x = [theta; lambda dtheta] (5.13). Everything linear (A_M, B, K, P) is fixed at construction;
the per-sample update is plain floats and uses the Kronecker structure of (5.20), (5.29), (5.42):
every 2n x 2n matrix here is a 2x2 per-joint matrix (x) I_n, so the update works joint by joint.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import hypot as _hypot
from typing import TYPE_CHECKING, Any

import numpy as np

from firmware_model.trajectory import Trajectory

from .common import bind_model, check_nonnegative, check_period, check_positive, matvec_sum, norm, weight_z

if TYPE_CHECKING:
    from firmware_model.linear import Ch5Linear


@dataclass(frozen=True)
class Ch5Params:
    period_ns: int  # sampling period T
    lam: float  # lambda of (5.13)
    k1: float  # K = [k1 I, k2 I] (5.33)
    k2: float
    q1: float  # Q of (5.41)
    q2: float
    q3: float
    alpha_m: float  # (5.11)
    g_bar: float  # (5.49); the thesis sets g = g_bar
    w: float  # switching-gain factor of (5.45), from Theorem 5.2
    zeta: float = 0.0  # threshold of z(e) (5.107)
    kappa: float = 0.0  # exponent of z(e); 0 gives (5.45)

    def __post_init__(self):
        check_period("period_ns", self.period_ns)
        check_positive("lam", self.lam)
        check_positive("alpha_m", self.alpha_m)
        check_nonnegative("g_bar", self.g_bar)
        check_nonnegative("w", self.w)
        check_nonnegative("zeta", self.zeta)
        check_nonnegative("kappa", self.kappa)
        if self.kappa > 0.0 and self.zeta <= 0.0:
            raise ValueError("kappa > 0 needs a positive threshold zeta")


def _per_joint(M: np.ndarray, n: int) -> tuple[float, float, float, float]:
    """(m11, m12, m21, m22) of M = [[m11 I, m12 I], [m21 I, m22 I]], checking that structure."""
    m = (float(M[0, 0]), float(M[0, n]), float(M[n, 0]), float(M[n, n]))
    expect = np.kron(np.array([[m[0], m[1]], [m[2], m[3]]]), np.eye(n))
    if not np.allclose(M, expect, rtol=1e-12, atol=1e-15 * max(1.0, float(np.abs(M).max()))):
        raise ValueError("matrix is not of the per-joint form [[a I, b I], [c I, d I]]")
    return m


class Ch5DigitalRobust:
    """Single-rate digital robust controller (5.37): u_i = u_L,i + u_R,i, period T.

    At sample i (t_ns = iT): e_i = x_i - x_M,i, u_L (5.38), s_i (5.39), u_R (5.106), then the
    reference model steps to x_M,i+1 (5.32). x_M,0 = x_d(t) at the first sample after reset.
    The reference model advances once per update_lower call (the runner calls every tick).
    """

    scheme = "ch5_digital_robust"
    params_type = Ch5Params
    upper_ratio = 1

    def __init__(self, model: Any, phi_hat: Sequence[float], trajectory: Trajectory, params: Ch5Params):
        bind_model(self, model, phi_hat, trajectory, params.period_ns)
        self.params = params
        n = self.n
        p = params
        T = p.period_ns * 1e-9
        # imported here: firmware_model.linear needs scipy.linalg (~0.25 s to import), which a process
        # running another scheme (or a cached design) never needs
        from firmware_model.linear import ch5_linear  # noqa: PLC0415

        self.linear: Ch5Linear = ch5_linear(n, T, p.lam, p.k1, p.k2, p.q1, p.q2, p.q3)
        lin = self.linear
        self._A_M = _per_joint(lin.A_M, n)
        SBPA = lin.B.T @ lin.P @ lin.A_M  # n x 2n, the map e_i -> s_i of (5.39)
        c = (float(SBPA[0, 0]), float(SBPA[0, n]))
        if not np.allclose(SBPA, np.hstack([c[0] * np.eye(n), c[1] * np.eye(n)]), rtol=1e-12, atol=0.0):
            raise ValueError("B^T P A_M is not of the form [c1 I, c2 I]")
        self._c = c
        self._T = T
        self._b1, self._b2 = 0.5 * T * T, p.lam * T
        self._lam = p.lam
        self._k1, self._k2 = p.k1, p.k2
        self._gain = p.w * p.g_bar  # w g with g = g_bar (5.106)
        self._zeta, self._kappa = p.zeta, p.kappa
        self._inv_alpha = 1.0 / p.alpha_m
        self.reset()

    def reset(self) -> None:
        self._thM: list[float] | None = None  # theta_M,i
        self._kM = 0  # tick index i of the stored x_M,i
        self._vM: list[float] | None = None  # lambda dtheta_M,i
        self._cache_t_ns: int | None = None  # x_d at the next sample, evaluated last tick
        self._cache_xd: tuple[list[float], list[float]] | None = None
        z = [0.0] * self.n
        # (e, de, s, switching_gain, weight, u_linearizing, u_robust, u, theta_M, dtheta_M, u_M): telemetry()
        self._tel: tuple = (z, z, z, 0.0, 0.0, z, z, z, z, z, z)

    def _xd(self, t_ns: int) -> tuple[list[float], list[float]]:
        if t_ns == self._cache_t_ns:
            return self._cache_xd  # type: ignore[return-value]
        qd, dqd = self.trajectory.position_velocity(t_ns * 1e-9)
        lam = self._lam
        return qd, [lam * v for v in dqd]

    def update_upper(self, i: int, t_ns: int, q: Sequence[float], dq: Sequence[float]) -> None:
        pass  # single rate

    def update_lower(self, k: int, t_ns: int, q: Sequence[float], dq: Sequence[float]) -> list[float]:
        n, lam = self.n, self._lam
        qd0, vd0 = self._xd(t_ns)
        t_next = t_ns + self.lower_period_ns
        qd1, vd1 = self._xd(t_next)
        self._cache_t_ns, self._cache_xd = t_next, (qd1, vd1)
        if self._thM is None:
            thM, vM = list(qd0), list(vd0)
        else:
            thM, vM = self._thM, self._vM  # type: ignore[assignment]
            if k > self._kM:
                # ticks were skipped (real-time overruns): the reference model (5.32) runs on the
                # sample grid, not per executed update, so step it through the missed samples
                thM, vM = self._catch_up(thM, vM, self._kM, k, t_ns)
        if n == 2:
            return self._lower2(k, q, dq, qd0, vd0, qd1, vd1, thM, vM)

        c1, c2 = self._c
        k1, k2 = self._k1, self._k2
        a11, a12, a21, a22 = self._A_M
        b1, b2 = self._b1, self._b2
        inv_den = 1.0 / (b1 * b1 + b2 * b2)
        inv_lam = 1.0 / lam
        # one pass over the joints for everything joint by joint (the Kronecker structure): u_M (_u_M), e, the
        # scaled velocity error, s, the reference model's acceleration, x_M,i+1 (_step_M) and the telemetry's
        # scaled-back velocities, each the same expression as the per-vector forms (tests/firmware_model/
        # test_hot_paths checks it bit for bit): a tick of a 2-joint arm spent half its time on the
        # comprehensions' own overhead
        uM, e, ev, s, acc, thM1, vM1, de, dthM = [], [], [], [], [], [], [], [], []
        for j in range(n):
            q0, v0, q1, v1 = qd0[j], vd0[j], qd1[j], vd1[j]
            um = (b1 * (q1 - (a11 * q0 + a12 * v0)) + b2 * (v1 - (a21 * q0 + a22 * v0))) * inv_den
            x, v, t, w = q[j], dq[j], thM[j], vM[j]
            ej = x - t
            evj = lam * v - w  # lambda (dtheta - dtheta_M)
            uM.append(um)
            e.append(ej)
            ev.append(evj)
            s.append(c1 * ej + c2 * evj)  # (5.39)
            acc.append(um + k1 * x + k2 * lam * v)  # u_M,i + K x_i: the acceleration the reference model asks for
            thM1.append(a11 * t + a12 * w + b1 * um)  # (5.32): x_M,i+1 = A_M x_M,i + B u_M,i
            vM1.append(a21 * t + a22 * w + b2 * um)
            de.append(evj * inv_lam)
            dthM.append(w * inv_lam)
        norm_e = norm(e + ev)

        M = self.model.mass_matrix(self.phi_hat, q)
        h = self.model.bias(self.phi_hat, q, dq)
        # (5.38): M^ (f^ + u_M + K x) with f^ = M^^-1 h^
        u_L = [hr + x for hr, x in zip(h, matvec_sum(M, acc))]

        z = weight_z(norm_e, self._zeta, self._kappa)  # (5.107)
        switching_gain = z * self._gain  # z w g (5.106)
        ns = norm(s)
        if ns == 0.0:  # psi(0) = 0 (5.43)
            u_R = [0.0] * n
        else:
            f = -switching_gain * self._inv_alpha / ns
            u_R = [f * x for x in matvec_sum(M, s)]  # (5.106)
        u = [a + b for a, b in zip(u_L, u_R)]  # (5.37)

        self._thM, self._vM = thM1, vM1
        self._kM = k + 1
        # the telemetry's dict is built by telemetry(), where it is asked for (thM: x_M,i, no longer the state)
        self._tel = (e, de, s, switching_gain, z, u_L, u_R, u, thM, dthM, uM)
        return list(u)

    def _lower2(self, k, q, dq, qd0, vd0, qd1, vd1, thM, vM) -> list[float]:
        """update_lower's vector part written out for 2 joints (the 2-link arm of sec. 5.5): the per-joint
        loop and the comprehensions took half of the update. Expression for expression the general form
        (tests/firmware_model/test_hot_paths checks both against the per-vector law bit for bit)."""
        lam = self._lam
        c1, c2 = self._c
        k1, k2 = self._k1, self._k2
        a11, a12, a21, a22 = self._A_M
        b1, b2 = self._b1, self._b2
        inv_den = 1.0 / (b1 * b1 + b2 * b2)
        inv_lam = 1.0 / lam
        (x0, x1), (v0, v1), (t0, t1), (w0, w1) = q, dq, thM, vM
        (p0, p1), (r0, r1), (P0, P1), (R0, R1) = qd0, vd0, qd1, vd1  # x_d,i and x_d,i+1 per joint
        um0 = (b1 * (P0 - (a11 * p0 + a12 * r0)) + b2 * (R0 - (a21 * p0 + a22 * r0))) * inv_den  # _u_M
        um1 = (b1 * (P1 - (a11 * p1 + a12 * r1)) + b2 * (R1 - (a21 * p1 + a22 * r1))) * inv_den
        e0, e1 = x0 - t0, x1 - t1
        ev0, ev1 = lam * v0 - w0, lam * v1 - w1  # lambda (dtheta - dtheta_M)
        s0, s1 = c1 * e0 + c2 * ev0, c1 * e1 + c2 * ev1  # (5.39)
        acc0, acc1 = um0 + k1 * x0 + k2 * lam * v0, um1 + k1 * x1 + k2 * lam * v1
        norm_e = _hypot(e0, e1, ev0, ev1)
        (m00, m01), (m10, m11) = self.model.mass_matrix(self.phi_hat, q)
        h0, h1 = self.model.bias(self.phi_hat, q, dq)
        u_L = [h0 + (0.0 + m00 * acc0 + m01 * acc1), h1 + (0.0 + m10 * acc0 + m11 * acc1)]  # (5.38)
        z = weight_z(norm_e, self._zeta, self._kappa)  # (5.107)
        switching_gain = z * self._gain  # z w g (5.106)
        ns = _hypot(s0, s1)
        if ns == 0.0:  # psi(0) = 0 (5.43)
            u_R = [0.0, 0.0]
        else:
            f = -switching_gain * self._inv_alpha / ns
            u_R = [f * (0.0 + m00 * s0 + m01 * s1), f * (0.0 + m10 * s0 + m11 * s1)]  # (5.106)
        u = [u_L[0] + u_R[0], u_L[1] + u_R[1]]  # (5.37)
        self._thM = [a11 * t0 + a12 * w0 + b1 * um0, a11 * t1 + a12 * w1 + b1 * um1]  # (5.32), _step_M
        self._vM = [a21 * t0 + a22 * w0 + b2 * um0, a21 * t1 + a22 * w1 + b2 * um1]
        self._kM = k + 1
        self._tel = ([e0, e1], [ev0 * inv_lam, ev1 * inv_lam], [s0, s1], switching_gain, z, u_L, u_R, u, thM,
                     [w0 * inv_lam, w1 * inv_lam], [um0, um1])  # fmt: skip
        return list(u)

    def _u_M(self, qd0, vd0, qd1, vd1) -> list[float]:
        """Least-squares u_M,i = argmin |B u - (x_d,i+1 - A_M x_d,i)| per joint: (5.35) asks for an
        exact one, which a 2-vector in the 1-D range of B does not admit; the O(T^3) residual per
        step is filtered by A_M."""
        a11, a12, a21, a22 = self._A_M
        b1, b2 = self._b1, self._b2
        inv_den = 1.0 / (b1 * b1 + b2 * b2)
        return [(b1 * (q1 - (a11 * q0 + a12 * v0)) + b2 * (v1 - (a21 * q0 + a22 * v0))) * inv_den
                for q0, v0, q1, v1 in zip(qd0, vd0, qd1, vd1)]  # fmt: skip

    def _step_M(self, thM, vM, uM) -> tuple[list[float], list[float]]:
        """(5.32): x_M,i+1 = A_M x_M,i + B u_M,i."""
        a11, a12, a21, a22 = self._A_M
        b1, b2 = self._b1, self._b2
        return ([a11 * t + a12 * v + b1 * u for t, v, u in zip(thM, vM, uM)],
                [a21 * t + a22 * v + b2 * u for t, v, u in zip(thM, vM, uM)])  # fmt: skip

    def _catch_up(self, thM, vM, k_from: int, k_to: int, t_ns: int):
        """x_M at tick k_to from x_M at tick k_from < k_to, stepping (5.32) through the missed samples."""
        T = self.lower_period_ns
        for kk in range(k_from, k_to):
            t = t_ns - (k_to - kk) * T
            thM, vM = self._step_M(thM, vM, self._u_M(*self._xd(t), *self._xd(t + T)))
        return thM, vM

    def telemetry(self) -> dict[str, Any]:
        """Values of the last sample i; theta_M, dtheta_M are x_M,i (the model state e_i refers to)."""
        e, de, s, switching_gain, z, u_L, u_R, u, thM, dthM, uM = self._tel
        return {"e": e, "de": de, "s": s, "switching_gain": switching_gain, "weight": z, "u_linearizing": u_L,
                "u_robust": u_R, "u": u, "theta_M": thM, "dtheta_M": dthM, "u_M": uM}  # fmt: skip
