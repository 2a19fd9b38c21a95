"""Transport-agnostic cores of the two nodes. `hil simulate` drives them directly on a virtual
clock; the bus nodes (`hil plant`, `hil firmware`) drive the very same objects from frames, so a
lockstep run makes the same calls in the same order and gives bit-identical numbers.

PlantCore: the arm, its encoders and torque drives; everything crossing its boundary is integer
(encoder increments, increments/s, torque counts). FirmwareCore: the controller behind the
firmware's own conversions (counts -> rad, N*m -> counts), in read -> update -> write order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from plant_sim.plant import Plant
from plant_sim.sensors import Encoder, TorqueActuator


class GroundTruth:
    """Plant state at every integrator (sub-)step: appended by the plant's sub-step hook."""

    __slots__ = ("t_ns", "q", "dq", "u", "decimation", "_count")

    def __init__(self, decimation: int = 1) -> None:
        self.t_ns: list[int] = []
        self.q: list[list[float]] = []
        self.dq: list[list[float]] = []
        self.u: list[list[float]] = []
        self.decimation = decimation
        self._count = 0

    def __call__(self, t_ns: int, q: list[float], dq: list[float], u: list[float]) -> None:
        self._count += 1
        if self._count % self.decimation and self.t_ns:
            return
        # the plant never mutates these lists after handing them over
        self.t_ns.append(t_ns)
        self.q.append(q)
        self.dq.append(dq)
        self.u.append(u)


class PlantCore:
    def __init__(self, model: Any, phi: Sequence[float], *, integrator: str, substep_ns: int, q0, dq0,
                 encoders: Sequence[Encoder], actuators: Sequence[TorqueActuator], friction=None,
                 record: GroundTruth | None = None) -> None:  # fmt: skip
        self.truth = record
        self.plant = Plant(
            model, phi, integrator=integrator, substep_ns=substep_ns, q0=q0, dq0=dq0, friction=friction,
            encoders=list(encoders), actuators=list(actuators), on_substep=record,
        )  # fmt: skip
        if record is not None:
            record(0, list(q0), list(dq0), [0.0] * model.n)
        #: (t_ns, counts, applied N*m) for every command applied
        self.applied: list[tuple[int, list[int], list[float]]] = []

    def sample(self, t_ns: int) -> tuple[list[int], list[int]]:
        """Integrate to t_ns and read the encoders (what a TPDO carries at SYNC)."""
        self.plant.advance_to(t_ns)
        return self.plant.sample()

    def apply(self, t_ns: int, counts: Sequence[int]) -> None:
        """The torque command takes effect at t_ns (arrival, or the SYNC after it)."""
        self.plant.advance_to(t_ns)
        self.plant.apply_torque_counts(counts)
        self.applied.append((t_ns, list(counts), self.plant.u))

    def finish(self, t_ns: int) -> None:
        self.plant.advance_to(t_ns)


class FirmwareCore:
    """The firmware's sample: counts in, controller update(s), counts out."""

    def __init__(self, controller: Any, encoders: Sequence[Encoder], actuators: Sequence[TorqueActuator],
                 keep_telemetry: bool = True) -> None:  # fmt: skip
        self.controller = controller
        self.encoders = list(encoders)
        self.actuators = list(actuators)
        self.ratio = controller.upper_ratio
        self.period_ns = controller.lower_period_ns
        self.keep = keep_telemetry
        self.log_t: list[int] = []
        self.log_pos: list[list[int]] = []
        self.log_vel: list[list[int]] = []
        self.log_cmd: list[list[int]] = []
        self.log_telemetry: list[dict[str, Any]] = []

    def measure(self, pos: Sequence[int], vel: Sequence[int]) -> tuple[list[float], list[float]]:
        # increment centre: removes the half-count bias of a floor-quantized encoder
        q = [e.counts_to_rad(c, centre=True) for e, c in zip(self.encoders, pos)]
        dq = [e.counts_s_to_rad_s(v) for e, v in zip(self.encoders, vel)]
        return q, dq

    def update_upper(self, k: int, t_ns: int, pos: Sequence[int], vel: Sequence[int]) -> None:
        q, dq = self.measure(pos, vel)
        self.controller.update_upper(k // self.ratio, t_ns, q, dq)

    def update_lower(self, k: int, t_ns: int, pos: Sequence[int], vel: Sequence[int]) -> list[int]:
        q, dq = self.measure(pos, vel)
        u = self.controller.update_lower(k, t_ns, q, dq)
        for x in u:
            if not math.isfinite(x):
                raise FloatingPointError(f"controller produced a non-finite torque {u} at t={t_ns} ns")
        cmd = [a.from_nm(x) for a, x in zip(self.actuators, u)]
        if self.keep:
            self.log_t.append(t_ns)
            self.log_pos.append(list(pos))
            self.log_vel.append(list(vel))
            self.log_cmd.append(cmd)
            self.log_telemetry.append(self.controller.telemetry())
        return cmd

    def step(self, k: int, t_ns: int, pos: Sequence[int], vel: Sequence[int]) -> list[int]:
        """One lower-loop tick, running the upper loop first on the ticks it shares."""
        if k % self.ratio == 0:
            self.update_upper(k, t_ns, pos, vel)
        return self.update_lower(k, t_ns, pos, vel)
