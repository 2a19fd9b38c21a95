"""The `timing:` config section: typed dataclasses and one strict parser.

    timing:
      seed: 7                              # integer >= 0 (default 0); a sweep's seed overrides it
      sync_jitter:                         # j_k of t_k = k T + drift + periodic + j_k
        kind: normal                       # none | uniform | normal | empirical
        std_s: 5.0e-5
        clip_s: 2.0e-4                     # required: j_k is clamped to [-clip, +clip]
        # uniform: low_s, high_s  (j_k uniform over the whole ns in [low, high])
        # empirical: file: jitter.npy, unit: s | ns, mode: resample | sequence, column: 0
      sync_periodic: {amplitude_s: 1.0e-5, period_s: 0.1, phase_rad: 0.0}
      sync_drift_ppm: 20.0                 # the SYNC timer's rate error (whole ppb)
      clocks:                              # per node: local = offset + t (1 + drift_ppm 1e-6)
        plant: {offset_s: 2.0e-6, drift_ppm: -30.0}
      computation:                         # sample -> command ready, per loop
        lower: {kind: fixed, delay_s: 1.0e-4}
        # uniform: low_s, high_s | normal: mean_s, std_s, max_s (clamped to [0, max]) |
        # empirical: as above (samples >= 0) |
        # opcount: time_per_op_s, or time_per_mul_s and time_per_add_s; p (switching-function
        #          multiplications, required for the loops whose count has + p); mul, add (explicit
        #          counts, for schemes Table 6.1 does not cover)
        upper: {kind: opcount, time_per_mul_s: 3.0e-6, time_per_add_s: 2.0e-6}
      overrun: {upper: late, lower: skip}  # skip | late | abort_hold, or one word for both (default late)
      frame_loss:                          # per CAN ID (an integer, 0x181 in YAML, or a string "0x181")
        0x181: {probability: 0.01}
        0x182: {burst: {p_enter: 0.01, p_exit: 0.5}}     # Gilbert-Elliott; loss_good 0, loss_bad 1
        0x183: {indices: [10, 11, 12]}                   # the 0-based frame numbers of that ID
        default: {probability: 0.001}                    # every ID not listed (optional)
      wire: {queue: fifo}                  # CAN wire timing (hil.timing.canbus) at bus.bitrate /
                                           # bus.data_bitrate: true, or {queue: fifo | priority}

Every time is given in seconds and converted to integer ns once by `hil.config.seconds_to_ns`;
a value that is not whole ns is an error. Empirical files: `.npy` (a 1-D array, or 2-D with
`column`), `.csv` / `.txt` (numbers separated by commas or white space, `#` comments; `column`
picks one); `unit` says whether the numbers are seconds (`s`) or integer nanoseconds (`ns`): it is
required, never guessed. A relative path is relative to the config file's directory.

The only checks here are those that need no run parameters; `TimingModel.build` checks the rest
(e.g. that the jitter bound cannot reorder SYNCs at the configured period) with the same kind of
one-line ConfigError naming the key.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError

OVERRUN_POLICIES = ("skip", "late", "abort_hold")
LOOPS = ("upper", "lower")
MAX_DRIFT_PPM = 1000.0  # a crystal is within +-100 ppm; beyond this a config is a mistake


# ---------------------------------------------------------------------------------------------
# distributions (shared by the SYNC jitter and the computation delays)


@dataclass(frozen=True)
class NoJitter:
    kind = "none"

    def bounds(self) -> tuple[int, int]:
        return 0, 0

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind}


@dataclass(frozen=True)
class Fixed:
    delay_ns: int
    kind = "fixed"

    def bounds(self) -> tuple[int, int]:
        return self.delay_ns, self.delay_ns

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "delay_ns": self.delay_ns}


@dataclass(frozen=True)
class Uniform:
    """Uniform over the whole nanoseconds of [low_ns, high_ns] (both included)."""

    low_ns: int
    high_ns: int
    kind = "uniform"

    def bounds(self) -> tuple[int, int]:
        return self.low_ns, self.high_ns

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "low_ns": self.low_ns, "high_ns": self.high_ns}


@dataclass(frozen=True)
class NormalJitter:
    """round(N(0, std^2)) clamped to [-clip_ns, +clip_ns] (clamped, not redrawn: the tails become
    atoms at +-clip)."""

    std_ns: int
    clip_ns: int
    kind = "normal"

    def bounds(self) -> tuple[int, int]:
        return -self.clip_ns, self.clip_ns

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "std_ns": self.std_ns, "clip_ns": self.clip_ns}


@dataclass(frozen=True)
class NormalDelay:
    """round(N(mean, std^2)) clamped to [0, max_ns] (max_ns None: no upper clamp)."""

    mean_ns: int
    std_ns: int
    max_ns: int | None = None
    kind = "normal"

    def bounds(self) -> tuple[int, int | None]:
        return 0, self.max_ns

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "mean_ns": self.mean_ns, "std_ns": self.std_ns, "max_ns": self.max_ns}


@dataclass(frozen=True)
class Empirical:
    """Samples in integer ns. mode "resample": i.i.d. draws from the samples (bootstrap);
    mode "sequence": value k is samples[k] (a replay, e.g. of a recorded run's SYNC jitter, see
    `hil.timing.models.jitter_from_instants`)."""

    samples_ns: tuple[int, ...]
    mode: str = "resample"
    source: str = "api"
    unit: str = "ns"
    kind = "empirical"

    def __post_init__(self):
        if self.mode not in ("resample", "sequence"):
            raise ValueError(f"mode must be resample or sequence, got {self.mode!r}")
        if len(self.samples_ns) == 0:
            raise ValueError("an empirical distribution needs at least one sample")

    @classmethod
    def from_array(cls, samples_ns, mode: str = "resample", source: str = "api") -> Empirical:
        a = np.asarray(samples_ns)
        if a.ndim != 1 or a.size == 0:
            raise ValueError(f"expected a non-empty 1-D array of ns, got shape {a.shape}")
        if not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"expected integer nanoseconds, got dtype {a.dtype}")
        return cls(tuple(int(x) for x in a), mode=mode, source=source, unit="ns")

    def array(self) -> np.ndarray:
        return np.asarray(self.samples_ns, dtype=np.int64)

    def bounds(self) -> tuple[int, int]:
        return min(self.samples_ns), max(self.samples_ns)

    def sha256(self) -> str:
        return hashlib.sha256(self.array().astype("<i8").tobytes()).hexdigest()

    def to_dict(self) -> dict[str, Any]:
        lo, hi = self.bounds()
        return {
            "kind": self.kind,
            "mode": self.mode,
            "source": self.source,
            "unit": self.unit,
            "count": len(self.samples_ns),
            "min_ns": lo,
            "max_ns": hi,
            "samples_sha256": self.sha256(),
        }


@dataclass(frozen=True)
class OpCountDelay:
    """Table 6.1 operation counts (or explicit `mul`/`add`) times integer ns per operation."""

    time_per_mul_ns: int
    time_per_add_ns: int
    p: int | None = None
    mul: int | None = None
    add: int | None = None
    kind = "opcount"

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "time_per_mul_ns": self.time_per_mul_ns,
            "time_per_add_ns": self.time_per_add_ns,
            "p": self.p,
            "mul": self.mul,
            "add": self.add,
        }


JitterModel = NoJitter | Uniform | NormalJitter | Empirical
DelayModel = Fixed | Uniform | NormalDelay | Empirical | OpCountDelay


# ---------------------------------------------------------------------------------------------
# the other parts of the section


@dataclass(frozen=True)
class Periodic:
    """round(amplitude * sin(2 pi t / period + phase)) at t = k T."""

    amplitude_ns: int
    period_ns: int
    phase_rad: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"amplitude_ns": self.amplitude_ns, "period_ns": self.period_ns, "phase_rad": self.phase_rad}


@dataclass(frozen=True)
class ClockSpec:
    """A node's clock against true (global) time: local = offset + floor(t (1e9 + drift_ppb) / 1e9)."""

    offset_ns: int = 0
    drift_ppb: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {"offset_ns": self.offset_ns, "drift_ppm": self.drift_ppb / 1000}


