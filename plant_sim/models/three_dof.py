"""3-DOF arm of thesis section 6.6, (6.50)-(6.52), without gravity.

Joint 1 turns about the vertical axis, joints 2 and 3 are parallel (pitch) joints.

  P0k = m2 lg2^2 + m3 la^2 + I2k (k = y, z)   P1k = m3 lg3^2 + I3k (k = y, z)   P2 = m3 la lg3
  P3  = m2 lg2^2 + m3 la^2 + (I2y - I2x)     P4  = m3 lg3^2 + (I3y - I3x)

so P3 = P0y - I2x and P4 = P1y - I3x; h below follows from M through the Christoffel symbols
(checked symbolically and in the tests).  The printed y5 is garbled; the one implemented is
y5 = [-2 S23 C23 dq1 (dq2 + dq3), S23 C23 dq1^2, S23 C23 dq1^2], and the second element of y6
(missing in print) is (C23 S2 + S23 C2) dq1^2 - S3 dq3 (2 dq2 + dq3), both read off h2, h3.
Base parameters: phi = (I1z, I2x, I3x, P0y, P0z, P1y, P1z, P2, P3, P4).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from .base import ArmModel, Vector, compile_kernel, elementwise, phi_columns


class ThreeDof(ArmModel):
    name = "three_dof"
    n = 3
    physical_names = ("I1z", "m2", "I2x", "I2y", "I2z", "lg2", "la", "m3", "I3x", "I3y", "I3z", "lg3")
    phi_names = ("I1z", "I2x", "I3x", "P0y", "P0z", "P1y", "P1z", "P2", "P3", "P4")
    m = 19
    #: y1 (3), y2 (3), y3 (4), y4 (3), y5 (3), y6 (3) of (6.51)
    blocks = ((0, 3), (3, 6), (6, 10), (10, 13), (13, 16), (16, 19))

    def phi_from_physical(self, p: Mapping[str, float]) -> tuple[float, ...]:
        base2 = p["m2"] * p["lg2"] ** 2 + p["m3"] * p["la"] ** 2
        base3 = p["m3"] * p["lg3"] ** 2
        return (
            p["I1z"],
            p["I2x"],
            p["I3x"],
            base2 + p["I2y"],  # P0y
            base2 + p["I2z"],  # P0z
            base3 + p["I3y"],  # P1y
            base3 + p["I3z"],  # P1z
            p["m3"] * p["la"] * p["lg3"],  # P2
            base2 + p["I2y"] - p["I2x"],  # P3
            base3 + p["I3y"] - p["I3x"],  # P4
        )

    def mass_matrix(self, phi: Vector, q: Vector) -> list[list[float]]:
        I1z, I2x, I3x, P0y, P0z, P1y, P1z, P2, _P3, _P4 = phi
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        c3 = math.cos(q[2])
        s23, c23 = math.sin(q[1] + q[2]), math.cos(q[1] + q[2])
        m11 = I1z + I2x * s2 * s2 + P0y * c2 * c2 + I3x * s23 * s23 + P1y * c23 * c23 + 2.0 * P2 * c2 * c23
        m22 = P0z + P1z + 2.0 * P2 * c3
        m23 = P1z + P2 * c3
        return [[m11, 0.0, 0.0], [0.0, m22, m23], [0.0, m23, P1z]]

    def bias(self, phi: Vector, q: Vector, dq: Vector) -> list[float]:
        P2, P3, P4 = phi[7], phi[8], phi[9]
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        s3 = math.sin(q[2])
        s23, c23 = math.sin(q[1] + q[2]), math.cos(q[1] + q[2])
        d1, d2, d3 = dq
        a = c23 * s2 + s23 * c2  # sin(2 q2 + q3)
        sc2 = s2 * c2
        sc23 = s23 * c23
        d11 = d1 * d1
        h1 = -2.0 * P3 * sc2 * d1 * d2 - 2.0 * P4 * sc23 * d1 * (d2 + d3) - 2.0 * P2 * (a * d1 * d2 + s23 * c2 * d1 * d3)
        h2 = P3 * sc2 * d11 + P4 * sc23 * d11 + P2 * (a * d11 - s3 * d3 * (2.0 * d2 + d3))
        h3 = P4 * sc23 * d11 + P2 * (s23 * c2 * d11 + s3 * d2 * d2)
        return [h1, h2, h3]

    def mass_matrices(self, phi, q: np.ndarray) -> np.ndarray:
        # `mass_matrix` over arrays, the same expressions in the same order (bit for bit: tested)
        I1z, I2x, I3x, P0y, P0z, P1y, P1z, P2, _P3, _P4 = phi_columns(phi, 10)
        q2, q3 = q[:, 1], q[:, 2]
        s2, c2 = elementwise(math.sin, q2), elementwise(math.cos, q2)
        c3 = elementwise(math.cos, q3)
        q23 = q2 + q3
        s23, c23 = elementwise(math.sin, q23), elementwise(math.cos, q23)
        M = np.zeros((len(q), 3, 3))
        M[:, 0, 0] = I1z + I2x * s2 * s2 + P0y * c2 * c2 + I3x * s23 * s23 + P1y * c23 * c23 + 2.0 * P2 * c2 * c23
        M[:, 1, 1] = P0z + P1z + 2.0 * P2 * c3
        m23 = P1z + P2 * c3
        M[:, 1, 2] = m23
        M[:, 2, 1] = m23
        M[:, 2, 2] = P1z
        return M

    def biases(self, phi, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        cols = phi_columns(phi, 10)
        P2, P3, P4 = cols[7], cols[8], cols[9]
        q2, q3 = q[:, 1], q[:, 2]
        s2, c2 = elementwise(math.sin, q2), elementwise(math.cos, q2)
        s3 = elementwise(math.sin, q3)
        q23 = q2 + q3
        s23, c23 = elementwise(math.sin, q23), elementwise(math.cos, q23)
        d1, d2, d3 = dq[:, 0], dq[:, 1], dq[:, 2]
        a = c23 * s2 + s23 * c2
        sc2 = s2 * c2
        sc23 = s23 * c23
        d11 = d1 * d1
        h = np.empty((len(q), 3))
        h[:, 0] = -2.0 * P3 * sc2 * d1 * d2 - 2.0 * P4 * sc23 * d1 * (d2 + d3) - 2.0 * P2 * (a * d1 * d2 + s23 * c2 * d1 * d3)
        h[:, 1] = P3 * sc2 * d11 + P4 * sc23 * d11 + P2 * (a * d11 - s3 * d3 * (2.0 * d2 + d3))
        h[:, 2] = P4 * sc23 * d11 + P2 * (s23 * c2 * d11 + s3 * d2 * d2)
        return h

    def regressor(self, q: Vector, dq: Vector, ddq: Vector) -> list[float]:
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        s3, c3 = math.sin(q[2]), math.cos(q[2])
        s23, c23 = math.sin(q[1] + q[2]), math.cos(q[1] + q[2])
        d1, d2, d3 = dq
        a1, a2, a3 = ddq
        a = c23 * s2 + s23 * c2
        d11 = d1 * d1
        sc2 = s2 * c2
        sc23 = s23 * c23
        return [
            a1, a2, a3,  # y1
            c2 * c23 * a1, c3 * a2, c3 * a3,  # y2
            s2 * s2 * a1, c2 * c2 * a1, s23 * s23 * a1, c23 * c23 * a1,  # y3
            -2.0 * sc2 * d1 * d2, sc2 * d11, 0.0,  # y4
            -2.0 * sc23 * d1 * (d2 + d3), sc23 * d11, sc23 * d11,  # y5
            -2.0 * (a * d1 * d2 + s23 * c2 * d1 * d3),  # y6
            a * d11 - s3 * d3 * (2.0 * d2 + d3),
            s23 * c2 * d11 + s3 * d2 * d2,
        ]  # fmt: skip

    def E(self, phi: Vector) -> list[list[float]]:
        I1z, I2x, I3x, P0y, P0z, P1y, P1z, P2, P3, P4 = phi
        z = 0.0
        return [
            [I1z, z, z, 2 * P2, z, z, I2x, P0y, I3x, P1y, P3, z, z, P4, z, z, P2, z, z],
            [z, P0z + P1z, P1z, z, 2 * P2, P2, z, z, z, z, z, P3, z, z, P4, z, z, P2, z],
            [z, P1z, P1z, z, P2, z, z, z, z, z, z, z, P3, z, z, P4, z, z, P2],
        ]

    def accel(self, phi: Vector, q: Vector, dq: Vector, u: Vector) -> list[float]:
        # closed form: M is block diagonal (1) + (2x2), which the integrator exploits
        I1z, I2x, I3x, P0y, P0z, P1y, P1z, P2, P3, P4 = phi
        s2, c2 = math.sin(q[1]), math.cos(q[1])
        s3, c3 = math.sin(q[2]), math.cos(q[2])
        q23 = q[1] + q[2]
        s23, c23 = math.sin(q23), math.cos(q23)
        d1, d2, d3 = dq
        a = c23 * s2 + s23 * c2
        sc2 = s2 * c2
        sc23 = s23 * c23
        d11 = d1 * d1
        s23c2 = s23 * c2
        m11 = I1z + I2x * s2 * s2 + P0y * c2 * c2 + I3x * s23 * s23 + P1y * c23 * c23 + 2.0 * P2 * c2 * c23
        m22 = P0z + P1z + 2.0 * P2 * c3
        m23 = P1z + P2 * c3
        h1 = -2.0 * P3 * sc2 * d1 * d2 - 2.0 * P4 * sc23 * d1 * (d2 + d3) - 2.0 * P2 * (a * d1 * d2 + s23c2 * d1 * d3)
        h2 = P3 * sc2 * d11 + P4 * sc23 * d11 + P2 * (a * d11 - s3 * d3 * (2.0 * d2 + d3))
        h3 = P4 * sc23 * d11 + P2 * (s23c2 * d11 + s3 * d2 * d2)
        r2 = u[1] - h2
        r3 = u[2] - h3
        det = m22 * P1z - m23 * m23
        return [(u[0] - h1) / m11, (P1z * r2 - m23 * r3) / det, (m22 * r3 - m23 * r2) / det]

    #: `accel` as straight-line source over flat floats, with phi folded into the constants of
    #: `kernel_constants`: inputs X1, X2 (q1, q2: q0 does not enter the dynamics), V0, V1, V2 (dq),
    #: U0, U1, U2 (u); outputs A0, A1, A2.  Bit-for-bit the same arithmetic as `accel`: the folded
    #: factors are the leading operands of left-associated products and sums (2 P2 c2 c23 =
    #: ((2 P2) c2) c23), and the one shared product, P4 sc23 d11, is formed once, as the same
    #: leading product of r2 and r3, so every rounding is the same.  The one copy of this arithmetic:
    #: `accel_kernel` and the fused RK4 of plant_sim.integrators are compiled from it.
    kernel_positions = (1, 2)
    kernel_source = """
