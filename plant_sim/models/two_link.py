"""2-link planar arm of thesis section 2.5 / 5.5 (horizontal plane, no gravity).

phi1 = m1 lg1^2 + I1 + m2 l1^2,  phi2 = m2 l1 lg2,  phi3 = m2 lg2^2 + I2.

The printed h carries phi3 in front of the Coriolis terms; the Christoffel symbols of M give phi2
(d M11 / d q2 = -2 phi2 S2), which is what is implemented and tested.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from .base import ArmModel, Vector, compile_kernel, elementwise, phi_columns


class TwoLinkPlanar(ArmModel):
    name = "two_link_planar"
    n = 2
    physical_names = ("m1", "I1", "l1", "lg1", "m2", "I2", "l2", "lg2")
    phi_names = ("phi1", "phi2", "phi3")
    m = 6
    blocks = ((0, 2), (2, 4), (4, 6))

    def phi_from_physical(self, p: Mapping[str, float]) -> tuple[float, float, float]:
        return (
            p["m1"] * p["lg1"] ** 2 + p["I1"] + p["m2"] * p["l1"] ** 2,
            p["m2"] * p["l1"] * p["lg2"],
            p["m2"] * p["lg2"] ** 2 + p["I2"],
        )

    def mass_matrix(self, phi: Vector, q: Vector) -> list[list[float]]:
        p1, p2, p3 = phi
        c2 = math.cos(q[1])
        m12 = p3 + p2 * c2
        return [[p1 + p3 + 2.0 * p2 * c2, m12], [m12, p3]]

    def bias(self, phi: Vector, q: Vector, dq: Vector) -> list[float]:
        p2 = phi[1]
        s2 = math.sin(q[1])
        d1, d2 = dq[0], dq[1]
        return [-p2 * s2 * (2.0 * d1 * d2 + d2 * d2), p2 * s2 * d1 * d1]

    def mass_matrices(self, phi, q: np.ndarray) -> np.ndarray:
        # `mass_matrix` over arrays, the same expressions in the same order (bit for bit: tested)
        p1, p2, p3 = phi_columns(phi, 3)
        c2 = elementwise(math.cos, q[:, 1])
        m12 = p3 + p2 * c2
        M = np.empty((len(q), 2, 2))
        M[:, 0, 0] = p1 + p3 + 2.0 * p2 * c2
        M[:, 0, 1] = m12
        M[:, 1, 0] = m12
        M[:, 1, 1] = p3
        return M

    def biases(self, phi, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        p2 = phi_columns(phi, 3)[1]
        s2 = elementwise(math.sin, q[:, 1])
        d1, d2 = dq[:, 0], dq[:, 1]
        h = np.empty((len(q), 2))
        h[:, 0] = -p2 * s2 * (2.0 * d1 * d2 + d2 * d2)
        h[:, 1] = p2 * s2 * d1 * d1
        return h

    def regressor(self, q: Vector, dq: Vector, ddq: Vector) -> list[float]:
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        d1, d2 = dq[0], dq[1]
        a1, a2 = ddq[0], ddq[1]
        return [a1, a2, c2 * a1, c2 * a2, -s2 * (2.0 * d1 * d2 + d2 * d2), s2 * d1 * d1]

    def E(self, phi: Vector) -> list[list[float]]:
        p1, p2, p3 = phi
        return [
            [p1 + p3, p3, 2.0 * p2, p2, p2, 0.0],
            [p3, p3, p2, 0.0, 0.0, p2],
        ]

    def accel(self, phi: Vector, q: Vector, dq: Vector, u: Vector) -> list[float]:
        # closed form: this is the integrator's inner call
        p1, p2, p3 = phi
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        d1, d2 = dq[0], dq[1]
        m11 = p1 + p3 + 2.0 * p2 * c2
        m12 = p3 + p2 * c2
        r1 = u[0] + p2 * s2 * (2.0 * d1 * d2 + d2 * d2)
        r2 = u[1] - p2 * s2 * d1 * d1
        det = m11 * p3 - m12 * m12
        return [(p3 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det]

    #: `accel` as straight-line source (see ThreeDof.kernel_source): inputs X1 (q1), V0, V1, U0, U1;
    #: outputs A0, A1.  Bit-for-bit `accel`: p1 + p3 and 2 p2 are the leading operands of
    #: left-associated sums and products there, and p2 s2 is the same leading product in r1 and r2.
    kernel_positions = (1,)
    kernel_source = """
s2 = sin(X1)
c2 = cos(X1)
m11 = p13 + p2x2 * c2
m12 = p3 + p2 * c2
ps = p2 * s2
r1 = U0 + ps * (2.0 * V0 * V1 + V1 * V1)
r2 = U1 - ps * V0 * V0
det = m11 * p3 - m12 * m12
A0 = (p3 * r1 - m12 * r2) / det
A1 = (m11 * r2 - m12 * r1) / det
"""

    def kernel_constants(self, phi: Vector) -> dict[str, float]:
        p1, p2, p3 = (float(x) for x in phi)
        return {"p2": p2, "p3": p3, "p13": p1 + p3, "p2x2": 2.0 * p2}

    def accel_kernel(self, phi: Vector):
        """`acc(q1, d1, d2, u0, u1) -> (a0, a1)`: `accel` with phi bound, for the integrator's inner
        loop, compiled from `kernel_source` (bit-for-bit `accel`)."""
        return compile_kernel(self, phi)

    # kinematics, for end-effector trajectories (section 2.5) and plots
    @staticmethod
    def forward_kinematics(q: Vector, l1: float, l2: float) -> tuple[float, float]:
        return (
            l1 * math.cos(q[0]) + l2 * math.cos(q[0] + q[1]),
            l1 * math.sin(q[0]) + l2 * math.sin(q[0] + q[1]),
        )