@dataclass(frozen=True)
class BernoulliLoss:
    probability: float
    kind = "probability"

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "probability": self.probability}


@dataclass(frozen=True)
class GilbertElliottLoss:
    """Two-state Markov chain per frame: good -> bad with p_enter, bad -> good with p_exit; a frame
    is lost with loss_good in the good state, loss_bad in the bad one. Starts good."""

    p_enter: float
    p_exit: float
    loss_good: float = 0.0
    loss_bad: float = 1.0
    kind = "burst"

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "p_enter": self.p_enter, "p_exit": self.p_exit,
                "loss_good": self.loss_good, "loss_bad": self.loss_bad}


@dataclass(frozen=True)
class IndexLoss:
    indices: tuple[int, ...]  # 0-based frame numbers of this ID that are lost, sorted, distinct
    kind = "indices"

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "indices": list(self.indices)}


FrameLossModel = BernoulliLoss | GilbertElliottLoss | IndexLoss


@dataclass(frozen=True)
class TimingSpec:
    seed: int = 0
    sync_jitter: JitterModel = field(default_factory=NoJitter)
    sync_periodic: Periodic | None = None
    sync_drift_ppb: int = 0
    clocks: dict[str, ClockSpec] = field(default_factory=dict)
    computation: dict[str, DelayModel] = field(default_factory=dict)  # loop -> model; absent = nominal
    overrun: dict[str, str] = field(default_factory=lambda: {"upper": "late", "lower": "late"})
    frame_loss: dict[int, FrameLossModel] = field(default_factory=dict)
    frame_loss_default: FrameLossModel | None = None  # for the IDs frame_loss does not list
    wire: str | None = None  # CAN wire timing: the transmit-queue policy (fifo | priority); None = ideal bus
    source: str = "<timing>"  # the config file, for the errors `TimingModel.build` raises

    def where(self, key: str) -> str:
        return f"{self.source}: timing.{key}"

    def to_dict(self) -> dict[str, Any]:
        """Every parameter and the seed, JSON-ready (for the trace metadata and summary.json)."""
        return {
            "seed": self.seed,
            "sync_jitter": self.sync_jitter.to_dict(),
            "sync_periodic": self.sync_periodic.to_dict() if self.sync_periodic else None,
            "sync_drift_ppm": self.sync_drift_ppb / 1000,
            "clocks": {k: v.to_dict() for k, v in sorted(self.clocks.items())},
            "computation": {k: v.to_dict() for k, v in sorted(self.computation.items())},
            "overrun": dict(sorted(self.overrun.items())),
            "frame_loss": {f"0x{k:X}": v.to_dict() for k, v in sorted(self.frame_loss.items())},
            "frame_loss_default": self.frame_loss_default.to_dict() if self.frame_loss_default else None,
            "wire": None if self.wire is None else {"queue": self.wire},
        }


