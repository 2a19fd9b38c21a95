"""The plant as a discrete-time system with explicit state, on a fixed grid of integer nanoseconds.

The arm is integrated at a declared sub-step on the grid t0 + j * substep_ns.  The torque is a
zero-order hold that changes only when the caller applies a new command, and the caller advances
the plant to the instant the command arrives before applying it.  An arrival inside a sub-step
therefore splits that step: [t_a, t_c] is integrated with the old torque and [t_c, t_b] with the
new one, after which the plant is back on the grid.  This keeps the torque discontinuity at its
true instant whatever the bus latency is, and keeps the grid independent of message timing, so
the same run with and without a bus integrates the same steps.

Joint limits (`set_joint_limits(theta_max)`): mechanical hard stops at +-theta_max per joint, modelled as
an inelastic stop (restitution 0) checked after every integrator (sub-)step: a joint past its stop is
put back on it and its velocity into the stop is set to zero; its velocity away from the stop is kept.
Not modelled: the stop's reaction on the other joints (the impulse of a real collision, and the
constraint force while a joint is pressed on its stop: the other joints keep the free arm's coupling,
so a joint can be pulled off its stop again), and the crossing instant (a step that crosses the stop
is not split there): the stop acts at the sub-step resolution. It is a range guard, not a contact model.
`stop_events[j]` counts the arrivals of joint j at a stop (from inside to the stop).

Times are Python ints (ns) throughout; only the step length handed to the integrator is a float
(ns * 1e-9 s).  Floats for time would drift off the grid after ~1e7 steps.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Sequence

from .integrators import make_multistep, make_stepper
from .models.base import ArmModel, Vector
from .sensors import Encoder, TorqueActuator, per_joint, sampler, torque_drive

#: on_substep(t_ns, q, dq, u): called after every integrator (sub-)step with the new state.
#: The lists are never mutated by the plant afterwards, so a recorder may keep them as they are.
SubstepHook = Callable[[int, list[float], list[float], list[float]], None]
#: A hook may also have `on_substeps(t0_ns, substep_ns, qs, dqs, u)`: the plant then hands it a run of
#: full grid steps from t0_ns in one call (state j at t0_ns + (j + 1) * substep_ns, all under torque u;
#: q and dq as tuples, from the fused RK4) instead of one call per step; it must record exactly what the
#: per-step calls would have.


class Plant:
    def __init__(
        self,
        model: ArmModel,
        phi: Vector,
        *,
        integrator: str = "rk4",
        substep_ns: int,
        q0: Vector | None = None,
        dq0: Vector | None = None,
        t0_ns: int = 0,
        friction: Sequence[float] | None = None,
        encoders: Encoder | Sequence[Encoder] | None = None,
        actuators: TorqueActuator | Sequence[TorqueActuator] | None = None,
        on_substep: SubstepHook | None = None,
    ) -> None:
        n = model.n
        self.model = model
        self.phi = tuple(float(x) for x in phi)
        self.integrator = integrator
        self.friction = None if friction is None else tuple(float(b) for b in friction)
        self._step = make_stepper(integrator, model, self.phi, self.friction)
        sub = operator.index(substep_ns)
        if sub <= 0:
            raise ValueError(f"substep_ns must be a positive integer, got {sub}")
        self.substep_ns = sub
        self._h = sub * 1e-9
        self.t0_ns = operator.index(t0_ns)
        self._t = self.t0_ns
        self._q = _vec(q0, n, "q0")
        self._dq = _vec(dq0, n, "dq0")
        self._u = [0.0] * n
        self._counts: list[int] | None = None
        self.encoders = None if encoders is None else per_joint(encoders, n, "encoders")
        # the per-joint Encoder methods bound once (subclasses keep their own methods)
        self._sample = None
        if self.encoders is not None and all(type(e) is Encoder for e in self.encoders):
            self._sample = sampler(self.encoders)
        self.actuators = None if actuators is None else per_joint(actuators, n, "actuators")
        self._drive = None
        if self.actuators is not None and all(type(a) is TorqueActuator for a in self.actuators):
            self._drive = torque_drive(self.actuators)
        self.on_substep = on_substep
        self.joint_limits: tuple[float, ...] | None = None
        self.stop_events = [0] * n
        self._free_step = self._step
        # runs of full sub-steps: the fused RK4 where the model has one (the same numbers, see integrators)
        self._multistep = make_multistep(integrator, model, self.phi, self.friction)
        self._box: tuple[float, ...] | None = None  # (-lim0, lim0, ..): the joint limits for the fused RK4
        self._stop = None

    def set_joint_limits(self, theta_max: Sequence[float] | None) -> None:
        """Hard stops at +-theta_max[j] (rad, > 0) from now on (None: none); see the module docstring."""
        if theta_max is None:
            self.joint_limits = None
            self._step = self._free_step
            self._box = self._stop = None
            return
        lim = tuple(float(x) for x in theta_max)
        if len(lim) != self.model.n or not all(x > 0 and math.isfinite(x) for x in lim):
            raise ValueError(f"joint limits must be {self.model.n} positive finite angles, got {theta_max!r}")
        self.joint_limits = lim
        free, events, n = self._free_step, self.stop_events, self.model.n

        def stop(q, q1, dq1):
            for j in range(n):
                hi = lim[j]
                x = q1[j]
                if x > hi or x < -hi:
                    stop = hi if x > 0 else -hi
                    q1, dq1 = list(q1), list(dq1)  # new lists: the hooks may hold the stepper's
                    if q[j] != stop:
                        events[j] += 1
                    q1[j] = stop
                    if dq1[j] * stop > 0:
                        dq1[j] = 0.0  # inelastic: the motion into the stop ends there
            return q1, dq1

        # the sub-step's hot path: one chained comparison per joint while every joint is inside its range
        # (a NaN fails it, and `stop` then decides as it always did)
        if n == 3:
            l0, l1, l2 = lim
            m0, m1, m2 = -l0, -l1, -l2

            def step(q, dq, u, h):
                q1, dq1 = free(q, dq, u, h)
                a, b, c = q1
                if m0 <= a <= l0 and m1 <= b <= l1 and m2 <= c <= l2:
                    return q1, dq1
                return stop(q, q1, dq1)
        elif n == 2:
            l0, l1 = lim
            m0, m1 = -l0, -l1

            def step(q, dq, u, h):
                q1, dq1 = free(q, dq, u, h)
                a, b = q1
                if m0 <= a <= l0 and m1 <= b <= l1:
                    return q1, dq1
                return stop(q, q1, dq1)
        else:

            def step(q, dq, u, h):
                q1, dq1 = free(q, dq, u, h)
                return stop(q, q1, dq1)

        self._step = step
        self._box = tuple(x for hi in lim for x in (-hi, hi))
        self._stop = stop

    # --- state (ground truth)

    @property
    def n(self) -> int:
        return self.model.n

    @property
    def t_ns(self) -> int:
        return self._t

    @property
    def q(self) -> list[float]:
        return list(self._q)

    @property
    def dq(self) -> list[float]:
        return list(self._dq)

    @property
    def u(self) -> list[float]:
        """Torque currently held [N m], after actuator saturation."""
        return list(self._u)

    @property
    def command_counts(self) -> list[int] | None:
        """Last integer command given to apply_torque_counts (before saturation), None if none."""
        return None if self._counts is None else list(self._counts)

    def kinetic_energy(self) -> float:
        return self.model.kinetic_energy(self.phi, self._q, self._dq)

    # --- time

    def advance_to(self, t_ns: int) -> None:
        """Integrate from t_ns to the given instant under the torque currently held."""
        t = operator.index(t_ns)
        cur = self._t
        if t < cur:
            raise ValueError(f"cannot integrate backwards: plant is at {cur} ns, asked for {t} ns")
        if t == cur:
            return
        step = self._step
        u = self._u
        q = self._q
        dq = self._dq
        sub = self.substep_ns
        hook = self.on_substep
        # back onto the grid first, if an earlier call or t0 left us inside a step
        off = (cur - self.t0_ns) % sub
        if off:
            nxt = min(cur + sub - off, t)
            q, dq = step(q, dq, u, (nxt - cur) * 1e-9)
            cur = nxt
            if hook is not None:
                hook(cur, q, dq, u)
        nfull = (t - cur) // sub
        if nfull:
            h = self._h
            batch = getattr(hook, "on_substeps", None)
            multi = self._multistep
            if multi is not None and (hook is None or batch is not None):
                if hook is None:
                    q, dq = multi(q, dq, u, h, nfull, self._box, self._stop)
                else:  # the full steps' states handed over in one call (see SubstepHook)
                    qs: list[tuple[float, ...]] = []
                    dqs: list[tuple[float, ...]] = []
                    q, dq = multi(q, dq, u, h, nfull, self._box, self._stop, qs.append, dqs.append)
                    batch(cur, sub, qs, dqs, u)
                cur += nfull * sub
            elif hook is None:
                for _ in range(nfull):
                    q, dq = step(q, dq, u, h)
                cur += nfull * sub
            else:
                for _ in range(nfull):
                    q, dq = step(q, dq, u, h)
                    cur += sub
                    hook(cur, q, dq, u)
        if cur < t:
            q, dq = step(q, dq, u, (t - cur) * 1e-9)
            cur = t
            if hook is not None:
                hook(cur, q, dq, u)
        self._q = q
        self._dq = dq
        self._t = cur

    # --- boundary: actuators in, sensors out

    def apply_torque_counts(self, counts: Sequence[int]) -> None:
        """Hold the torque the actuators deliver for this integer command, from now on."""
        acts = self.actuators
        if acts is None:
            raise RuntimeError("plant has no actuator model; use apply_torque() for float torques")
        c = [operator.index(x) for x in counts]
        if len(c) != len(acts):
            raise ValueError(f"{len(c)} torque commands for {len(acts)} joints")
        self._counts = c
        # a fresh list each time: sub-step hooks may hold on to the previous one
        drive = self._drive
        self._u = drive(c) if drive is not None else [a.to_nm(x) for a, x in zip(acts, c, strict=True)]

    def apply_torque(self, u_nm: Sequence[float]) -> None:
        """Hold a float torque [N m] from now on, clipped to the actuator range if there is one."""
        u = [float(x) for x in u_nm]
        if len(u) != self.model.n:
            raise ValueError(f"{len(u)} torques for {self.model.n} joints")
        if not all(math.isfinite(x) for x in u):
            raise ValueError(f"non-finite torque {u}")
        if self.actuators is not None:
            u = [a.saturate_nm(x) for a, x in zip(self.actuators, u, strict=True)]
        self._counts = None
        self._u = u

    def sample(self) -> tuple[list[int], list[int]]:
        """Encoder readings now: (position counts, velocity counts per second) per joint."""
        if self._sample is not None:
            return self._sample(self._q, self._dq)
        encs = self.encoders
        if encs is None:
            raise RuntimeError("plant has no encoder model")
        return (
            [e.rad_to_counts(x) for e, x in zip(encs, self._q, strict=True)],
            [e.rad_s_to_counts_s(v) for e, v in zip(encs, self._dq, strict=True)],
        )

    def __repr__(self) -> str:
        return (
            f"Plant({self.model.name}, integrator={self.integrator!r}, substep_ns={self.substep_ns}, "
            f"t_ns={self._t})"
        )


def _vec(x: Vector | None, n: int, what: str) -> list[float]:
    if x is None:
        return [0.0] * n
    v = [float(a) for a in x]
    if len(v) != n:
        raise ValueError(f"{what} has {len(v)} entries, model has {n} joints")
    return v
