"""The linear part of the Ch.5 discrete-time description, (5.13)-(5.16), (5.20), (5.29), (5.33), (5.40)-(5.42)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg


@dataclass(frozen=True)
class Ch5Linear:
    n: int
    T: float  # sampling period, s
    lam: float  # lambda of (5.13)
    k1: float
    k2: float
    A: np.ndarray  # (5.20)
    B: np.ndarray  # (5.29)
    B_tilde: np.ndarray  # (5.29)
    K: np.ndarray  # [k1 I, k2 I]
    A_M: np.ndarray  # (5.33)
    Q: np.ndarray  # (5.41)
    P: np.ndarray  # (5.40)

    @property
    def p(self) -> tuple[float, float, float]:
        """(p1, p2, p3) of (5.42)."""
        n = self.n
        return float(self.P[0, 0]), float(self.P[0, n]), float(self.P[n, n])


def ch5_linear(n: int, T: float, lam: float, k1: float, k2: float, q1: float, q2: float, q3: float) -> Ch5Linear:
    I = np.eye(n)
    Z = np.zeros((n, n))
    A = np.block([[I, (T / lam) * I], [Z, I]])
    B = np.vstack([(T * T / 2.0) * I, (lam * T) * I])
    B_tilde = np.vstack([(T * T / 2.0) * I, Z])
    K = np.hstack([k1 * I, k2 * I])
    A_M = A + B @ K
    if max(abs(np.linalg.eigvals(A_M))) >= 1.0:
        raise ValueError("A_M = A + B K is not Schur stable: choose k1, k2 so that |eig(A + B K)| < 1")
    Q = np.block([[q1 * I, q2 * I], [q2 * I, q3 * I]])
    if min(np.linalg.eigvalsh(Q)) <= 0.0:
        raise ValueError("Q of (5.41) must be positive definite")
    # (5.40): A_M^T P A_M - P = -Q; scipy solves A X A^H - X + Q = 0, so pass A_M^T
    P = scipy.linalg.solve_discrete_lyapunov(A_M.T, Q)
    P = 0.5 * (P + P.T)
    return Ch5Linear(n, T, lam, k1, k2, A, B, B_tilde, K, A_M, Q, P)