# ---------------------------------------------------------------------------------------------
# parser


def _seconds_to_ns(value: float, where: str) -> int:
    # hil.config's converter, imported when called: hil.config may import this module at its top
    from ..config import seconds_to_ns

    return seconds_to_ns(value, where)


def _type_name(v: Any) -> str:
    if v is None:
        return "null"
    names = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
             dict: "a mapping"}
    return names.get(type(v), type(v).__name__)


class _P:
    """Parsing context: the file label, its directory, and error helpers."""

    def __init__(self, where: str, base_dir: Path):
        self.src = where
        self.base_dir = base_dir

    def err(self, key: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.src}: {key}: {msg}")

    def mapping(self, v: Any, key: str, allowed: tuple[str, ...], required: tuple[str, ...] = ()) -> dict:
        if not isinstance(v, dict):
            raise self.err(key, f"expected a mapping, got {_type_name(v)}")
        for k in v:
            if k not in allowed:
                raise self.err(f"{key}.{k}", f"unknown key (known here: {', '.join(allowed)})")
        for k in required:
            if k not in v or v[k] is None:
                raise self.err(f"{key}.{k}", "missing required field")
        return v

    def number(self, v: Any, key: str) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.err(key, f"expected a number, got {_type_name(v)} ({v!r})")
        x = float(v)
        if not math.isfinite(x):
            raise self.err(key, f"expected a finite number, got {v!r}")
        return x

    def integer(self, v: Any, key: str, minimum: int | None = None) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, f"expected an integer, got {_type_name(v)} ({v!r})")
        if minimum is not None and v < minimum:
            raise self.err(key, f"must be >= {minimum}, got {v}")
        return v

    def probability(self, v: Any, key: str) -> float:
        x = self.number(v, key)
        if not 0.0 <= x <= 1.0:
            raise self.err(key, f"must be a probability in [0, 1], got {v}")
        return x

    def seconds(self, v: Any, key: str, minimum: float | None = None, positive: bool = False) -> int:
        x = self.number(v, key)
        if positive and x <= 0:
            raise self.err(key, f"must be > 0, got {v}")
        if minimum is not None and x < minimum:
            raise self.err(key, f"must be >= {minimum:g}, got {v}")
        return _seconds_to_ns(x, f"{self.src}: {key}")

    def ppb(self, v: Any, key: str) -> int:
        x = self.number(v, key)
        if abs(x) > MAX_DRIFT_PPM:
            raise self.err(key, f"|drift| must be <= {MAX_DRIFT_PPM:g} ppm, got {v}")
        ppb = round(x * 1000)
        if abs(x * 1000 - ppb) > 1e-6:
            raise self.err(key, f"{v} ppm is not a whole number of ppb (0.001 ppm)")
        return ppb


