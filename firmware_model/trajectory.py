"""Desired joint trajectories theta_d(t) with analytic first and second derivatives.

`eval(t)` takes seconds (float) and returns (q, dq, ddq) as lists of floats.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def _elementwise(f, x: np.ndarray) -> np.ndarray:
    # libm's result per element: numpy's SIMD sin / cos may differ in the last bit (and by CPU), and
    # eval_many must be eval bit for bit
    return np.fromiter(map(f, x.tolist()), dtype=float, count=x.size).reshape(x.shape)


class Trajectory:
    n: int

    def eval(self, t: float) -> tuple[list[float], list[float], list[float]]:
        raise NotImplementedError

    def eval_many(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """eval at every t of ts (seconds): (q, dq, ddq), each [len(ts), n], bit for bit eval's numbers
        (the design's worst-case searches sample the trajectory ~10^5 times)."""
        rows = [self.eval(float(t)) for t in np.asarray(ts, dtype=float).tolist()]
        if not rows:
            return np.empty((0, self.n)), np.empty((0, self.n)), np.empty((0, self.n))
        q, dq, ddq = zip(*rows)
        return np.array(q, dtype=float), np.array(dq, dtype=float), np.array(ddq, dtype=float)

    def position_velocity(self, t: float) -> tuple[list[float], list[float]]:
        """(q, dq) of eval(t), the same numbers (a controller's telemetry needs no acceleration)."""
        q, dq, _ = self.eval(t)
        return q, dq


@dataclass(frozen=True)
class Cosine(Trajectory):
    """theta_dj(t) = offset_j + amplitude_j cos(omega t + phase_j), as (5.118) and (6.54)."""

    offset: tuple[float, ...]
    amplitude: tuple[float, ...]
    omega: float
    phase: tuple[float, ...] = ()

    def __post_init__(self):
        if len(self.offset) != len(self.amplitude):
            raise ValueError("offset and amplitude must have the same length")
        if not self.phase:
            object.__setattr__(self, "phase", (0.0,) * len(self.offset))
        w = self.omega
        # per joint (offset, amplitude, -a w, -a w w, phase): the leading factors of the left-associated
        # products -a * w * s and -a * w * w * c in eval, so folding them changes no rounding
        object.__setattr__(self, "_terms", tuple((o, a, -a * w, -a * w * w, ph)
                                                 for o, a, ph in zip(self.offset, self.amplitude, self.phase)))  # fmt: skip

    @property
    def n(self) -> int:
        return len(self.offset)

    def eval(self, t: float) -> tuple[list[float], list[float], list[float]]:
        wt = self.omega * t
        cos, sin = math.cos, math.sin
        q, dq, ddq = [], [], []
        for o, a, aw, aww, ph in self._terms:
            x = wt + ph
            c = cos(x)
            q.append(o + a * c)
            dq.append(aw * sin(x))
            ddq.append(aww * c)
        return q, dq, ddq

    def eval_many(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # eval's expressions over arrays, in the same order
        wt = self.omega * np.asarray(ts, dtype=float)
        count, n = wt.shape[0], len(self._terms)
        q, dq, ddq = np.empty((count, n)), np.empty((count, n)), np.empty((count, n))
        for j, (o, a, aw, aww, ph) in enumerate(self._terms):
            x = wt + ph
            c = _elementwise(math.cos, x)
            q[:, j] = o + a * c
            dq[:, j] = aw * _elementwise(math.sin, x)
            ddq[:, j] = aww * c
        return q, dq, ddq

    def position_velocity(self, t: float) -> tuple[list[float], list[float]]:
        wt = self.omega * t
        cos, sin = math.cos, math.sin
        terms = self._terms
        if len(terms) == 3:  # the 3-DOF arm written out (a controller's telemetry takes one per tick)
            (o0, a0, w0, _, p0), (o1, a1, w1, _, p1), (o2, a2, w2, _, p2) = terms
            x0, x1, x2 = wt + p0, wt + p1, wt + p2
            return [o0 + a0 * cos(x0), o1 + a1 * cos(x1), o2 + a2 * cos(x2)], [w0 * sin(x0), w1 * sin(x1), w2 * sin(x2)]
        return ([o + a * cos(wt + ph) for o, a, _aw, _aww, ph in terms],
                [aw * sin(wt + ph) for _o, _a, aw, _aww, ph in terms])  # fmt: skip


@dataclass(frozen=True)
class TwoLinkCartesianCosine(Trajectory):
    """End-effector path x = x0 + ax cos(omega t), y = y0 + ay cos(omega t) of a 2-link planar arm
    (thesis (2.33): x0 = 0, ax = 0.35, y0 = 0.35, ay = 0, omega = pi), mapped to joint space by
    closed-form inverse kinematics: theta = IK(x), dtheta = J^-1 dx, ddtheta = J^-1 (ddx - dJ dtheta).
    `elbow` = +1 takes theta2 > 0."""

    l1: float
    l2: float
    x0: float
    ax: float
    y0: float
    ay: float
    omega: float
    elbow: int = 1

    n = 2

    def eval(self, t: float) -> tuple[list[float], list[float], list[float]]:
        w = self.omega
        c, s = math.cos(w * t), math.sin(w * t)
        x, y = self.x0 + self.ax * c, self.y0 + self.ay * c
        dx, dy = -self.ax * w * s, -self.ay * w * s
        ddx, ddy = -self.ax * w * w * c, -self.ay * w * w * c
        l1, l2 = self.l1, self.l2
        c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
        if not -1.0 < c2 < 1.0:
            raise ValueError(f"end-effector point ({x:.4f}, {y:.4f}) at t={t:.4f}s is outside the reachable annulus")
        s2 = self.elbow * math.sqrt(1.0 - c2 * c2)
        q2 = math.atan2(s2, c2)
        q1 = math.atan2(y, x) - math.atan2(l2 * s2, l1 + l2 * c2)
        s1, c1 = math.sin(q1), math.cos(q1)
        s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
        # J = [[-l1 s1 - l2 s12, -l2 s12], [l1 c1 + l2 c12, l2 c12]], det = l1 l2 s2
        j11, j12 = -l1 * s1 - l2 * s12, -l2 * s12
        j21, j22 = l1 * c1 + l2 * c12, l2 * c12
        det = j11 * j22 - j12 * j21
        dq1 = (j22 * dx - j12 * dy) / det
        dq2 = (j11 * dy - j21 * dx) / det
        d12 = dq1 + dq2
        # dJ dtheta
        a1 = -l1 * c1 * dq1 * dq1 - l2 * c12 * d12 * d12
        a2 = -l1 * s1 * dq1 * dq1 - l2 * s12 * d12 * d12
        r1, r2 = ddx - a1, ddy - a2
        ddq1 = (j22 * r1 - j12 * r2) / det
        ddq2 = (j11 * r2 - j21 * r1) / det
        return [q1, q2], [dq1, dq2], [ddq1, ddq2]


def sampled_extrema(traj: Trajectory, t_end: float, dt: float = 1e-3) -> dict[str, list[float]]:
    """Per-joint max |q|, |dq|, |ddq| over [0, t_end] on a grid (for the state sets (5.115)-(5.116))."""
    n = traj.n
    mq, mdq, mddq = [0.0] * n, [0.0] * n, [0.0] * n
    steps = int(round(t_end / dt))
    for i in range(steps + 1):
        q, dq, ddq = traj.eval(i * dt)
        for j in range(n):
            mq[j] = max(mq[j], abs(q[j]))
            mdq[j] = max(mdq[j], abs(dq[j]))
            mddq[j] = max(mddq[j], abs(ddq[j]))
    return {"q": mq, "dq": mdq, "ddq": mddq}


def build(spec: dict, n_expected: int | None = None) -> Trajectory:
    """From a config mapping (already validated by the caller)."""
    kind = spec["type"]
    if kind == "cosine":
        omega = spec.get("omega")
        if omega is None:
            omega = 2.0 * math.pi / float(spec["period_s"])
        traj: Trajectory = Cosine(
            tuple(float(v) for v in spec["offset"]),
            tuple(float(v) for v in spec["amplitude"]),
            float(omega),
            tuple(float(v) for v in spec.get("phase", ())),
        )
    elif kind == "two_link_cartesian_cosine":
        omega = spec.get("omega")
        if omega is None:
            omega = 2.0 * math.pi / float(spec["period_s"])
        traj = TwoLinkCartesianCosine(
            float(spec["l1"]), float(spec["l2"]), float(spec["x0"]), float(spec["ax"]),
            float(spec["y0"]), float(spec["ay"]), float(omega), int(spec.get("elbow", 1)),
        )  # fmt: skip
    else:
        raise ValueError(f"unknown trajectory type {kind!r}")
    if n_expected is not None and traj.n != n_expected:
        raise ValueError(f"trajectory has {traj.n} joints, the arm has {n_expected}")
    return traj


def as_floats(v: Sequence[float]) -> list[float]:
    return [float(x) for x in v]
