"""Seeded timing models: what the schedule asks at its named timing points (see hil/timing/__init__.py).

Everything is pure and deterministic given (spec, run parameters, seed): integer ns, and every
random draw comes from a numpy Generator seeded by `seeded_generator(seed, model, stream, block)`,
a SeedSequence whose spawn key hashes the model's name. The draws of tick k of a model live in
block k // BLOCK, so they depend neither on the other models, nor on the order or number of
queries, nor on the run length.
"""

from __future__ import annotations

import hashlib
import math
import operator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ConfigError
from . import opcount
from .spec import (
    LOOPS,
    ClockSpec,
    DelayModel,
    Empirical,
    Fixed,
    JitterModel,
    NoJitter,
    NormalDelay,
    NormalJitter,
    OpCountDelay,
    TimingSpec,
    Uniform,
)

BLOCK = 1024  # draws per generator block
_GIGA = 1_000_000_000


def _name_words(name: str) -> tuple[int, ...]:
    d = hashlib.blake2b(name.encode(), digest_size=8).digest()
    return int.from_bytes(d[:4], "little"), int.from_bytes(d[4:], "little")


def seeded_generator(seed: int, model: str, stream: str = "draws", block: int = 0) -> np.random.Generator:
    """The Generator of one block of one stream of one model: independent of every other
    (model, stream, block) for the same seed. Any new seeded model should draw from here."""
    if seed < 0 or block < 0:
        raise ValueError("seed and block must be >= 0")
    ss = np.random.SeedSequence(entropy=seed, spawn_key=(*_name_words(model), *_name_words(stream), block))
    return np.random.Generator(np.random.PCG64(ss))


def _draw(dist, gen: np.random.Generator | None, size: int) -> np.ndarray:
    """`size` int64 values of `dist` (gen: the block's generator; None for the deterministic ones)."""
    if isinstance(dist, NoJitter):
        return np.zeros(size, dtype=np.int64)
    if isinstance(dist, Fixed):
        return np.full(size, dist.delay_ns, dtype=np.int64)
    if isinstance(dist, Uniform):
        return gen.integers(dist.low_ns, dist.high_ns, size=size, endpoint=True, dtype=np.int64)
    if isinstance(dist, NormalJitter):
        x = np.rint(gen.normal(0.0, float(dist.std_ns), size=size))
        return np.clip(x, -dist.clip_ns, dist.clip_ns).astype(np.int64)
    if isinstance(dist, NormalDelay):
        x = np.rint(gen.normal(float(dist.mean_ns), float(dist.std_ns), size=size))
        hi = dist.max_ns if dist.max_ns is not None else np.inf
        return np.clip(x, 0, hi).astype(np.int64)
    if isinstance(dist, Empirical) and dist.mode == "resample":
        a = dist.array()
        return a[gen.integers(0, a.size, size=size)]
    raise TypeError(f"not a distribution: {dist!r}")  # pragma: no cover