def parse_timing(mapping: Any, where: str, *, base_dir: str | Path | None = None) -> TimingSpec:
    """Parse the value of a config's `timing:` key (None or absent: the identity spec).

    `where` is the config file (the prefix of every error message; its directory resolves relative
    empirical file paths unless `base_dir` is given)."""
    base = Path(base_dir) if base_dir is not None else Path(where).parent
    P = _P(where, base)
    if mapping is None:
        return TimingSpec(source=where)
    top = ("seed", "sync_jitter", "sync_periodic", "sync_drift_ppm", "clocks", "computation", "overrun",
           "frame_loss", "wire")
    m = P.mapping(mapping, "timing", top)
    seed = P.integer(m["seed"], "timing.seed", minimum=0) if m.get("seed") is not None else 0
    jitter: JitterModel = NoJitter()
    if m.get("sync_jitter") is not None:
        jitter = _jitter(P, m["sync_jitter"], "timing.sync_jitter")
    periodic = None
    if m.get("sync_periodic") is not None:
        key = "timing.sync_periodic"
        pm = P.mapping(m["sync_periodic"], key, ("amplitude_s", "period_s", "phase_rad"),
                       ("amplitude_s", "period_s"))
        periodic = Periodic(
            amplitude_ns=P.seconds(pm["amplitude_s"], key + ".amplitude_s", minimum=0.0),
            period_ns=P.seconds(pm["period_s"], key + ".period_s", positive=True),
            phase_rad=P.number(pm.get("phase_rad", 0.0), key + ".phase_rad"),
        )
    drift = P.ppb(m["sync_drift_ppm"], "timing.sync_drift_ppm") if m.get("sync_drift_ppm") is not None else 0
    clocks = {}
    if m.get("clocks") is not None:
        cm = m["clocks"]
        if not isinstance(cm, dict):
            raise P.err("timing.clocks", f"expected a mapping of node name -> clock, got {_type_name(cm)}")
        for node, c in cm.items():
            key = f"timing.clocks.{node}"
            if not isinstance(node, str) or not node.replace("_", "").isalnum():
                raise P.err(key, "a node name is letters, digits and _")
            cc = P.mapping(c, key, ("offset_s", "drift_ppm"))
            clocks[node] = ClockSpec(
                offset_ns=P.seconds(cc.get("offset_s", 0.0), key + ".offset_s"),
                drift_ppb=P.ppb(cc.get("drift_ppm", 0.0), key + ".drift_ppm"),
            )
    computation = {}
    if m.get("computation") is not None:
        comp = P.mapping(m["computation"], "timing.computation", LOOPS)
        for loop, v in comp.items():
            if v is not None:
                computation[loop] = _delay(P, v, f"timing.computation.{loop}")
    overrun = {"upper": "late", "lower": "late"}
    if m.get("overrun") is not None:
        ov = m["overrun"]
        if isinstance(ov, str):
            overrun = {loop: _policy(P, ov, "timing.overrun") for loop in LOOPS}
        else:
            om = P.mapping(ov, "timing.overrun", LOOPS)
            for loop, v in om.items():
                overrun[loop] = _policy(P, v, f"timing.overrun.{loop}")
    frame_loss = {}
    loss_default = None
    if m.get("frame_loss") is not None:
        fl = m["frame_loss"]
        if not isinstance(fl, dict):
            raise P.err("timing.frame_loss", f"expected a mapping of CAN ID -> loss model, got {_type_name(fl)}")
        for raw_id, v in fl.items():
            if raw_id == "default":
                loss_default = _loss(P, v, "timing.frame_loss.default")
                continue
            can_id = _can_id(P, raw_id)
            key = f"timing.frame_loss.{raw_id if isinstance(raw_id, str) else f'0x{can_id:X}'}"
            if can_id in frame_loss:
                raise P.err(key, f"CAN ID 0x{can_id:X} is given twice")
            frame_loss[can_id] = _loss(P, v, key)
    wire = None
    w = m.get("wire")
    if w is True:
        wire = "fifo"
    elif isinstance(w, dict):
        wm = P.mapping(w, "timing.wire", ("queue",))
        wire = wm.get("queue", "fifo")
        if wire not in ("fifo", "priority"):
            raise P.err("timing.wire.queue", f"expected fifo or priority, got {wire!r}")
    elif w is not None and w is not False:
        raise P.err("timing.wire", f"expected true, false or {{queue: fifo | priority}}, got {_type_name(w)} ({w!r})")
    return TimingSpec(seed=seed, sync_jitter=jitter, sync_periodic=periodic, sync_drift_ppb=drift,
                      clocks=clocks, computation=computation, overrun=overrun, frame_loss=frame_loss,
                      frame_loss_default=loss_default, wire=wire, source=where)


