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

Named timing points (the seeded `hil.timing.TimingModel` of `cfg.timing` answers them; identity when
the config has no `timing:` section):
  sample_instant(k)               SYNC instant of tick k on the firmware's clock (sampling jitter, drift)
  drive_sample_instant(k)         when the plant's drives sample for SYNC k (their own clocks)
  computation_delay(loop, k)      modelled compute time of the upper / lower loop at tick k
  release_instant(k, t_sample)    when the RPDOs leave the firmware (nominal, real-time runner)
  decide(loop, ready, next_tick)  a command not ready by the next tick: late / skip / abort_hold
  wire                            CanBusModel (frame durations, arbitration, queues) or the ideal bus;
                                  frame loss per CAN ID on either

`Timeline` runs these in virtual time as one discrete-event simulation of the tick: SYNC on the wire,
the drives sample, TPDOs delivered, the computation (on a processor that may still be busy), the
overrun decision, RPDOs delivered, the torque applied (on receipt or at the next SYNC). It calls back
into the runner at the plant's two instants (sample, command) and at the firmware's computation, in one
total order that depends only on the config and the seed: `hil simulate` (direct calls) and the
lockstep firmware (frames; the TIME frames carry the modelled instants the plant acts at) make the
same calls and give bit-identical results. With the identity model it makes exactly the calls of the
plain tick above.