class _Stream:
    """Lazily drawn, cached values v[i] of one model (i >= 0), block by block."""

    def __init__(self, dist, seed: int, name: str):
        self.dist = dist
        self.seed = seed
        self.name = name
        self._blocks: dict[int, np.ndarray] = {}
        self._sequence = dist.array() if isinstance(dist, Empirical) and dist.mode == "sequence" else None
        self.random = isinstance(dist, Uniform | NormalJitter | NormalDelay) or (
            isinstance(dist, Empirical) and dist.mode == "resample"
        )

    def block(self, b: int) -> np.ndarray:
        a = self._blocks.get(b)
        if a is None:
            gen = seeded_generator(self.seed, self.name, "draws", b) if self.random else None
            if self._sequence is not None:
                a = self._sequence[b * BLOCK : (b + 1) * BLOCK]
            else:
                a = _draw(self.dist, gen, BLOCK)
            self._blocks[b] = a
        return a

    def __getitem__(self, i: int) -> int:
        if i < 0:
            raise IndexError(f"{self.name}: index {i} < 0")
        a = self.block(i // BLOCK)
        j = i % BLOCK
        if j >= a.size:
            raise IndexError(f"{self.name}: the empirical sequence has no value {i} "
                             f"(it has {len(self.dist.samples_ns)})")
        return int(a[j])

    def values(self, start: int, stop: int) -> np.ndarray:
        if start >= stop:
            return np.zeros(0, dtype=np.int64)
        parts = []
        for b in range(start // BLOCK, (stop - 1) // BLOCK + 1):
            a = self.block(b)
            lo = max(start - b * BLOCK, 0)
            hi = min(stop - b * BLOCK, BLOCK)
            if hi > a.size:
                raise IndexError(f"{self.name}: the empirical sequence has no value {b * BLOCK + a.size}")
            parts.append(a[lo:hi])
        return np.concatenate(parts)


# ---------------------------------------------------------------------------------------------
# clocks


@dataclass(frozen=True)
class NodeClock:
    """local = offset + floor(t (1e9 + drift_ppb) / 1e9), t and local in integer ns.

    `to_global(L)` is the first global ns at which the local clock reads >= L. Exact round trips:
    to_global(to_local(t)) == t when the clock runs fast or exact (drift >= 0; every global ns
    has its own local reading), to_local(to_global(L)) == L when it runs slow or exact (drift <= 0;
    every local ns is read at some global ns); otherwise they are within 1 ns and both maps are
    non-decreasing."""

    offset_ns: int = 0
    drift_ppb: int = 0

    @property
    def is_identity(self) -> bool:
        return self.offset_ns == 0 and self.drift_ppb == 0

    def to_local(self, t_global: int) -> int:
        return self.offset_ns + (int(t_global) * (_GIGA + self.drift_ppb)) // _GIGA

    def to_global(self, t_local: int) -> int:
        num = (int(t_local) - self.offset_ns) * _GIGA
        return -((-num) // (_GIGA + self.drift_ppb))  # ceil


IDENTITY_CLOCK = NodeClock()


# ---------------------------------------------------------------------------------------------
# overruns


@dataclass(frozen=True)
class Decision:
    """What to do with the command of one computation.

    overrun: the command was not ready by the next tick of its loop (ready_ns > next_tick_ns).
    action: "apply" (apply_at_ns = ready_ns), "drop" (skip: the computation ran to its end, its
    command is discarded, the old torque is held) or "abort" (abort_hold: the computation is
    stopped at the next tick, the old torque is held).
    apply_at_ns: when the command takes effect (None: never; hold the previous torque).
    busy_until_ns: when the loop's processor is free for its next computation (ready_ns, or the
    next tick for an aborted one)."""

    overrun: bool
    action: str
    apply_at_ns: int | None
    busy_until_ns: int


@dataclass(frozen=True)
class OverrunPolicy:
    kind: str = "late"  # skip | late | abort_hold

    def __post_init__(self):
        if self.kind not in ("skip", "late", "abort_hold"):
            raise ValueError(f"overrun policy must be skip, late or abort_hold, got {self.kind!r}")

    def decide(self, ready_ns: int, next_tick_ns: int) -> Decision:
        """A command ready at `ready_ns` for a loop whose next tick is `next_tick_ns` (ready at the
        next tick itself is in time: the state sampled then does not depend on it)."""
        if ready_ns <= next_tick_ns:
            return Decision(False, "apply", ready_ns, ready_ns)
        if self.kind == "late":
            return Decision(True, "apply", ready_ns, ready_ns)
        if self.kind == "skip":
            return Decision(True, "drop", None, ready_ns)
        return Decision(True, "abort", None, next_tick_ns)


@dataclass
class OverrunCounter:
    decisions: int = 0
    overruns: int = 0
    applied_late: int = 0
    dropped: int = 0
    aborted: int = 0

    def record(self, d: Decision) -> Decision:
        self.decisions += 1
        if d.overrun:
            self.overruns += 1
            if d.action == "apply":
                self.applied_late += 1
            elif d.action == "drop":
                self.dropped += 1
            else:
                self.aborted += 1
        return d

    def to_dict(self) -> dict[str, int]:
        return {"decisions": self.decisions, "overruns": self.overruns, "applied_late": self.applied_late,
                "dropped": self.dropped, "aborted": self.aborted}


# ---------------------------------------------------------------------------------------------
# the model


def jitter_from_instants(instants_ns, period_ns: int) -> np.ndarray:
    """Per-tick jitter j_k = (t_k - t_0) - k T of recorded SYNC instants (1-D, integer ns,
    strictly increasing), for `Empirical.from_array(..., mode="sequence")`; j_0 = 0."""
    a = np.asarray(instants_ns)
    if a.ndim != 1 or a.size == 0 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"expected a non-empty 1-D integer array of ns, got {a.dtype} {a.shape}")
    a = a.astype(np.int64)
    if a.size > 1 and not np.all(np.diff(a) > 0):
        raise ValueError("the SYNC instants are not strictly increasing")
    return (a - a[0]) - np.arange(a.size, dtype=np.int64) * int(period_ns)


def _ceil_div(a: int, b: int) -> int:
    return -((-a) // b)


@dataclass
class TimingModel:
    spec: TimingSpec
    period_ns: int
    upper_ratio: int
    n_ticks: int
    n_joints: int
    scheme: str
    seed: int
    delays: dict[str, DelayModel]
    opcounts: dict[str, opcount.OpCount] = field(default_factory=dict)
    counters: dict[str, OverrunCounter] = field(default_factory=lambda: {lp: OverrunCounter() for lp in LOOPS})
    nominal_delay_ns: int = 0

    def __post_init__(self):
        self._jitter = _Stream(self.spec.sync_jitter, self.seed, "sync_jitter")
        self._delay_streams = {
            loop: _Stream(d, self.seed, f"computation.{loop}")
            for loop, d in self.delays.items()
            if not isinstance(d, OpCountDelay)
        }
        self._policies = {loop: OverrunPolicy(self.spec.overrun.get(loop, "late")) for loop in LOOPS}

    # ----- construction

    @classmethod
    def none(cls, *, period_ns: int, upper_ratio: int = 1, n_ticks: int = 0, n_joints: int = 1,
             scheme: str = "", computation_delay_ns: int = 0) -> TimingModel:
        """The identity model (the default when `timing:` is absent): SYNC at k T, identity clocks,
        the nominal computation delay (firmware.computation_delay_s) in the lower loop, 0 in the
        upper one, no loss."""
        return cls.build(TimingSpec(), period_ns=period_ns, upper_ratio=upper_ratio, n_ticks=n_ticks,
                         n_joints=n_joints, scheme=scheme, seed=0, computation_delay_ns=computation_delay_ns)

    @classmethod
    def build(cls, spec: TimingSpec, *, period_ns: int, upper_ratio: int, n_ticks: int, n_joints: int,
              scheme: str, seed: int | None = None, computation_delay_ns: int = 0) -> TimingModel:
        """Check `spec` against the run (ConfigError naming the key) and build the model.

        period_ns: lower-loop (or only) period T; upper_ratio: T_upper / T (1 without an upper
        loop); n_ticks: lower-loop ticks of the run (k = 0 .. n_ticks - 1); seed: None = spec.seed;
        computation_delay_ns: the nominal delay (firmware.computation_delay_s), used for the lower
        loop when timing.computation.lower is absent (giving both is an error)."""
        if period_ns <= 0 or upper_ratio < 1 or n_ticks < 0 or n_joints < 1:
            raise ValueError("period_ns > 0, upper_ratio >= 1, n_ticks >= 0, n_joints >= 1")
        seed = spec.seed if seed is None else seed
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"{spec.where('seed')}: must be an integer >= 0, got {seed!r}")
        _check_sync(spec, period_ns, n_ticks)
        _check_clocks(spec, period_ns, n_ticks)
        delays: dict[str, DelayModel] = {"upper": Fixed(0), "lower": Fixed(computation_delay_ns)}
        has_upper = scheme == "ch6_hierarchical"
        ops: dict[str, opcount.OpCount] = {}
        for loop, d in spec.computation.items():
            key = f"computation.{loop}"
            if loop == "upper" and not has_upper:
                raise ConfigError(f"{spec.where(key)}: scheme {scheme or '?'} has no upper loop")
            if loop == "lower" and computation_delay_ns:
                raise ConfigError(f"{spec.where(key)}: firmware.computation_delay_s is also set; give one of them")
            needed = n_ticks if loop == "lower" else _ceil_div(n_ticks, upper_ratio)
            if isinstance(d, Empirical) and d.mode == "sequence" and len(d.samples_ns) < needed:
                raise ConfigError(f"{spec.where(key + '.file')}: the sequence has {len(d.samples_ns)} samples, "
                                  f"the run needs {needed}")
            if isinstance(d, OpCountDelay):
                ops[loop] = _opcount(spec, key, d, scheme, loop, n_joints)
            delays[loop] = d
        return cls(spec=spec, period_ns=period_ns, upper_ratio=upper_ratio, n_ticks=n_ticks, n_joints=n_joints,
                   scheme=scheme, seed=seed, delays=delays, opcounts=ops, nominal_delay_ns=computation_delay_ns)

    # ----- schedule points

    def sample_instant(self, k: int) -> int:
        """t_k (global ns) of SYNC k: k T + floor(k T drift_ppb / 1e9) + periodic_k + j_k for k >= 1,
        and t_0 = 0 (the first SYNC is the origin of the time axis). Strictly increasing in k:
        `build` rejects any spec whose worst case could reorder two SYNCs."""
        k = operator.index(k)  # a Python int: k T drift_ppb overflows int64 beyond k T ~ 9 s at 1000 ppm
        if k < 0:
            raise IndexError(f"tick {k} < 0")
        if k == 0:
            return 0
        kt = k * self.period_ns
        return kt + (kt * self.spec.sync_drift_ppb) // _GIGA + self._periodic(k) + self._jitter[k]

    def sample_instants(self, start: int, stop: int) -> np.ndarray:
        """t_k for k in [start, stop) as an int64 array (the same values as sample_instant)."""
        return np.array([self.sample_instant(k) for k in range(start, stop)], dtype=np.int64)

    def _periodic(self, k: int) -> int:
        p = self.spec.sync_periodic
        if p is None or p.amplitude_ns == 0:
            return 0
        phase = 2.0 * math.pi * ((k * self.period_ns) % p.period_ns) / p.period_ns + p.phase_rad
        return round(p.amplitude_ns * math.sin(phase))

    def node_clock(self, node: str) -> NodeClock:
        """The clock of `node` (identity when timing.clocks does not name it)."""
        c = self.spec.clocks.get(node)
        return NodeClock(c.offset_ns, c.drift_ppb) if c is not None else IDENTITY_CLOCK

    def drive_sample_instant(self, node: str, k: int) -> int:
        """Global instant at which `node`'s drive samples for SYNC k: when its own clock reads the
        firmware's local time stamp of t_k (the TIME frame's value). Equals t_k with identity
        clocks; `build` checks it stays within T/2 of t_k and strictly increasing over the run. For
        k = 0 it is negative when the drive's clock is ahead (it samples before the first SYNC: the
        plant's initial state)."""
        return self.node_clock(node).to_global(self.node_clock("firmware").to_local(self.sample_instant(k)))

    def computation_delay(self, loop: str, k: int) -> int:
        """Sample -> command ready, in ns, of the computation of `loop` at lower-loop tick k (for
        "upper", k must be a multiple of upper_ratio; its draw index is k // upper_ratio)."""
        i = self._loop_index(loop, operator.index(k))
        d = self.delays[loop]
        if isinstance(d, OpCountDelay):
            return self.opcounts[loop].time_ns(d.time_per_mul_ns, d.time_per_add_ns)
        return self._delay_streams[loop][i]

    def release_instant(self, loop: str, k: int, start_ns: int) -> int:
        """When the command of `loop` at tick k is ready if its computation starts at start_ns
        (the inputs are there and the processor is free): start_ns + computation_delay(loop, k)."""
        return int(start_ns) + self.computation_delay(loop, k)

    def overrun_policy(self, loop: str) -> OverrunPolicy:
        return self._policies[loop]

    def decide(self, loop: str, ready_ns: int, next_tick_ns: int) -> Decision:
        """The overrun decision for a command of `loop` ready at ready_ns, counted in counters[loop]."""
        return self.counters[loop].record(self._policies[loop].decide(ready_ns, next_tick_ns))

    def _loop_index(self, loop: str, k: int) -> int:
        if loop not in LOOPS:
            raise ValueError(f"loop must be upper or lower, got {loop!r}")
        if k < 0:
            raise IndexError(f"tick {k} < 0")
        if loop == "lower":
            return k
        if k % self.upper_ratio:
            raise ValueError(f"tick {k} is not an upper-loop tick (upper_ratio {self.upper_ratio})")
        return k // self.upper_ratio

    # ----- summaries

    @property
    def frame_loss(self):
        """CAN ID -> loss model (applied by hil/timing/canbus.py)."""
        return self.spec.frame_loss

    @property
    def is_identity(self) -> bool:
        """True when every hook returns its nominal value: t_k = k T, identity clocks, the nominal
        computation delays, no frame loss (the overrun policy then never acts: nominal delay < T)."""
        s = self.spec
        if not isinstance(s.sync_jitter, NoJitter) or s.sync_drift_ppb:
            return False
        if s.sync_periodic is not None and s.sync_periodic.amplitude_ns:
            return False
        if any(c != ClockSpec() for c in s.clocks.values()) or s.frame_loss or s.frame_loss_default:
            return False
        if s.wire is not None:
            return False
        nominal = {"upper": 0, "lower": self.nominal_delay_ns}
        for loop, d in self.delays.items():
            if isinstance(d, OpCountDelay):
                if self.computation_delay(loop, 0) != nominal[loop]:
                    return False
            elif d.bounds() != (nominal[loop], nominal[loop]):
                return False
        return True

    def to_dict(self) -> dict[str, Any]:
        """The spec's parameters, the effective seed, the run parameters the model was built for,
        the Table 6.1 counts and times in use, and the overrun counters."""
        d = self.spec.to_dict()
        d["seed"] = self.seed
        d["is_identity"] = self.is_identity
        d["run"] = {"period_ns": self.period_ns, "upper_ratio": self.upper_ratio, "n_ticks": self.n_ticks,
                    "n_joints": self.n_joints, "scheme": self.scheme, "nominal_delay_ns": self.nominal_delay_ns}
        d["opcount"] = {
            loop: {"mul": c.mul, "add": c.add, "delay_ns": self.computation_delay(loop, 0)}
            for loop, c in sorted(self.opcounts.items())
        }
        d["overruns"] = {loop: c.to_dict() for loop, c in self.counters.items()}
        return d


# ---------------------------------------------------------------------------------------------
# build-time checks


def _jitter_extent(j: JitterModel) -> tuple[int, int, int]:
    """(lowest possible j_1, highest value of any j_k, largest drop j_k - j_(k+1)) over k >= 1."""
    if isinstance(j, Empirical):
        a = j.array()
        if j.mode == "resample":
            lo, hi = int(a.min()), int(a.max())
            return lo, hi, hi - lo
        a = a[1:]  # a replay: j_0 is unused (t_0 = 0), and the drops are the sequence's own
        if a.size == 0:
            return 0, 0, 0
        drop = int(np.max(a[:-1] - a[1:])) if a.size > 1 else 0
        return int(a[0]), int(a.max()), max(drop, 0)
    lo, hi = j.bounds()
    return lo, hi, hi - lo


def sync_gap_lower_bound(spec: TimingSpec, period_ns: int) -> int:
    """A lower bound of t_(k+1) - t_k over all k >= 0 and every draw (t_0 = 0 included)."""
    first_lo, _hi, drop = _jitter_extent(spec.sync_jitter)
    amp = spec.sync_periodic.amplitude_ns if spec.sync_periodic else 0
    drift = (period_ns * spec.sync_drift_ppb) // _GIGA  # floor: each step's drift term is >= this
    between = period_ns + drift - 2 * amp - drop
    first = period_ns + drift - amp + first_lo  # t_1 - t_0, t_0 = 0
    return min(between, first)


def _check_sync(spec: TimingSpec, period_ns: int, n_ticks: int) -> None:
    j = spec.sync_jitter
    if isinstance(j, Empirical) and j.mode == "sequence" and len(j.samples_ns) < n_ticks:
        raise ConfigError(f"{spec.where('sync_jitter.file')}: the sequence has {len(j.samples_ns)} samples, "
                          f"the run needs {n_ticks}")
    gap = sync_gap_lower_bound(spec, period_ns)
    if gap < 1:
        lo, hi, drop = _jitter_extent(j)
        amp = spec.sync_periodic.amplitude_ns if spec.sync_periodic else 0
        key = "sync_jitter" if drop or lo else ("sync_periodic.amplitude_s" if amp else "sync_drift_ppm")
        raise ConfigError(
            f"{spec.where(key)}: could reorder SYNCs at T = {period_ns} ns (worst case: jitter in [{lo}, {hi}] ns, "
            f"drop {drop} ns, periodic amplitude {amp} ns, drift {spec.sync_drift_ppb / 1000} ppm leave a gap "
            f"of {gap} ns); keep the jitter span + 2 x amplitude below T"
        )


def _check_clocks(spec: TimingSpec, period_ns: int, n_ticks: int) -> None:
    fw = spec.clocks.get("firmware", ClockSpec())
    fwc = NodeClock(fw.offset_ns, fw.drift_ppb)
    gap = sync_gap_lower_bound(spec, period_ns)
    lo, hi, _ = _jitter_extent(spec.sync_jitter)
    amp = spec.sync_periodic.amplitude_ns if spec.sync_periodic else 0
    end = max(n_ticks - 1, 0) * period_ns
    t_max = end + abs((end * spec.sync_drift_ppb) // _GIGA) + amp + max(hi, 0) + 1
    for node, c in spec.clocks.items():
        if node == "firmware":
            continue
        nc = NodeClock(c.offset_ns, c.drift_ppb)
        # deviation of the drive's sample instant from t_k: affine in t up to rounding, so its
        # extremes are at the ends of the run's time range
        devs = [nc.to_global(fwc.to_local(t)) - t for t in (0, t_max)]
        worst = max(abs(x) for x in devs) + 2
        if 2 * worst >= period_ns:
            raise ConfigError(
                f"{spec.where('clocks.' + node)}: the drive would sample {worst} ns away from its SYNC "
                f"within the run (offset and drift against the firmware's clock): must stay below T/2 = "
                f"{period_ns // 2} ns"
            )
        # strictly increasing: a gap G of t maps to at least ceil(floor(G r_fw) / r_node) - 1
        step = _ceil_div(((gap * (_GIGA + fw.drift_ppb)) // _GIGA) * _GIGA, _GIGA + c.drift_ppb) - 1
        if step < 1:
            raise ConfigError(f"{spec.where('clocks.' + node)}: its drive's sample instants could reorder")


def _opcount(spec: TimingSpec, key: str, d: OpCountDelay, scheme: str, loop: str, n: int) -> opcount.OpCount:
    if d.mul is not None:
        return opcount.OpCount(d.mul, d.add)
    if scheme not in opcount.TABLE_SCHEMES:
        raise ConfigError(
            f"{spec.where(key)}: Table 6.1 counts exist for {', '.join(opcount.TABLE_SCHEMES)} only, not {scheme}; "
            "give explicit mul and add"
        )
    with_p = not (scheme == "ch6_hierarchical" and loop == "upper")
    if with_p and d.p is None:
        raise ConfigError(
            f"{spec.where(key + '.p')}: missing required field: the multiplications of the weighting function "
            "(6.22) (for an integer exponent, firmware.p)"
        )
    if not with_p and d.p is not None:
        raise ConfigError(f"{spec.where(key + '.p')}: the upper-loop count of Table 6.1 has no p")
    return opcount.counts(scheme, loop, n, d.p or 0)