def _policy(P: _P, v: Any, key: str) -> str:
    if not isinstance(v, str) or v not in OVERRUN_POLICIES:
        raise P.err(key, f"expected one of {', '.join(OVERRUN_POLICIES)}, got {v!r}")
    return v


def _kind(P: _P, v: Any, key: str, kinds: tuple[str, ...]) -> str:
    if not isinstance(v, dict):
        raise P.err(key, f"expected a mapping with kind: {' | '.join(kinds)}, got {_type_name(v)}")
    if "kind" not in v:
        raise P.err(key + ".kind", f"missing required field ({' | '.join(kinds)})")
    k = v["kind"]
    if not isinstance(k, str) or k not in kinds:
        raise P.err(key + ".kind", f"expected one of {', '.join(kinds)}, got {k!r}")
    return k


def _uniform(P: _P, v: dict, key: str, minimum: float | None) -> Uniform:
    m = P.mapping(v, key, ("kind", "low_s", "high_s"), ("low_s", "high_s"))
    lo = P.seconds(m["low_s"], key + ".low_s", minimum=minimum)
    hi = P.seconds(m["high_s"], key + ".high_s", minimum=minimum)
    if hi < lo:
        raise P.err(key + ".high_s", f"must be >= low_s = {m['low_s']}, got {m['high_s']}")
    return Uniform(lo, hi)


def _jitter(P: _P, v: Any, key: str) -> JitterModel:
    kind = _kind(P, v, key, ("none", "uniform", "normal", "empirical"))
    if kind == "none":
        P.mapping(v, key, ("kind",))
        return NoJitter()
    if kind == "uniform":
        return _uniform(P, v, key, None)
    if kind == "normal":
        m = P.mapping(v, key, ("kind", "std_s", "clip_s"), ("std_s",))
        if m.get("clip_s") is None:
            raise P.err(key + ".clip_s", "missing required field (an unclipped normal jitter can reorder SYNCs)")
        std = P.seconds(m["std_s"], key + ".std_s", minimum=0.0)
        clip = P.seconds(m["clip_s"], key + ".clip_s", minimum=0.0)
        return NormalJitter(std, clip)
    return _empirical(P, v, key, nonnegative=False)


