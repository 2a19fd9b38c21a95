"""Manipulator models in the regressor form of Feature 2.2 / 6.2 of the thesis:

    M(phi, q) ddq + h(phi, q, dq) = E(phi) y(q, dq, ddq)

The hot path is plain floats (tuples/lists): at n <= 3, numpy costs 10-20x more per call.
Physical parameters (masses, inertias, lengths) map to the base parameter vector phi through
`phi_from_physical`; M, h, E and y take phi, so the firmware can evaluate the same structure
at its nominal estimate phi_hat while the plant uses the real phi.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence

import numpy as np

Vector = Sequence[float]
Matrix = Sequence[Sequence[float]]


def elementwise(f, x: np.ndarray) -> np.ndarray:
    """f (a `math` function) of every element. numpy's own sin / cos may take a SIMD path whose last
    bit differs from libm's and from one CPU to another; the batched dynamics must equal the scalar
    ones bit for bit (the designs, and through them the torques, depend on it)."""
    return np.fromiter(map(f, x.tolist()), dtype=float, count=x.size).reshape(x.shape)


def phi_columns(phi, p: int) -> tuple:
    """The p base parameters as scalars (one phi for every sample) or as columns (phi [N, p])."""
    a = np.asarray(phi, dtype=float)
    if a.ndim == 1:
        return tuple(a.tolist())
    return tuple(a[:, i] for i in range(p))


class ArmModel:
    """Interface every arm model implements (documented here, duck-typed by firmware_model)."""

    name: str = "arm"
    n: int = 0
    #: names of the physical parameters the model is built from (config keys)
    physical_names: tuple[str, ...] = ()
    #: names of the base parameters phi (the entries of E)
    phi_names: tuple[str, ...] = ()
    #: regressor length m (E is n x m)
    m: int = 0
    #: half-open index ranges of the regressor blocks y_k (for g of (6.53))
    blocks: tuple[tuple[int, int], ...] = ()

    def phi_from_physical(self, p: Mapping[str, float]) -> tuple[float, ...]:
        raise NotImplementedError

    def mass_matrix(self, phi: Vector, q: Vector) -> list[list[float]]:
        raise NotImplementedError

    def bias(self, phi: Vector, q: Vector, dq: Vector) -> list[float]:
        """h(phi, q, dq): centrifugal and Coriolis (and gravity where the model has it)."""
        raise NotImplementedError

    def regressor(self, q: Vector, dq: Vector, ddq: Vector) -> list[float]:
        raise NotImplementedError

    def mass_matrices(self, phi, q: np.ndarray) -> np.ndarray:
        """M(phi, q) for stacked q [N, n] (phi one vector or [N, p]): [N, n, n], bit for bit `mass_matrix`
        of each sample (the design's worst-case searches evaluate it ~10^6 times). Models override it
        with array forms of the same expressions."""
        rows = _phi_rows(phi, len(q))
        return np.array([self.mass_matrix(p, x) for p, x in zip(rows, q.tolist())], dtype=float).reshape(len(q), self.n, self.n)

    def biases(self, phi, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """h(phi, q, dq) for stacked samples: [N, n], bit for bit `bias` of each."""
        rows = _phi_rows(phi, len(q))
        return np.array([self.bias(p, x, v) for p, x, v in zip(rows, q.tolist(), dq.tolist())], dtype=float).reshape(len(q), self.n)

    def E(self, phi: Vector) -> list[list[float]]:
        raise NotImplementedError

    # --- generic helpers (correct for every model; subclasses may override with faster closed forms)

    def accel(self, phi: Vector, q: Vector, dq: Vector, u: Vector) -> list[float]:
        """Forward dynamics ddq = M^-1 (u - h)."""
        h = self.bias(phi, q, dq)
        return solve(self.mass_matrix(phi, q), [ui - hi for ui, hi in zip(u, h, strict=True)])

    #: `accel` as straight-line source over flat floats, or None (see ThreeDof.kernel_source):
    #: inputs X<i> for i in kernel_positions, V<j>, U<j>; outputs A<j>; constants from kernel_constants
    kernel_positions: tuple[int, ...] = ()
    kernel_source: str | None = None

    def kernel_constants(self, phi: Vector) -> dict[str, float]:
        return {}

    def accel_kernel(self, phi: Vector):
        """`accel` with phi bound and flat float arguments, bit-identical to it, for the integrator's
        inner loop; None if the model has none (the integrator then calls `accel`).  The argument list
        is (X<i> for i in kernel_positions, V0.., U0..) -> (A0, ..)."""
        return None if self.kernel_source is None else compile_kernel(self, phi)

    def E_times_y(self, phi: Vector, y: Vector) -> list[float]:
        return [sum(e * v for e, v in zip(row, y, strict=True)) for row in self.E(phi)]

    def kinetic_energy(self, phi: Vector, q: Vector, dq: Vector) -> float:
        M = self.mass_matrix(phi, q)
        return 0.5 * sum(dq[i] * M[i][j] * dq[j] for i in range(self.n) for j in range(self.n))

    def potential_energy(self, phi: Vector, q: Vector) -> float:
        return 0.0


def solve(M: Matrix, b: Vector) -> list[float]:
    """Solve M x = b for n <= 3 in closed form (Cramer / cofactors); Gaussian elimination above."""
    n = len(b)
    if n == 1:
        return [b[0] / M[0][0]]
    if n == 2:
        a, c = M[0][0], M[0][1]
        d, e = M[1][0], M[1][1]
        det = a * e - c * d
        return [(e * b[0] - c * b[1]) / det, (a * b[1] - d * b[0]) / det]
    if n == 3:
        (a, b_, c), (d, e, f), (g, h, i) = M
        A = e * i - f * h
        B = f * g - d * i
        C = d * h - e * g
        det = a * A + b_ * B + c * C
        x0 = (A * b[0] + (c * h - b_ * i) * b[1] + (b_ * f - c * e) * b[2]) / det
        x1 = (B * b[0] + (a * i - c * g) * b[1] + (c * d - a * f) * b[2]) / det
        x2 = (C * b[0] + (b_ * g - a * h) * b[1] + (a * e - b_ * d) * b[2]) / det
        return [x0, x1, x2]
    # general case: Gaussian elimination with partial pivoting
    A = [list(row) + [bi] for row, bi in zip(M, b, strict=True)]
    for k in range(n):
        p = max(range(k, n), key=lambda r: abs(A[r][k]))
        A[k], A[p] = A[p], A[k]
        for r in range(k + 1, n):
            f = A[r][k] / A[k][k]
            for c in range(k, n + 1):
                A[r][c] -= f * A[k][c]
    x = [0.0] * n
    for k in range(n - 1, -1, -1):
        x[k] = (A[k][n] - sum(A[k][c] * x[c] for c in range(k + 1, n))) / A[k][k]
    return x


def inverse(M: Matrix) -> list[list[float]]:
    n = len(M)
    cols = [solve(M, [1.0 if i == j else 0.0 for i in range(n)]) for j in range(n)]
    return [[cols[j][i] for j in range(n)] for i in range(n)]


def matmul(A: Matrix, B: Matrix) -> list[list[float]]:
    return [[sum(a * b for a, b in zip(row, col, strict=True)) for col in zip(*B, strict=True)] for row in A]


def matvec(A: Matrix, x: Vector) -> list[float]:
    return [sum(a * b for a, b in zip(row, x, strict=True)) for row in A]


def norm(x: Vector) -> float:
    return math.sqrt(sum(v * v for v in x))


def compile_kernel(model: ArmModel, phi: Vector):
    """`acc(X.., V.., U..) -> (A..)` compiled from the model's kernel_source, its constants (and sin,
    cos) bound as closure cells, as a hand-written closure would have them."""
    consts = model.kernel_constants(phi)
    make = _kernel_factory(model.name, model.n, tuple(model.kernel_positions), model.kernel_source.strip(), tuple(consts))
    return make(*consts.values(), math.sin, math.cos)


@functools.lru_cache(maxsize=16)
def _kernel_factory(model_name: str, n: int, pos: tuple[int, ...], src: str, consts: tuple[str, ...]):
    """`make(*constants, sin, cos) -> acc`, compiled once per process (a Plant is made per run)."""
    args = [f"X{i}" for i in pos] + [f"V{j}" for j in range(n)] + [f"U{j}" for j in range(n)]
    body = "".join(f"        {line}\n" for line in src.splitlines())
    code = (f"def make({', '.join(consts)}, sin, cos):\n"
            f"    def acc({', '.join(args)}):\n{body}        return {', '.join(f'A{j}' for j in range(n))}\n"
            f"    return acc\n")  # fmt: skip
    ns: dict = {}
    exec(compile(code, f"<{model_name} accel kernel>", "exec"), ns)  # noqa: S102 (our own source text)
    return ns["make"]


def _phi_rows(phi, count: int) -> list:
    a = np.asarray(phi, dtype=float)
    if a.ndim == 1:
        return [tuple(a.tolist())] * count
    return [tuple(r) for r in a.tolist()]