s2 = sin(X1)
c2 = cos(X1)
s3 = sin(X2)
c3 = cos(X2)
q23 = X1 + X2
s23 = sin(q23)
c23 = cos(q23)
a = c23 * s2 + s23 * c2
sc2 = s2 * c2
sc23 = s23 * c23
d11 = V0 * V0
s23c2 = s23 * c2
m11 = I1z + I2x * s2 * s2 + P0y * c2 * c2 + I3x * s23 * s23 + P1y * c23 * c23 + P2x2 * c2 * c23
m22 = P0zP1z + P2x2 * c3
m23 = P1z + P2 * c3
h1 = P3xm2 * sc2 * V0 * V1 - P4x2 * sc23 * V0 * (V1 + V2) - P2x2 * (a * V0 * V1 + s23c2 * V0 * V2)
p4d = P4 * sc23 * d11
r2 = U1 - (P3 * sc2 * d11 + p4d + P2 * (a * d11 - s3 * V2 * (2.0 * V1 + V2)))
r3 = U2 - (p4d + P2 * (s23c2 * d11 + s3 * V1 * V1))
det = m22 * P1z - m23 * m23
A0 = (U0 - h1) / m11
A1 = (P1z * r2 - m23 * r3) / det
A2 = (m22 * r3 - m23 * r2) / det
"""

    def kernel_constants(self, phi: Vector) -> dict[str, float]:
        I1z, I2x, I3x, P0y, P0z, P1y, P1z, P2, P3, P4 = (float(x) for x in phi)
        return {"I1z": I1z, "I2x": I2x, "I3x": I3x, "P0y": P0y, "P1y": P1y, "P1z": P1z, "P2": P2, "P3": P3,
                "P4": P4, "P2x2": 2.0 * P2, "P3xm2": -2.0 * P3, "P4x2": 2.0 * P4, "P0zP1z": P0z + P1z}  # fmt: skip

    def accel_kernel(self, phi: Vector):
        """`acc(q1, q2, d1, d2, d3, u0, u1, u2) -> (a0, a1, a2)`: `accel` with phi bound, for the
        integrator's inner loop, compiled from `kernel_source` (bit-for-bit `accel`)."""
        return compile_kernel(self, phi)