def _delay(P: _P, v: Any, key: str) -> DelayModel:
    kind = _kind(P, v, key, ("fixed", "uniform", "normal", "empirical", "opcount"))
    if kind == "fixed":
        m = P.mapping(v, key, ("kind", "delay_s"), ("delay_s",))
        return Fixed(P.seconds(m["delay_s"], key + ".delay_s", minimum=0.0))
    if kind == "uniform":
        return _uniform(P, v, key, 0.0)
    if kind == "normal":
        m = P.mapping(v, key, ("kind", "mean_s", "std_s", "max_s"), ("mean_s", "std_s"))
        mean = P.seconds(m["mean_s"], key + ".mean_s", minimum=0.0)
        std = P.seconds(m["std_s"], key + ".std_s", minimum=0.0)
        mx = None
        if m.get("max_s") is not None:
            mx = P.seconds(m["max_s"], key + ".max_s", minimum=0.0)
            if mx < mean:
                raise P.err(key + ".max_s", f"must be >= mean_s = {m['mean_s']}, got {m['max_s']}")
        return NormalDelay(mean, std, mx)
    if kind == "empirical":
        return _empirical(P, v, key, nonnegative=True)
    m = P.mapping(v, key, ("kind", "time_per_op_s", "time_per_mul_s", "time_per_add_s", "p", "mul", "add"))
    if m.get("time_per_op_s") is not None:
        for k in ("time_per_mul_s", "time_per_add_s"):
            if m.get(k) is not None:
                raise P.err(f"{key}.{k}", "give time_per_op_s, or time_per_mul_s and time_per_add_s, not both")
        t_mul = t_add = P.seconds(m["time_per_op_s"], key + ".time_per_op_s", minimum=0.0)
    else:
        for k in ("time_per_mul_s", "time_per_add_s"):
            if m.get(k) is None:
                raise P.err(f"{key}.{k}", "missing required field (or give one time_per_op_s)")
        t_mul = P.seconds(m["time_per_mul_s"], key + ".time_per_mul_s", minimum=0.0)
        t_add = P.seconds(m["time_per_add_s"], key + ".time_per_add_s", minimum=0.0)
    p = P.integer(m["p"], key + ".p", minimum=0) if m.get("p") is not None else None
    mul = P.integer(m["mul"], key + ".mul", minimum=0) if m.get("mul") is not None else None
    add = P.integer(m["add"], key + ".add", minimum=0) if m.get("add") is not None else None
    if (mul is None) != (add is None):
        raise P.err(f"{key}.{'add' if add is None else 'mul'}", "explicit counts need both mul and add")
    if mul is not None and p is not None:
        raise P.err(key + ".p", "p is part of the Table 6.1 counts; with explicit mul/add include it there")
    return OpCountDelay(t_mul, t_add, p=p, mul=mul, add=add)


def _empirical(P: _P, v: dict, key: str, nonnegative: bool) -> Empirical:
    m = P.mapping(v, key, ("kind", "file", "unit", "mode", "column"), ("file", "unit"))
    if not isinstance(m["file"], str):
        raise P.err(key + ".file", f"expected a path, got {_type_name(m['file'])}")
    unit = m["unit"]
    if unit not in ("s", "ns"):
        raise P.err(key + ".unit", f"expected s or ns (the unit of the file's numbers), got {unit!r}")
    mode = m.get("mode", "resample")
    if mode not in ("resample", "sequence"):
        raise P.err(key + ".mode", f"expected resample or sequence, got {mode!r}")
    column = P.integer(m["column"], key + ".column", minimum=0) if m.get("column") is not None else None
    path = Path(m["file"])
    if not path.is_absolute():
        path = P.base_dir / path
    values = _load_samples(P, path, column, key + ".file")
    fkey = f"{key}.file"
    if unit == "ns":
        if not np.all(values == np.round(values)):
            i = int(np.flatnonzero(values != np.round(values))[0])
            raise P.err(fkey, f"{m['file']}[{i}] = {values[i].item()!r} is not a whole number of ns (unit: ns)")
        samples = tuple(int(x) for x in values)
    else:
        samples = tuple(_seconds_to_ns(float(x), f"{P.src}: {fkey}: {m['file']}[{i}]") for i, x in enumerate(values))
    if nonnegative and min(samples) < 0:
        i = samples.index(min(samples))
        raise P.err(fkey, f"{m['file']}[{i}]: a computation delay must be >= 0, got {values[i].item()!r} {unit}")
    return Empirical(samples, mode=mode, source=str(m["file"]), unit=unit)


