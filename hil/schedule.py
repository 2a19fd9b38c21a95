"""The tick schedule, declared once: what happens in one lower-loop tick, in which order, at which instant.

Every runner uses it: `hil simulate` (direct calls on a virtual clock), the lockstep bus run (frames,
virtual time carried in TIME frames) and the real-time bus run (frames, CLOCK_MONOTONIC). They differ
only in where time comes from (a `hil.runtime.clock` ticker, virtual or monotonic) and in how values
travel (calls or frames).

Per lower-loop tick k (phase order, as ros2_control's read -> update -> write):

  SAMPLE    at t_k = sample_instant(k): the plant integrates to t_k (applying, in `next_sync`
            actuation, the command it holds for this SYNC), reads its encoders  -> PlantCore.on_sync
  COMPUTE   the firmware converts the counts, runs the upper loop on the ticks the loops share (k % ratio
            == 0), then the lower loop, quantizes the torque                      -> FirmwareCore.step
  RELEASE   the command leaves the firmware at release_instant(k) = t_k + computation_delay(k)
  ACTUATE   the plant applies it: on receipt (at the release instant / frame arrival) or held until the
            next SYNC (`next_sync`, CiA 402 synchronous mode)                     -> PlantCore.on_command

Named timing points (identity today; the timing models of `hil.timing` plug in here and nowhere else):
  sample_instant(k)               SYNC instant of tick k (sampling jitter)
  computation_delay(loop, k)      modelled compute time of the upper / lower loop at tick k
  release_instant(k, t_sample)    when the RPDOs leave the firmware
  overrun(k, ready_ns)            what happens to a command not ready by the next tick (skip / late / hold)
  delivery_instant(t_send, msg)   when a frame sent at t_send reaches the other nodes (wire timing)

`LockstepFrames` is the one place that turns a tick into bus frames; the firmware node sends its frames
and the trace of `hil simulate` synthesizes the whole sequence from it.
"""

from __future__ import annotations

import enum
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from .config import RunConfig


class Phase(enum.IntEnum):
    SAMPLE = 0
    COMPUTE = 1
    RELEASE = 2
    ACTUATE = 3


PHASES = tuple(Phase)

SYNC_COUNTER_MODULO = 256  # the SYNC counter is one byte (CiA 301 counter range is 1..240; ours counts k mod 256)


class Overrun(enum.Enum):
    """What the schedule does with a command that is not ready by the next tick."""

    APPLY = "apply"  # on time (or `late`: applied when ready)
    SKIP = "skip"  # dropped; the drive holds the old torque


@dataclass(frozen=True)
class Schedule:
    period_ns: int  # lower-loop period T
    upper_ratio: int  # upper-loop period / T
    n_ticks: int
    duration_ns: int
    computation_delay_ns: int  # modelled sample -> command delay (firmware.computation_delay_s)
    actuation: str  # "on_receipt" | "next_sync"

    @classmethod
    def of(cls, cfg: RunConfig) -> Schedule:
        return cls(cfg.lower_period_ns, cfg.upper_ratio, cfg.ticks, cfg.duration_ns, cfg.computation_delay_ns,
                   cfg.bus.actuation)  # fmt: skip

    # --- named timing points ----------------------------------------------------------------------------

    def sample_instant(self, k: int) -> int:
        return k * self.period_ns

    def computation_delay(self, loop: str, k: int) -> int:  # noqa: ARG002
        """Modelled compute time of `loop` ("upper" | "lower") at tick k; the configured delay covers both."""
        return self.computation_delay_ns if loop == "lower" else 0

    def release_instant(self, k: int, t_sample: int) -> int:
        return t_sample + self.computation_delay("upper", k) + self.computation_delay("lower", k)

    def overrun(self, k: int, ready_ns: int) -> Overrun:
        """A command ready at ready_ns for tick k: applied, or skipped if it is not ready by tick k + 1."""
        return Overrun.APPLY if ready_ns < self.sample_instant(k + 1) else Overrun.SKIP

    def delivery_instant(self, t_send: int, msg: Any) -> int:  # noqa: ARG002
        return t_send

    # --- structure ---------------------------------------------------------------------------------------

    def runs_upper(self, k: int) -> bool:
        return k % self.upper_ratio == 0

    @staticmethod
    def sync_counter(k: int) -> int:
        return k % SYNC_COUNTER_MODULO

    @property
    def at_next_sync(self) -> bool:
        return self.actuation == "next_sync"


class LockstepFrames:
    """The frames of one lockstep tick, in bus order: the firmware's TIME(t_k) + SYNC, the drives' TPDOs,
    the firmware's TIME(release) + RPDOs. TIME frames carry the virtual time the plant acts at."""

    def __init__(self, schedule: Schedule, layout) -> None:
        self.schedule = schedule
        self.layout = layout

    def sync(self, k: int) -> tuple[int, list]:
        s, lo = self.schedule, self.layout
        t = s.sample_instant(k)
        return t, [lo.encode_time(t), lo.encode_sync(s.sync_counter(k))]

    def feedback(self, k: int, pos: Sequence[int], vel: Sequence[int]) -> tuple[int, list]:
        return self.schedule.sample_instant(k), self.layout.encode_feedback(pos, vel)

    def release(self, k: int, cmd: Sequence[int]) -> tuple[int, list]:
        s, lo = self.schedule, self.layout
        t = s.release_instant(k, s.sample_instant(k))
        return t, [lo.encode_time(t), *lo.encode_command(cmd)]

    def tick(self, k: int, pos: Sequence[int], vel: Sequence[int], cmd: Sequence[int]) -> Iterator[tuple[Phase, int, Any]]:
        """(phase, log time, frame) of the whole tick, in bus order (the trace of `hil simulate`)."""
        for phase, (t, msgs) in ((Phase.SAMPLE, self.sync(k)), (Phase.SAMPLE, self.feedback(k, pos, vel)),
                                 (Phase.RELEASE, self.release(k, cmd))):  # fmt: skip
            for m in msgs:
                yield phase, t, m
