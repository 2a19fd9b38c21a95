"""Transport-agnostic cores of the two nodes, each owning its side of the tick (`hil.schedule`). `hil simulate` drives them directly on a virtual
clock; the bus nodes (`hil plant`, `hil firmware`) drive the very same objects from frames, so a
lockstep run makes the same calls in the same order and gives bit-identical numbers.

PlantCore: the arm, its encoders and torque drives; everything crossing its boundary is integer
(encoder increments, increments/s, torque counts). FirmwareCore: the controller behind the
firmware's own conversions (counts -> rad, N*m -> counts), in read -> update -> write order.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain
from time import perf_counter_ns
from typing import Any

from plant_sim.plant import Plant
from plant_sim.sensors import Encoder, TorqueActuator, decoder, torque_quantizer

_chain = chain.from_iterable


class GroundTruth:
    """Plant state at every integrator (sub-)step: appended by the plant's sub-step hook.

    q, dq and u are flat arrays of doubles, n per sample (`n` is known from the first sample): an array is
    no container to the garbage collector, so the full collections of a long run do not walk every
    recorded value (ch5_fig5_4 recorded 120k lists of floats, half of the objects the collector walked);
    `np.asarray(truth.q).reshape(-1, n)` is the (samples, n) matrix.  t_ns stays a list of ints."""

    __slots__ = ("t_ns", "q", "dq", "u", "n", "decimation", "_count")

    def __init__(self, decimation: int = 1) -> None:
        self.t_ns: list[int] = []
        self.q = array("d")
        self.dq = array("d")
        self.u = array("d")
        self.n = 0  # joints, from the first sample
        self.decimation = decimation
        self._count = 0

    def __call__(self, t_ns: int, q: Sequence[float], dq: Sequence[float], u: Sequence[float]) -> None:
        self._count += 1
        if self._count % self.decimation and self._count != 1:  # the first sample, then every decimation-th
            return
        self.n = len(q)
        self.t_ns.append(t_ns)
        self.q.extend(q)
        self.dq.extend(dq)
        self.u.extend(u)

    def on_substeps(self, t0_ns: int, sub_ns: int, qs: list[tuple[float, ...]], dqs: list[tuple[float, ...]],
                    u: Sequence[float]) -> None:  # fmt: skip
        """A run of full plant sub-steps at once (plant_sim.plant's batch hook): the same samples as one
        __call__ per step (state j at t0_ns + (j + 1) sub_ns)."""
        m = len(qs)
        c0 = self._count
        self._count = c0 + m
        d = self.decimation
        if d == 1:
            self.n = len(u)
            self.t_ns.extend(range(t0_ns + sub_ns, t0_ns + m * sub_ns + 1, sub_ns))
            # array.fromlist copies a list in one loop; extend iterates its argument generically (twice the time)
            self.q.fromlist([*_chain(qs)])
            self.dq.fromlist([*_chain(dqs)])
            self.u.fromlist(list(u) * m)
            return
        for j in range(m):
            c = c0 + 1 + j
            if c % d and c != 1:  # as __call__: the first sample, then every decimation-th
                continue
            self.n = len(u)
            self.t_ns.append(t0_ns + (j + 1) * sub_ns)
            self.q.extend(qs[j])
            self.dq.extend(dqs[j])
            self.u.extend(u)

    def drain(self) -> tuple[list[int], array, array, array]:
        """The samples recorded since the last drain (t_ns, and q, dq, u flat, n per sample), forgotten here:
        a sink that streams them (the bus plant's) keeps this object's memory flat. The decimation phase
        carries on."""
        out = self.t_ns, self.q, self.dq, self.u
        self.t_ns, self.q, self.dq, self.u = [], array("d"), array("d"), array("d")
        return out


class PlantCore:
    """The plant's side of the schedule (`hil.schedule`): on_sync (SAMPLE) and on_command (ACTUATE)."""

    def __init__(self, model: Any, phi: Sequence[float], *, integrator: str, substep_ns: int, q0, dq0,
                 encoders: Sequence[Encoder], actuators: Sequence[TorqueActuator], friction=None,
                 record: GroundTruth | None = None, actuation: str = "on_receipt") -> None:  # fmt: skip
        if actuation not in ("on_receipt", "next_sync"):
            raise ValueError(f"actuation must be on_receipt or next_sync, got {actuation!r}")
        self.truth = record
        self.plant = Plant(
            model, phi, integrator=integrator, substep_ns=substep_ns, q0=q0, dq0=dq0, friction=friction,
            encoders=list(encoders), actuators=list(actuators), on_substep=record,
        )  # fmt: skip
        if record is not None:
            record(0, list(q0), list(dq0), [0.0] * model.n)
        self.at_next_sync = actuation == "next_sync"
        self.held: list[int] | None = None  # next_sync: the command waiting for the next SYNC
        self.applied_t: list[int] = []  # instants at which a command took effect

    @property
    def t_ns(self) -> int:
        return self.plant.t_ns

    def on_sync(self, t_ns: int) -> tuple[list[int], list[int]]:
        """SAMPLE at SYNC t_ns: apply the held command (CiA 402 synchronous mode: the command received in
        period k-1 takes effect at SYNC k), integrate to t_ns, read the encoders (what the TPDOs carry)."""
        if self.held is not None:
            self._apply(t_ns, self.held)
            self.held = None
        self.plant.advance_to(t_ns)
        return self.plant.sample()

    def on_command(self, t_ns: int, counts: Sequence[int]) -> bool:
        """ACTUATE: a complete torque command received at t_ns. Returns True if it took effect now."""
        if self.at_next_sync:
            self.held = list(counts)
            return False
        plant = self.plant  # _apply written out: the per-tick path
        plant.advance_to(t_ns)
        plant.apply_torque_counts(counts)
        self.applied_t.append(t_ns)
        return True

    def set_joint_limits(self, theta_max: Sequence[float] | None) -> None:
        """Mechanical hard stops at +-theta_max (plant_sim.plant.Plant.set_joint_limits)."""
        self.plant.set_joint_limits(theta_max)

    @property
    def stop_events(self) -> list[int]:
        """Per joint: how often it arrived at a hard stop."""
        return list(self.plant.stop_events)

    def sample(self, t_ns: int) -> tuple[list[int], list[int]]:
        """Integrate to t_ns and read the encoders, without the `next_sync` hold (the caller's drives hold)."""
        self.plant.advance_to(t_ns)
        return self.plant.sample()

    def actuate(self, t_ns: int, counts: Sequence[int]) -> None:
        """Apply `counts` at t_ns now (the drives of a bus run decided when: CiA 402 on receipt or at SYNC)."""
        self._apply(t_ns, counts)

    def _apply(self, t_ns: int, counts: Sequence[int]) -> None:
        self.plant.advance_to(t_ns)
        self.plant.apply_torque_counts(counts)
        self.applied_t.append(t_ns)

    def finish(self, t_ns: int) -> None:
        self.plant.advance_to(t_ns)


@dataclass(frozen=True)
class StepTiming:
    """Measured compute time of one tick's phases (ns, perf_counter); upper_ns is None on ticks without it."""

    upper_ns: int | None
    lower_ns: int


_isfinite = math.isfinite

TELEMETRY_KEYS = ("e", "de", "s", "switching_gain", "weight", "u_linearizing", "u_robust", "u")


class FirmwareCore:
    """The firmware's side of the schedule (COMPUTE): counts in, controller update(s), counts out."""

    def __init__(self, controller: Any, encoders: Sequence[Encoder], actuators: Sequence[TorqueActuator],
                 keep_telemetry: bool = True) -> None:  # fmt: skip
        self.controller = controller
        self.encoders = list(encoders)
        self.actuators = list(actuators)
        self.ratio = controller.upper_ratio
        self.period_ns = controller.lower_period_ns
        self.keep = keep_telemetry
        # the conversions with their per-joint constants bound once (plant_sim.sensors; exactly the
        # per-joint methods' numbers); sensor subclasses keep their own methods
        plain = all(type(e) is Encoder for e in self.encoders) and all(type(a) is TorqueActuator for a in self.actuators)
        self._decode = decoder(self.encoders) if plain else self._measure_each
        self._quantize = torque_quantizer(self.actuators) if plain else self._quantize_each
        self.log_k: list[int] = []
        self.log_t: list[int] = []
        self.log_pos: list[tuple[int, ...]] = []
        self.log_vel: list[tuple[int, ...]] = []
        self.log_cmd: list[list[int]] = []
        self.log_telemetry: list[dict[str, Any]] = []

    def measure(self, pos: Sequence[int], vel: Sequence[int]) -> tuple[list[float], list[float]]:
        # increment centre: removes the half-count bias of a floor-quantized encoder
        return self._decode(pos, vel)

    def _measure_each(self, pos: Sequence[int], vel: Sequence[int]) -> tuple[list[float], list[float]]:
        q = [e.counts_to_rad(c, centre=True) for e, c in zip(self.encoders, pos)]
        dq = [e.counts_s_to_rad_s(v) for e, v in zip(self.encoders, vel)]
        return q, dq

    def _quantize_each(self, u: Sequence[float]) -> list[int]:
        return [a.from_nm(x) for a, x in zip(self.actuators, u)]

    def step(self, k: int, t_ns: int, pos: Sequence[int], vel: Sequence[int]) -> tuple[list[int], StepTiming]:
        """One lower-loop tick: the upper loop first on the ticks it shares, then the lower loop; each timed."""
        q, dq = self._decode(pos, vel)
        ctrl = self.controller
        c0 = perf_counter_ns()
        upper = None
        if k % self.ratio == 0:
            ctrl.update_upper(k // self.ratio, t_ns, q, dq)
            c1 = perf_counter_ns()
            upper = c1 - c0
            c0 = c1
        cmd = self._command(k, t_ns, ctrl.update_lower(k, t_ns, q, dq))
        lower = perf_counter_ns() - c0
        self._log(k, t_ns, pos, vel, cmd)
        return cmd, StepTiming(upper, lower)

    def compute(self, k: int, t_ns: int, pos: Sequence[int], vel: Sequence[int]) -> list[int]:
        """`step` without its clock reads, for a runner on virtual time that has no use for them (`hil
        simulate`): the same calls in the same order, the same command and logs."""
        q, dq = self._decode(pos, vel)
        ctrl = self.controller
        if k % self.ratio == 0:
            ctrl.update_upper(k // self.ratio, t_ns, q, dq)
        u = ctrl.update_lower(k, t_ns, q, dq)
        # _command and _log written out (hil simulate's per-tick path): the same check, command and records
        if not all(map(_isfinite, u)):
            raise FloatingPointError(f"controller produced a non-finite torque {u} at t={t_ns} ns")
        cmd = self._quantize(u)
        if self.keep:
            self.log_k.append(k)
            self.log_t.append(t_ns)
            self.log_pos.append(tuple(pos))
            self.log_vel.append(tuple(vel))
            self.log_cmd.append(cmd)
            self.log_telemetry.append(ctrl.telemetry())
        return cmd

    def _command(self, k: int, t_ns: int, u: list[float]) -> list[int]:
        if not all(map(_isfinite, u)):
            raise FloatingPointError(f"controller produced a non-finite torque {u} at t={t_ns} ns")
        return self._quantize(u)

    def _log(self, k: int, t_ns: int, pos: Sequence[int], vel: Sequence[int], cmd: list[int]) -> None:
        if self.keep:
            self.log_k.append(k)
            self.log_t.append(t_ns)
            self.log_pos.append(tuple(pos))  # tuples of ints: untracked by the collector after its first pass
            self.log_vel.append(tuple(vel))
            self.log_cmd.append(cmd)
            self.log_telemetry.append(self.controller.telemetry())