def _load_samples(P: _P, path: Path, column: int | None, key: str) -> np.ndarray:
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".csv", ".txt"):
        raise P.err(key, f"{path.name}: expected a .npy, .csv or .txt file")
    try:
        if suffix == ".npy":
            a = np.load(path, allow_pickle=False)
        else:
            text = path.read_text()
            rows = []
            for line in text.splitlines():
                line = line.split("#", 1)[0].strip()
                if line:
                    rows.append([float(x) for x in line.replace(",", " ").split()])
            widths = {len(r) for r in rows}
            if len(widths) > 1:
                raise ValueError("rows of different lengths")
            a = np.asarray(rows, dtype=float)
            if a.ndim == 2 and a.shape[1] == 1 and column is None:
                a = a[:, 0]
    except (OSError, ValueError) as e:
        raise P.err(key, f"cannot read {path}: {e}") from None
    if a.ndim == 2 and column is not None:
        if column >= a.shape[1]:
            raise P.err(key, f"{path.name} has {a.shape[1]} columns, column {column} asked")
        a = a[:, column]
    elif a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1:
        raise P.err(key, f"{path.name}: expected one column of numbers (or set column), got shape {a.shape}")
    if a.size == 0:
        raise P.err(key, f"{path.name}: no samples")
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise P.err(key, f"{path.name}: expected real numbers, got dtype {a.dtype}")
    a = a.astype(float) if not np.issubdtype(a.dtype, np.integer) else a
    if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
        raise P.err(key, f"{path.name}: contains a non-finite value")
    return a


def _can_id(P: _P, raw: Any) -> int:
    shown = f"0x{raw:X}" if isinstance(raw, int) and not isinstance(raw, bool) and raw >= 0 else raw
    key = f"timing.frame_loss.{shown}"
    if isinstance(raw, bool):
        raise P.err(key, "expected a CAN ID (an integer or a string such as \"0x181\")")
    if isinstance(raw, int):
        can_id = raw
    elif isinstance(raw, str):
        try:
            can_id = int(raw, 0)
        except ValueError:
            raise P.err(key, "expected a CAN ID (an integer or a string such as \"0x181\")") from None
    else:
        raise P.err(key, f"expected a CAN ID, got {_type_name(raw)}")
    if not 0 <= can_id <= 0x1FFFFFFF:
        raise P.err(key, f"a CAN ID is in [0, 0x1FFFFFFF], got {shown}")
    return can_id


def _loss(P: _P, v: Any, key: str) -> FrameLossModel:
    m = P.mapping(v, key, ("probability", "burst", "indices"))
    given = [k for k in ("probability", "burst", "indices") if m.get(k) is not None]
    if len(given) != 1:
        raise P.err(key, "give exactly one of probability, burst, indices")
    if given[0] == "probability":
        return BernoulliLoss(P.probability(m["probability"], key + ".probability"))
    if given[0] == "burst":
        bkey = key + ".burst"
        b = P.mapping(m["burst"], bkey, ("p_enter", "p_exit", "loss_good", "loss_bad"), ("p_enter", "p_exit"))
        ge = GilbertElliottLoss(
            p_enter=P.probability(b["p_enter"], bkey + ".p_enter"),
            p_exit=P.probability(b["p_exit"], bkey + ".p_exit"),
            loss_good=P.probability(b.get("loss_good", 0.0), bkey + ".loss_good"),
            loss_bad=P.probability(b.get("loss_bad", 1.0), bkey + ".loss_bad"),
        )
        if ge.p_exit == 0.0 and ge.p_enter > 0.0:
            raise P.err(bkey + ".p_exit", "must be > 0 (with 0 the first burst never ends)")
        return ge
    idx = m["indices"]
    if not isinstance(idx, list):
        raise P.err(key + ".indices", f"expected a list of frame numbers, got {_type_name(idx)}")
    out = [P.integer(x, f"{key}.indices[{i}]", minimum=0) for i, x in enumerate(idx)]
    if len(set(out)) != len(out):
        raise P.err(key + ".indices", "a frame number is listed twice")
    return IndexLoss(tuple(sorted(out)))
