"""Continuous-time robust (2.6), (2.10)-(2.11) and adaptive robust (2.20)-(2.21) laws of Ch.2, run as
sampled controllers with a zero-order hold: the naive discretization whose effect Ch.5 analyses."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from firmware_model.trajectory import Trajectory

from .common import bind_model, check_nonnegative, check_period, check_positive, norm


@dataclass(frozen=True)
class Ch2Params:
    period_ns: int  # sampling period of the discretization
    eps_P: float  # position precision (2.5)
    eps_V: float  # velocity precision (2.5)
    gamma: float  # beta/alpha (2.9), from a priori knowledge of the parameter region

    def __post_init__(self):
        check_period("period_ns", self.period_ns)
        check_positive("eps_P", self.eps_P)
        check_positive("eps_V", self.eps_V)
        check_nonnegative("gamma", self.gamma)

    @property
    def lam(self) -> float:
        return self.eps_V / (2.0 * self.eps_P)  # (2.10)


@dataclass(frozen=True)
class Ch2AdaptiveParams:
    period_ns: int
    eps_P: float
    eps_V: float
    eps: float  # adaptation threshold, eps < eps_P (Theorem 2.2)
    rho: float  # adaptation gain (2.21)
    delta: float  # ||y_d+|| = ||y_d|| + delta (Lemma 2.1)
    gamma0: float = 0.0  # gamma^(t_0) >= 0

    def __post_init__(self):
        check_period("period_ns", self.period_ns)
        check_positive("eps_P", self.eps_P)
        check_positive("eps_V", self.eps_V)
        check_positive("eps", self.eps)
        check_nonnegative("rho", self.rho)
        check_nonnegative("delta", self.delta)
        check_nonnegative("gamma0", self.gamma0)
        if self.eps >= self.eps_P:
            raise ValueError(f"eps must be smaller than eps_P (Theorem 2.2), got {self.eps} >= {self.eps_P}")

    @property
    def lam(self) -> float:
        return self.eps_V / (2.0 * self.eps_P)  # (2.10)


class _Ch2Base:
    """u = M^{ddtheta_d - (lam + k) de - lam k e} + h^ (2.6), k supplied by the subclass."""

    upper_ratio = 1

    def __init__(
        self, model: Any, phi_hat: Sequence[float], trajectory: Trajectory, period_ns: int, lam: float
    ):
        bind_model(self, model, phi_hat, trajectory, period_ns)
        self._lam = lam

    def _reset_telemetry(self) -> None:
        z = [0.0] * self.n
        self._tel: dict[str, Any] = {
            "e": z, "de": z, "s": z, "switching_gain": 0.0, "weight": 1.0,
            "u_linearizing": z, "u_robust": z, "u": z,
        }  # fmt: skip

    def update_upper(self, i: int, t_ns: int, q: Sequence[float], dq: Sequence[float]) -> None:
        pass  # single rate

    def _errors(self, t_ns: int, q: Sequence[float], dq: Sequence[float]):
        n, lam = self.n, self._lam
        qd, dqd, ddqd = self.trajectory.eval(t_ns * 1e-9)
        e = [q[j] - qd[j] for j in range(n)]
        de = [dq[j] - dqd[j] for j in range(n)]
        s = [de[j] + lam * e[j] for j in range(n)]  # (2.13)
        y_d = self.model.regressor(q, dq, [ddqd[j] - lam * de[j] for j in range(n)])  # (2.7)
        return ddqd, e, de, s, norm(y_d)

    def _law(self, q, dq, ddqd, e, de, s, k: float) -> list[float]:
        n, lam = self.n, self._lam
        M = self.model.mass_matrix(self.phi_hat, q)
        h = self.model.bias(self.phi_hat, q, dq)
        u_L = [h[r] + sum(M[r][c] * ddqd[c] for c in range(n)) for r in range(n)]
        # -(lam + k) de - lam k e = -(lam de + k s): the PD part of (2.6) beyond the feedforward
        fb = [-(lam + k) * de[j] - lam * k * e[j] for j in range(n)]
        u_R = [sum(M[r][c] * fb[c] for c in range(n)) for r in range(n)]
        u = [u_L[r] + u_R[r] for r in range(n)]
        self._tel = {
            "e": e, "de": de, "s": s, "switching_gain": k, "weight": 1.0,
            "u_linearizing": u_L, "u_robust": u_R, "u": u,
        }  # fmt: skip
        return list(u)

    def telemetry(self) -> dict[str, Any]:
        return dict(self._tel)


class Ch2Robust(_Ch2Base):
    """Robust control of Theorem 2.1: lam = eps_V/(2 eps_P) (2.10), k = gamma ||y_d||/(lam eps_P) (2.11)."""

    scheme = "ch2_robust"
    params_type = Ch2Params

    def __init__(self, model: Any, phi_hat: Sequence[float], trajectory: Trajectory, params: Ch2Params):
        super().__init__(model, phi_hat, trajectory, params.period_ns, params.lam)
        self.params = params
        self._k_per_y = params.gamma / (params.lam * params.eps_P)  # (2.11)
        self.reset()

    def reset(self) -> None:
        self._reset_telemetry()

    def update_lower(self, k: int, t_ns: int, q: Sequence[float], dq: Sequence[float]) -> list[float]:
        ddqd, e, de, s, ny = self._errors(t_ns, q, dq)
        return self._law(q, dq, ddqd, e, de, s, self._k_per_y * ny)


class Ch2AdaptiveRobust(_Ch2Base):
    """Adaptive robust control of Theorem 2.2: k = gamma^ ||y_d+||/(lam eps) (2.20), gamma^ by (2.21)
    integrated with explicit Euler over the sample period: sample i uses gamma^_i, then
    gamma^_{i+1} = gamma^_i + T rho ||y_d+|| ||s|| if ||s|| >= lam eps (else unchanged)."""

    scheme = "ch2_adaptive_robust"
    params_type = Ch2AdaptiveParams

    def __init__(
        self, model: Any, phi_hat: Sequence[float], trajectory: Trajectory, params: Ch2AdaptiveParams
    ):
        super().__init__(model, phi_hat, trajectory, params.period_ns, params.lam)
        self.params = params
        self._inv_lam_eps = 1.0 / (params.lam * params.eps)
        self._threshold = params.lam * params.eps
        self._T_rho = params.period_ns * 1e-9 * params.rho
        self._delta = params.delta
        self.reset()

    def reset(self) -> None:
        self.gamma_hat = self.params.gamma0
        self._reset_telemetry()
        self._tel["gamma_hat"] = self.gamma_hat

    def update_lower(self, k: int, t_ns: int, q: Sequence[float], dq: Sequence[float]) -> list[float]:
        ddqd, e, de, s, ny = self._errors(t_ns, q, dq)
        ny_plus = ny + self._delta
        gamma_hat = self.gamma_hat
        u = self._law(q, dq, ddqd, e, de, s, gamma_hat * ny_plus * self._inv_lam_eps)  # (2.20)
        self._tel["gamma_hat"] = gamma_hat
        ns = norm(s)
        if ns >= self._threshold:  # (2.21)
            self.gamma_hat = gamma_hat + self._T_rho * ny_plus * ns
        return u