`LockstepFrames` is the one place that turns a tick into bus frames; the firmware node sends its frames
and the trace of `hil simulate` synthesizes the whole sequence from it.
"""

from __future__ import annotations

import enum
import heapq
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .config import RunConfig
from .timing import TimingModel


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
    model: TimingModel | None = field(default=None, compare=False, repr=False)  # None: identity
    bitrate: int = 1_000_000
    data_bitrate: int | None = None

    @classmethod
    def of(cls, cfg: RunConfig, seed: int | None = None) -> Schedule:
        """The schedule of `cfg` with its timing model (`cfg.timing`, seed `timing.seed` unless given)."""
        model = TimingModel.build(cfg.timing, period_ns=cfg.lower_period_ns, upper_ratio=cfg.upper_ratio,
                                  n_ticks=cfg.ticks, n_joints=cfg.n, scheme=cfg.scheme, seed=seed,
                                  computation_delay_ns=cfg.computation_delay_ns)  # fmt: skip
        return cls(cfg.lower_period_ns, cfg.upper_ratio, cfg.ticks, cfg.duration_ns, cfg.computation_delay_ns,
                   cfg.bus.actuation, None if model.is_identity else model, cfg.bus.bitrate, cfg.bus.data_bitrate)  # fmt: skip

    # --- named timing points ----------------------------------------------------------------------------

    def sample_instant(self, k: int) -> int:
        return k * self.period_ns if self.model is None else self.model.sample_instant(k)

    def drive_sample_instant(self, k: int) -> int:
        return self.sample_instant(k) if self.model is None else self.model.drive_sample_instant("plant", k)

    def computation_delay(self, loop: str, k: int) -> int:
        """Modelled compute time of `loop` ("upper" | "lower") at tick k (the upper loop only on its ticks)."""
        if self.model is None:
            return self.computation_delay_ns if loop == "lower" else 0
        if loop == "upper" and not (self.upper_ratio > 1 and self.runs_upper(k)):
            return 0
        return self.model.computation_delay(loop, k)

    def release_instant(self, k: int, t_sample: int) -> int:
        return t_sample + self.computation_delay("upper", k) + self.computation_delay("lower", k)

    @property
    def is_identity(self) -> bool:
        return self.model is None

    @property
    def release_delay_ns(self) -> int | None:
        """release_instant(k, t) - t where it is the same on every tick (the identity model), else None."""
        return self.computation_delay_ns if self.model is None else None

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

    def columns(self, ks: Sequence[int], pos: Any, vel: Any, cmd: Any) -> list[tuple[Phase, list[int], Any, Any]]:
        """`tick` of every tick of `ks` at once (pos, vel, cmd: (ticks, joints) counts), frame slot by frame
        slot in the same bus order: [(phase, log time per tick, FrameSpec, raw values (ticks, fields))], to
        be packed with `FrameSpec.packer.pack_many` (what a simulated run's trace does instead of making
        every frame a can.Message; tests check both give the same frames)."""
        import numpy as np  # noqa: PLC0415

        s, lo = self.schedule, self.layout
        t_sample = [s.sample_instant(k) for k in ks]
        t_release = [s.release_instant(k, t) for k, t in zip(ks, t_sample, strict=True)]

        def one(values: list[int]) -> Any:
            return np.array(values, dtype=np.int64).reshape(-1, 1)

        return [(Phase.SAMPLE, t_sample, lo.time_frame, one(t_sample)),
                (Phase.SAMPLE, t_sample, lo.sync_frame, one([s.sync_counter(k) for k in ks])),
                *((Phase.SAMPLE, t_sample, spec, raw) for spec, raw in lo.feedback_columns(pos, vel)),
                (Phase.RELEASE, t_release, lo.time_frame, one(t_release)),
                *((Phase.RELEASE, t_release, spec, raw) for spec, raw in lo.command_columns(cmd))]  # fmt: skip


# --- the tick in virtual time, with the timing models ------------------------------------------------------

#: what became of a tick's command (TickRecords.action)
APPLIED, DROPPED, ABORTED, MISSED, LOST, PENDING = "applied", "dropped", "aborted", "missed_feedback", "command_lost", "pending"
AFTER_END = "after_end"  # the command would have taken effect after the run's end

RECORD_FIELDS = ("k", "sync_ns", "sync_wire_ns", "sample_ns", "tpdo_ns", "start_ns", "ready_ns", "rpdo_ns", "applied_ns",
                 "overrun")  # fmt: skip


@dataclass
class TickRecords:
    """Per lower-loop tick, the modelled instants (global virtual ns; -1: did not happen)."""

    k: list[int] = field(default_factory=list)
    sync_ns: list[int] = field(default_factory=list)  # the firmware's SYNC instant t_k (queued for the wire)
    sync_wire_ns: list[int] = field(default_factory=list)  # SYNC delivered (end of frame); -1 lost
    sample_ns: list[int] = field(default_factory=list)  # the drives sample (their clocks)
    tpdo_ns: list[int] = field(default_factory=list)  # the last TPDO delivered; -1: the set is incomplete
    start_ns: list[int] = field(default_factory=list)  # computation started (inputs there, processor free)
    ready_ns: list[int] = field(default_factory=list)  # computation done (the command ready)
    rpdo_ns: list[int] = field(default_factory=list)  # the last RPDO delivered; -1 none / lost
    applied_ns: list[int] = field(default_factory=list)  # the torque took effect; -1 never
    overrun: list[int] = field(default_factory=list)  # 1: the lower-loop computation overran its period
    action: list[str] = field(default_factory=list)
    pos: dict[int, list[int]] = field(default_factory=dict)  # tick -> the encoder counts sampled (the TPDOs)
    vel: dict[int, list[int]] = field(default_factory=dict)

    def new(self, k: int, t: int) -> int:
        self.k.append(k)
        self.sync_ns.append(t)
        for name in RECORD_FIELDS[2:-1]:
            getattr(self, name).append(-1)
        self.overrun.append(0)
        self.action.append(PENDING)
        return len(self.k) - 1

    def arrays(self) -> dict[str, np.ndarray]:
        out = {name: np.asarray(getattr(self, name), dtype=np.int64) for name in RECORD_FIELDS}
        out["action"] = np.asarray(self.action, dtype=str)
        n = len(next(iter(self.pos.values()))) if self.pos else 0
        for name in ("pos", "vel"):
            a = np.zeros((len(self.k), n), dtype=np.int64)  # ticks not sampled (after the end): zeros
            for k, v in getattr(self, name).items():
                a[k] = v
            out[name] = a
        return out


class _IdealWire:
    """No wire time: every frame is delivered when it is queued (frame loss still applies)."""

    def __init__(self, loss) -> None:
        self.loss = loss
        self.sent: dict[int, tuple[int, int]] = {}

    def send(self, t: int, msg) -> bool:
        """True if delivered."""
        lost = self.loss.decide(msg.arbitration_id)[1] if self.loss is not None else False
        a, b = self.sent.get(msg.arbitration_id, (0, 0))
        self.sent[msg.arbitration_id] = (a + 1, b + lost)
        return not lost


SampleFn = Callable[[int, int], tuple[Sequence[int], Sequence[int]]]
StepFn = Callable[[int, int, Sequence[int], Sequence[int]], Sequence[int]]
ApplyFn = Callable[[int, int, Sequence[int]], None]


class Timeline:
    """The tick schedule with the timing models, as one discrete-event simulation in virtual time.

    `run(sample, step, command)` calls, in one total order fixed by the config and the seed:
      sample(k, t)          the plant's drives sample for SYNC k at global instant t -> (pos, vel)
      step(k, t_k, pos, vel) the firmware computes tick k (t_k: its SYNC instant) -> torque counts
      command(k, t, counts)  a complete RPDO set reaches the plant at t (PlantCore.on_command)
    Plant calls are non-decreasing in t. The model (per tick k):
      SYNC queued at t_k = sample_instant(k); on the wire (timing.wire) it is delivered at d_k (end of
      frame; the SYNC producer has its own transmit buffer, and 0x080 wins every arbitration), else d_k = t_k.
      The drives sample at s_k = drive_sample_instant(k) + (d_k - t_k) and queue their TPDOs at max(s_k, d_k)
      (a lost SYNC: they sample, but send nothing). The feedback set is complete at f_k (last TPDO
      delivered); incomplete by t_(k+1) (a TPDO lost or still on the wire): missed feedback, no
      computation. The computation starts at max(f_k, processor free), is ready at r_k = start + upper
      delay (upper ticks) + lower delay; `timing.overrun` decides: late (apply at r_k), skip (the step
      runs, its command is dropped), abort_hold (the step does not run; the processor is free at t_(k+1)).
      The RPDOs are queued at r_k; the set delivered at a_k (a lost RPDO: the command never takes effect).
    Events after `end_ns` (the run's duration) do not happen."""

    def __init__(self, schedule: Schedule, layout, *, end_ns: int | None = None) -> None:
        from .timing.canbus import CanBusModel, LossModel

        self.s = schedule
        self.layout = layout
        self.end_ns = schedule.duration_ns if end_ns is None else end_ns
        m = schedule.model
        self.model = m if m is not None else TimingModel.none(
            period_ns=schedule.period_ns, upper_ratio=schedule.upper_ratio, n_ticks=schedule.n_ticks,
            computation_delay_ns=schedule.computation_delay_ns)  # fmt: skip
        spec = self.model.spec
        loss = None
        if spec.frame_loss or spec.frame_loss_default is not None:
            loss = LossModel({i: _loss_rule(r) for i, r in spec.frame_loss.items()}, seed=self.model.seed,
                             default=_loss_rule(spec.frame_loss_default) if spec.frame_loss_default else None)  # fmt: skip
        self.wire = spec.wire is not None
        self.bus = CanBusModel(schedule.bitrate, schedule.data_bitrate, queue=spec.wire, loss=loss) if self.wire else None
        self.ideal = None if self.wire else _IdealWire(loss)
        self.records = TickRecords()
        self.missed_feedback = 0
        self.commands_lost = 0
        self.stale_feedback = 0  # TPDOs delivered after their tick's deadline
        self.n_fb = len(layout.feedback_frames)
        self.n_cmd = len(layout.command_frames)
        self._sync_eof_ns: dict[bytes, int] = {}  # SYNC data -> its frame's SOF..EOF duration

    def run(self, sample: SampleFn, step: StepFn, command: ApplyFn) -> TickRecords:
        s, m, R = self.s, self.model, self.records
        heap: list[tuple[int, int, str, Any]] = []
        seq = 0

        def push(t: int, kind: str, data: Any) -> None:
            nonlocal seq
            heapq.heappush(heap, (t, seq, kind, data))
            seq += 1

        n, at_sync, end = s.n_ticks, s.at_next_sync, self.end_ns
        tags: dict[int, tuple[str, int]] = {}  # id(queued snapshot) -> (frame kind, tick), wire only
        fb_got: dict[int, int] = {}  # tick -> TPDOs delivered so far
        fb_vals: dict[int, tuple[list[int], list[int]]] = {}
        fb_closed: set[int] = set()  # ticks whose feedback deadline t_(k+1) has passed
        cmd_got: dict[int, int] = {}
        cmd_vals: dict[int, list[int]] = {}
        held: list[int] = []  # next_sync: ticks whose command the plant holds for its next sample
        busy = 0  # the firmware's processor is free from here on

        def queue(t: int, node: Any, msg: Any, kind: str, k: int) -> None:
            if self.wire:
                self.bus.submit(t, node, msg)
                tags[id(self.bus.last_submitted)] = (kind, k)
            elif self.ideal.send(t, msg):
                deliver(t, kind, k)
            else:
                lost(kind, k)

        def lost(kind: str, k: int) -> None:
            if kind == "sync":
                R.sync_wire_ns[k] = -1
            elif kind == "cmd" and R.action[k] == PENDING:
                cmd_vals.pop(k, None)
                self.commands_lost += 1
                R.action[k] = LOST

        def deliver(t: int, kind: str, k: int) -> None:
            if kind == "sync":
                if t != R.sync_wire_ns[k]:
                    raise AssertionError(f"tick {k}: SYNC delivered at {t}, predicted {R.sync_wire_ns[k]}")
            elif kind == "fb":
                if k in fb_closed:
                    self.stale_feedback += 1
                    return
                fb_got[k] = fb_got.get(k, 0) + 1
                if fb_got[k] == self.n_fb:
                    R.tpdo_ns[k] = t
                    compute(k, t)
            elif R.action[k] == PENDING:  # cmd
                cmd_got[k] = cmd_got.get(k, 0) + 1
                if cmd_got[k] == self.n_cmd:
                    R.rpdo_ns[k] = t
                    counts = cmd_vals.pop(k)
                    if t > end:
                        return
                    command(k, t, counts)
                    if at_sync:
                        held.append(k)
                    else:
                        R.applied_ns[k], R.action[k] = t, APPLIED

        def sync_event(k: int) -> None:
            t = s.sample_instant(k)
            R.new(k, t)
            msg = self.layout.encode_sync(s.sync_counter(k))
            if self.wire:
                # SYNC (0x080) wins the next arbitration: it starts when the bus is free
                self.bus.run_until(t)  # decides what started before t (no delivery is due yet)
                eof = self._sync_eof_ns.get(bytes(msg.data))
                if eof is None:  # the counter's bits (stuffing) set the frame's length
                    from .timing.canbus import frame_times_ns

                    eof = self._sync_eof_ns[bytes(msg.data)] = frame_times_ns(msg, self.bus.bitrate, self.bus.data_bitrate)[0]
                d = max(t, self.bus.free_ns) + eof
                R.sync_wire_ns[k] = d
                queue(t, "sync", msg, "sync", k)
                t_sample = s.drive_sample_instant(k) + (d - t)
                if t_sample < t:
                    from .errors import ConfigError

                    raise ConfigError(f"{m.spec.where('clocks.plant')}: with timing.wire the drive's clock may lead the "
                                      f"firmware's by at most the SYNC frame's duration ({eof} ns); at tick "
                                      f"{k} its sample would precede the SYNC's queuing")  # fmt: skip
            else:
                d = t
                R.sync_wire_ns[k] = t
                queue(t, "sync", msg, "sync", k)
                t_sample = max(0, s.drive_sample_instant(k))  # a drive ahead samples tick 0 at the start
            push(t_sample, "sample", (k, d))
            push(s.sample_instant(k + 1), "deadline", k)
            if k + 1 < n:
                t1 = s.sample_instant(k + 1)
                push(t1 if self.wire else min(t1, s.drive_sample_instant(k + 1)), "sync", k + 1)

        def sample_event(k: int, t: int, d: int) -> None:
            R.sample_ns[k] = t
            if t > end:
                return
            for j in held:
                R.applied_ns[j], R.action[j] = t, APPLIED
            held.clear()
            pos, vel = sample(k, t)
            fb_vals[k] = R.pos[k], R.vel[k] = (list(pos), list(vel))
            push(max(t, d), "tpdo", k)  # a drive answers once it has the SYNC

        def compute(k: int, t: int) -> None:
            nonlocal busy
            start = max(t, busy)
            R.start_ns[k] = start
            ready = start
            if s.upper_ratio > 1 and s.runs_upper(k):
                ready += s.computation_delay("upper", k)
                m.decide("upper", ready, s.sample_instant(k + s.upper_ratio))
            ready += s.computation_delay("lower", k)
            R.ready_ns[k] = ready
            dec = m.decide("lower", ready, s.sample_instant(k + 1))
            R.overrun[k] = int(dec.overrun)
            busy = dec.busy_until_ns
            pos, vel = fb_vals.pop(k)
            if dec.action == "abort":
                R.action[k] = ABORTED
                return
            cmd = list(step(k, s.sample_instant(k), pos, vel))
            if dec.action == "drop":
                R.action[k] = DROPPED
                return
            push(ready, "rpdo", (k, cmd))

        if n > 0:
            push(0 if self.wire else min(0, s.drive_sample_instant(0)), "sync", 0)
        while True:
            t_del = self.bus.next_delivery_ns() if self.wire else None
            if t_del is not None and (not heap or t_del <= heap[0][0]):
                for dl in self.bus.run_until(t_del):
                    kind, k = tags.pop(id(dl.msg))
                    deliver(dl.delivery_ns, kind, k)
                while self.bus.lost_log:
                    tx = self.bus.lost_log.pop(0)
                    lost(*tags.pop(id(tx.msg)))
                continue
            if not heap:
                break
            t, _seq, kind, data = heapq.heappop(heap)
            if kind == "sync":
                sync_event(data)
            elif kind == "sample":
                sample_event(data[0], t, data[1])
            elif kind == "tpdo":
                if R.sync_wire_ns[data] >= 0 and t <= end:  # a lost SYNC: the drives do not answer
                    pos, vel = fb_vals[data]
                    for msg in self.layout.encode_feedback(pos, vel):
                        queue(t, ("drive", msg.arbitration_id & 0x7F), msg, "fb", data)
            elif kind == "rpdo":
                k, cmd = data
                if t > end:
                    continue
                cmd_vals[k] = cmd
                for msg in self.layout.encode_command(cmd):
                    queue(t, "firmware", msg, "cmd", k)
            elif kind == "deadline":
                fb_closed.add(data)
                if R.tpdo_ns[data] < 0:
                    self.missed_feedback += 1
                    R.action[data] = MISSED
                    fb_vals.pop(data, None)
        R.action[:] = [AFTER_END if a == PENDING else a for a in R.action]
        return R

    # --- summaries

    def summary(self) -> dict[str, Any]:
        """The `timing` section of a virtual-time run (the keys bus runs use) and the model's facts."""
        m = self.model
        low, up = m.counters["lower"], m.counters["upper"]
        out: dict[str, Any] = {
            "lower": {"overruns": int(low.overruns), "missed_feedback": int(self.missed_feedback),
                      "stale_feedback_discarded": int(self.stale_feedback), "dropped": int(low.dropped),
                      "aborted": int(low.aborted), "applied_late": int(low.applied_late),
                      "commands_lost": int(self.commands_lost)},
        }
        if self.s.upper_ratio > 1:
            out["upper"] = {"overruns": int(up.overruns)}
        R = self.records
        lat = [a - t for a, t in zip(R.applied_ns, R.sync_ns) if a >= 0]
        out["sensor_to_actuation_ns"] = _stats(lat)
        out["time_base"] = "virtual"
        return out

    def facts(self) -> dict[str, Any]:
        """summary["timing_model"]: every parameter and the seed, the counters, the wire facts; and the
        `timing` section of the run under "timing"."""
        return {**self.model.to_dict(), **self.wire_facts(), "timing": self.summary()}

    def wire_facts(self) -> dict[str, Any]:
        counts = self.bus.frame_counts() if self.wire else self.ideal.sent
        out: dict[str, Any] = {"wire": self.bus.describe() if self.wire else None,
                               "frames_per_id": {f"0x{i:03X}": {"sent": a, "lost": b} for i, (a, b) in sorted(counts.items())}}
        if self.wire:
            end = min(self.bus.now_ns, self.end_ns)
            out["bus_load"] = self.bus.busy_fraction(0, end) if end > 0 else 0.0
        return out


def _stats(values: list[int]) -> dict[str, Any]:
    if not values:
        return {"count": 0, "min": None, "mean": None, "max": None}
    return {"count": len(values), "min": int(min(values)), "mean": float(np.mean(values)), "max": int(max(values))}


def _loss_rule(r):
    """hil.timing.spec loss model -> hil.timing.canbus loss rule."""
    from .timing import BernoulliLoss, GilbertElliottLoss
    from .timing.canbus import GilbertElliott
    from .timing.canbus import Schedule as LossSchedule

    if isinstance(r, BernoulliLoss):
        return r.probability
    if isinstance(r, GilbertElliottLoss):
        return GilbertElliott(r.p_enter, r.p_exit, r.loss_good, r.loss_bad)
    return LossSchedule(r.indices)
