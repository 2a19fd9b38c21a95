"""Config files: one YAML document describes the arm, the plant, the sensors/actuators, the firmware
scheme and its design inputs (and, for bus runs, the bus). `load(path)` validates it strictly and
returns a resolved `RunConfig`; every mistake is one ConfigError line naming the file and key.

Times are given in seconds (`*_s`) and converted to integer nanoseconds once, here; a value that is
not a whole number of nanoseconds is an error, never silently rounded.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError
from .faults import FaultsSection
from .faults import parse as parse_faults
from .protocol.codec import DEFAULT_BITRATE
from .schema import Field, validate
from .schemes import REGISTRY
from .timing.spec import TimingSpec, parse_timing

SCHEMES = tuple(REGISTRY)
ARM_MODELS = ("two_link_planar", "three_dof")


def _param_spec() -> Field:
    # a physical parameter is either a number (known exactly: real = nominal, range collapsed)
    # or {real, nominal, range: [min, max]}
    return Field("any", doc="number, or {real, nominal, range: [min, max]}")


def _positive(doc: str = "", default=..., nullable=False) -> Field:
    if default is ...:
        return Field("float", exclusive_minimum=0.0, doc=doc, nullable=nullable)
    return Field("float", default=default, exclusive_minimum=0.0, doc=doc, nullable=nullable)


F = Field
SCHEMA = F(
    "map",
    children={
        "name": F("str", default=None, nullable=True),
        "description": F("str", default="", nullable=True),
        "duration_s": _positive("run length in seconds"),
        "arm": F(
            "map",
            children={
                "model": F("enum", choices=ARM_MODELS),
                "parameters": F("map", open_keys=True, values=_param_spec()),
                "limits": F(
                    "map",
                    children={
                        "theta_max": F("float_or_floats", exclusive_minimum=0.0, doc="rad"),
                        "dtheta_max": F("float_or_floats", exclusive_minimum=0.0, doc="rad/s"),
                        "ddtheta_max": F("float_or_floats", exclusive_minimum=0.0, doc="rad/s^2"),
                    },
                ),
                "initial_error": F("float_or_floats", default=0.0, doc="theta(0) - theta_d(0), rad"),
                "initial_velocity_error": F("float_or_floats", default=0.0, doc="rad/s"),
            },
        ),
        "trajectory": F(
            "map",
            children={
                "type": F("enum", choices=("cosine", "two_link_cartesian_cosine")),
                "offset": F("floats", default=None, nullable=True),
                "amplitude": F("floats", default=None, nullable=True),
                "phase": F("floats", default=None, nullable=True),
                "omega": _positive("rad/s", default=None, nullable=True),
                "period_s": _positive("s", default=None, nullable=True),
                "l1": _positive(default=None, nullable=True),
                "l2": _positive(default=None, nullable=True),
                "x0": F("float", default=None, nullable=True),
                "ax": F("float", default=None, nullable=True),
                "y0": F("float", default=None, nullable=True),
                "ay": F("float", default=None, nullable=True),
                "elbow": F("int", default=1),
            },
        ),
        "plant": F(
            "map",
            default={},
            children={
                "integrator": F("enum", choices=("rk4", "euler"), default="rk4"),
                "substep_s": _positive("integrator step, s", default=1.0e-4),
                "viscous_friction": F("float_or_floats", default=0.0, minimum=0.0, doc="N m s/rad"),
                "record_decimation": F("int", default=1, minimum=1, doc="ground truth every N sub-steps"),
            },
        ),
        "sensors": F(
            "map",
            default={},
            children={
                "encoder_counts_per_rev": F("any", default=16777216, doc="integer, or a list per joint"),
            },
        ),
        "actuators": F(
            "map",
            default={},
            children={
                "rated_torque_nm": F("float_or_floats", default=100.0, exclusive_minimum=0.0),
                "torque_unit": _positive("fraction of rated torque per count (0.001 = per mille, CiA 402)", default=0.001),
                "max_torque_nm": F("float_or_floats", default=None, nullable=True, exclusive_minimum=0.0),
            },
        ),
        "firmware": F(
            "map",
            children={
                "scheme": F("enum", choices=SCHEMES),
                "period_s": _positive("lower-loop (or only) sample period, s"),
                "upper_period_s": _positive("upper-loop period (ch6_hierarchical), s", default=None, nullable=True),
                "computation_delay_s": F("float", default=0.0, minimum=0.0, doc="sample -> torque applied"),
                "lam": _positive("lambda", default=None, nullable=True),
                # ch5
                "k1": F("float", default=None, nullable=True),
                "k2": F("float", default=None, nullable=True),
                "q1": F("float", default=None, nullable=True),
                "q2": F("float", default=None, nullable=True),
                "q3": F("float", default=None, nullable=True),
                "omega_d": _positive("specified tracking precision (5.98)", default=None, nullable=True),
                "omega_0": _positive("offset (5.90)-(5.91)", default=None, nullable=True),
                "w": F("float", default=None, nullable=True, minimum=0.0),
                "kappa": F("float", default=0.0, minimum=0.0),
                "zeta": _positive("threshold of z(e) (5.107); null = the bound (5.108)", default=None, nullable=True),
                # ch6
                "eps": _positive("specified precision epsilon (6.44)", default=None, nullable=True),
                "k": F("float", default=None, nullable=True, minimum=0.0),
                "p": F("float", default=None, nullable=True, minimum=0.0),
                "computation_lag": F("bool", default=False),
                # ch2
                "eps_P": _positive(default=None, nullable=True),
                "eps_V": _positive(default=None, nullable=True),
                "gamma": _positive("(2.9), null = computed from the ranges", default=None, nullable=True),
                "adapt_eps": _positive("epsilon < eps_P of (2.20)", default=None, nullable=True),
                "adapt_rho": _positive("adaptation gain rho (2.21)", default=None, nullable=True),
                "gamma0": F("float", default=0.0, minimum=0.0),
                "adapt_delta": _positive("delta of ||y_d+|| (2.20)", default=None, nullable=True),
            },
        ),
        "design": F(
            "map",
            default={},
            children={
                "overrides": F("map", default={}, open_keys=True, values=F("any")),
                "printed": F("map", default={}, open_keys=True, values=F("any")),
                "samples": F("int", default=20000, minimum=100),
                "accel_set": F("enum", choices=("trajectory", "box"), default="trajectory",
                               doc="Ch.5: desired accelerations for g_bar and nu: along the reference (5.115)-(5.116), or the whole box"),
                "seed": F("int", default=1),
                "state_set": F("enum", choices=("mechanical", "tube"), default="mechanical",
                               doc="state sets of the worst cases (Ch.5) / g_max (6.28): the mechanical box, or the tube the bound keeps the state in"),
            },
        ),
        "metrics": F(
            "map",
            default={},
            children={
                "bound_after_s": F("float", default=0.0, minimum=0.0, doc="evaluate the bound from this time on"),
                "ripple_window_s": _positive(default=0.040),
                "max_overrun_fraction": F("float", default=0.001, minimum=0.0,
                                          doc="bus runs: lower-loop overruns above this fraction of ticks degrade the verdict"),
                "max_missed_feedback_fraction": F("float", default=0.001, minimum=0.0,
                                                  doc="bus runs: feedback timeouts above this fraction of ticks degrade the verdict"),
            },
        ),
        "bus": F(
            "map",
            default={},
            children={
                "transport": F("str", default="auto", doc="auto | socketcan | local | virtual | any python-can interface"),
                "channel": F("str", default=None, nullable=True, doc="default vcan0 (socketcan) / hil0 (local)"),
                "bitrate": F("int", default=DEFAULT_BITRATE, minimum=1),
                "data_bitrate": F("int", default=None, nullable=True, minimum=1, doc="CAN FD data phase"),
                "layout": F("enum", choices=("cia402", "packed", "fd"), default="cia402"),
                "actuation": F("enum", choices=("on_receipt", "next_sync"), default="on_receipt",
                               doc="torque takes effect when the RPDO arrives, or at the next SYNC (CiA 402 sync mode)"),
                "options": F("map", default={}, open_keys=True, values=F("any"), doc="passed to can.Bus"),
                "recorder_rx_queue": F("int", default=None, nullable=True, minimum=1,
                                       doc="local bus: frames the hub holds for the recorder before it drops "
                                           "(counted) for it; default RECORDER_RX_QUEUE (2**17, ~11 MiB)"),
                "wire_accurate": F("bool", default=False,
                                   doc="real time on the local bus: the hub delivers each frame at its modelled end of "
                                       "frame (CAN wire model at bitrate / data_bitrate, arbitration by id)"),
            },
        ),
        "faults": F(
            "map",
            default={},
            doc="fault reactions and fault injection (hil.faults)",
            children={
                "seed": F("int", default=1, minimum=0),
                "watchdogs": F(
                    "map",
                    default={},
                    children={
                        "heartbeat_ms": F("int", default=100, minimum=1, doc="master and drive heartbeat period (0x1017)"),
                        "heartbeat_timeout_ms": F("int", default=1000, minimum=0, doc="consumer time both ways (0x1016); 0 = off"),
                        "sync_watchdog_periods": F("int", default=250, minimum=0, doc="drive fault after this many periods without SYNC (0x2002); 0 = off"),
                        "rpdo_timeout_ms": F("int", default=0, minimum=0, doc="drive fault after this long without RPDO1 (0x1400:5); 0 = off"),
                    },
                ),
                "inject": F("any", default=None, nullable=True, doc="list of faults to inject (hil.faults)"),
            },
        ),
        "run": F(
            "map",
            default={},
            children={
                "mode": F("enum", choices=("lockstep", "realtime"), default="lockstep"),
                "trace": F("bool", default=True, doc="record trace.mcap (bus runs: through the recorder node; "
                                                    "`hil simulate`: written after the run)"),
                "trace_truth_decimation": F("int", default=None, nullable=True, minimum=1,
                                            doc="/plant/truth in trace.mcap: every N-th ground-truth sample (null: "
                                                "one per lower-loop period, at the tick instants; 1: every "
                                                "integrator sub-step); the time series keeps every sample"),  # fmt: skip
                "fifo_priority": F("int", default=80, nullable=True, minimum=1),
                "cpus": F("ints", default=None, nullable=True, doc="[plant CPU, firmware CPU]"),
                "spin_us": F("float", default=150.0, minimum=0.0),
                "feedback_timeout_fraction": F("float", default=0.8, exclusive_minimum=0.0),
                "handshake_timeout_s": _positive("longest wait for the other node at start-up", default=60.0),
                "lockstep_timeout_s": _positive("lockstep: longest wait for the other node's frames of one tick", default=10.0),
                "max_ticks": F("int", default=10_000_000, minimum=1,
                               doc="refuse a run of more lower-loop ticks than this (duration_s / firmware.period_s)"),
                "max_log_mb": _positive("refuse a run whose in-memory logs are estimated above this many MB", default=4096.0),
            },
        ),
        # the seeded timing models (hil.timing.spec documents the keys; parsed by hil.timing.parse_timing)
        "timing": F("map", default=None, nullable=True, open_keys=True, values=F("any", nullable=True),
                    doc="timing models (hil/timing/spec.py); absent: identity"),
    },
)

@dataclass(frozen=True)
class Parameter:
    real: float
    nominal: float
    lo: float
    hi: float


# --- typed sections: the only way the rest of the package reads a config --------------------------------


@dataclass(frozen=True)
class Limits:
    theta_max: tuple[float, ...]  # rad, per joint
    dtheta_max: tuple[float, ...]  # rad/s
    ddtheta_max: tuple[float, ...]  # rad/s^2


@dataclass(frozen=True)
class ArmSection:
    model: str
    parameters: dict[str, Parameter]
    limits: Limits
    initial_error: tuple[float, ...]
    initial_velocity_error: tuple[float, ...]

    def real_physical(self) -> dict[str, float]:
        return {k: p.real for k, p in self.parameters.items()}

    def nominal_physical(self) -> dict[str, float]:
        return {k: p.nominal for k, p in self.parameters.items()}

    def uncertain_ranges(self) -> dict[str, tuple[float, float]]:
        return {k: (p.lo, p.hi) for k, p in self.parameters.items() if p.hi > p.lo}


@dataclass(frozen=True)
class PlantSection:
    integrator: str
    substep_ns: int
    viscous_friction: tuple[float, ...]
    record_decimation: int


@dataclass(frozen=True)
class DriveSection:
    """Sensors and actuators: the integers on the bus and their scaling."""

    counts_per_rev: tuple[int, ...]
    rated_torque_nm: tuple[float, ...]
    torque_unit: float  # fraction of the rated torque per count
    max_torque_counts: tuple[int, ...]


@dataclass(frozen=True)
class FirmwareSection:
    scheme: str
    period_ns: int  # lower-loop (or only) period T
    upper_ratio: int  # upper period / lower period (1: single rate)
    computation_delay_ns: int
    params: dict[str, Any]  # the scheme's own constants (lam, k1, eps, ...), validated against its descriptor

    @property
    def upper_period_ns(self) -> int:
        return self.period_ns * self.upper_ratio

    def get(self, key: str, default: Any = None) -> Any:
        v = self.params.get(key)
        return default if v is None else v


@dataclass(frozen=True)
class DesignSection:
    overrides: dict[str, Any]
    printed: dict[str, Any]
    samples: int
    accel_set: str
    seed: int
    state_set: str  # mechanical | tube: the state sets of the worst cases (firmware_model.design)


@dataclass(frozen=True)
class MetricsSection:
    bound_after_ns: int
    ripple_window_s: float
    max_overrun_fraction: float
    max_missed_feedback_fraction: float


@dataclass(frozen=True)
class BusSection:
    transport: str
    channel: str | None
    bitrate: int
    data_bitrate: int | None
    layout: str
    actuation: str  # on_receipt | next_sync
    options: dict[str, Any]
    recorder_rx_queue: int | None = None  # None: hil.transports.localbus.RECORDER_RX_QUEUE
    wire_accurate: bool = False  # real time, local bus: the hub runs the CAN wire model (hil.transports.localbus.wiresched)

    @property
    def fd(self) -> bool:
        return self.layout == "fd"


@dataclass(frozen=True)
class RunSection:
    mode: str
    trace: bool
    fifo_priority: int | None
    cpus: tuple[int, ...] | None
    spin_ns: int
    feedback_timeout_fraction: float
    handshake_timeout_s: float
    lockstep_timeout_s: float
    max_ticks: int
    max_log_mb: float
    trace_truth_decimation: int | None = None


@dataclass(frozen=True)
class RunConfig:
    path: str
    name: str
    n: int
    duration_ns: int
    arm: ArmSection
    trajectory: dict[str, Any]  # the trajectory spec (firmware_model.trajectory.build reads it)
    plant: PlantSection
    drives: DriveSection
    firmware: FirmwareSection
    design: DesignSection
    metrics: MetricsSection
    bus: BusSection
    run: RunSection
    faults: FaultsSection
    raw: dict[str, Any] = field(repr=False)  # the validated mapping, defaults filled in: dump() and overrides only
    timing: TimingSpec = field(default_factory=TimingSpec)  # `timing:` (identity when absent)
    base_dir: str = "."  # the config file's directory (relative paths in it, e.g. empirical timing files)

    # shorthands used on every path
    @property
    def scheme(self) -> str:
        return self.firmware.scheme

    @property
    def lower_period_ns(self) -> int:
        return self.firmware.period_ns

    @property
    def upper_ratio(self) -> int:
        return self.firmware.upper_ratio

    @property
    def computation_delay_ns(self) -> int:
        return self.firmware.computation_delay_ns

    @property
    def ticks(self) -> int:
        """Number of lower-loop samples in [0, duration)."""
        return -(-self.duration_ns // self.firmware.period_ns)

    def design_document(self) -> dict[str, Any]:
        """The resolved sections a design procedure reads (its cache key): arm, trajectory, firmware
        constants (not the computation delay, which no design uses), design options, duration."""
        raw = self.raw
        fw = {k: v for k, v in raw["firmware"].items() if k != "computation_delay_s"}
        return {"arm": raw["arm"], "trajectory": raw["trajectory"], "firmware": fw, "design": raw["design"],
                "duration_s": raw["duration_s"]}  # fmt: skip

    def with_overrides(self, overrides: dict[str, Any]) -> RunConfig:
        """A new config with dotted keys replaced (`{"bus.channel": "x", "run.trace": False}`), validated
        again from scratch, so an override can never produce a config a file could not."""
        doc = copy.deepcopy(self.raw)
        for key, value in overrides.items():
            node = doc
            parts = key.split(".")
            for part in parts[:-1]:
                if node is doc and part == "timing" and node.get(part) is None:
                    node[part] = {}  # `timing.seed` etc. on a config without a timing section
                if not isinstance(node.get(part), dict):
                    raise ConfigError(f"{self.path}: {key}: no such config section")
                node = node[part]
            node[parts[-1]] = value
        return from_mapping(doc, self.path, base_dir=self.base_dir)


def seconds_to_ns(value: float, where: str) -> int:
    """Seconds -> integer ns; a value that is not a whole number of ns is an error (only the float
    representation error of the decimal the user wrote is absorbed, a few ulps of value * 1e9)."""
    ns = value * 1e9
    if not math.isfinite(ns):
        raise ConfigError(f"{where}: expected a finite number of seconds, got {value!r}")
    r = round(ns)
    if abs(ns - r) > max(1e-3, 4 * math.ulp(ns)):
        raise ConfigError(f"{where}: {value} s is not a whole number of nanoseconds")
    return int(r)


def broadcast(v: Any, n: int, where: str) -> list[float]:
    if isinstance(v, list):
        if len(v) != n:
            raise ConfigError(f"{where}: expected {n} values (one per joint), got {len(v)}")
        return [float(x) for x in v]
    return [float(v)] * n


def _parameter(v: Any, where: str) -> Parameter:
    if isinstance(v, bool):
        raise ConfigError(f"{where}: expected a number or {{real, nominal, range}}, got a boolean")
    if isinstance(v, int | float):
        x = float(v)
        if not math.isfinite(x):
            raise ConfigError(f"{where}: expected a finite number")
        return Parameter(x, x, x, x)
    spec = F(
        "map",
        children={
            "real": F("float"),
            "nominal": F("float"),
            "range": F("floats", length=2),
        },
    )
    d = validate(v, spec, where)
    lo, hi = d["range"]
    if lo > hi:
        raise ConfigError(f"{where}.range: min {lo} is above max {hi}")
    for key in ("real", "nominal"):
        if not lo <= d[key] <= hi:
            raise ConfigError(f"{where}.{key}: {d[key]} lies outside range [{lo}, {hi}]")
    return Parameter(d["real"], d["nominal"], lo, hi)


def resolve_path(path: str | Path) -> Path:
    """A config path as given, or the name of a shipped example (`ch5_fig5_4`, `examples/ch5_fig5_4.yaml`)."""
    p = Path(path)
    if p.exists():
        return p
    name = p.name if p.suffix else p.name + ".yaml"
    shipped = resources.files("hil") / "examples" / name
    if shipped.is_file():
        return Path(str(shipped))
    raise ConfigError(f"{path}: no such file (and no shipped example of that name; see `hil examples`)")


def shipped_examples() -> list[str]:
    d = resources.files("hil") / "examples"
    return sorted(p.name for p in d.iterdir() if p.name.endswith(".yaml"))


class _StrictLoader(yaml.SafeLoader):
    """safe_load that refuses a key given twice in one mapping (YAML says keys are unique; PyYAML keeps the last)."""


def _no_duplicates(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    seen: dict[Any, yaml.Node] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            m = key_node.start_mark
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r} (first given on line "
                                                    f"{seen[key].start_mark.line + 1})", m)  # fmt: skip
        seen[key] = key_node
    return loader.construct_mapping(node, deep=deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _no_duplicates)


def read_yaml(path: str | Path, shown: str | Path | None = None) -> Any:
    """Parse a YAML file strictly (UTF-8, no duplicate keys); every problem is one ConfigError line."""
    shown = path if shown is None else shown
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except OSError as e:
        raise ConfigError(f"{shown}: cannot read: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{shown}: not UTF-8 text (byte {e.start}: {e.reason})") from None
    try:
        return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        what = "" if isinstance(e, yaml.constructor.ConstructorError) else "YAML syntax error: "
        raise ConfigError(f"{shown}{where}: {what}{problem}") from None


def load(path: str | Path) -> RunConfig:
    resolved = resolve_path(path)
    return from_mapping(read_yaml(resolved, path), str(path), base_dir=resolved.parent)


def from_mapping(doc: Any, path: str = "<config>", *, base_dir: str | Path | None = None) -> RunConfig:
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    raw = validate(doc, SCHEMA, path)
    where = lambda key: f"{path}: {key}"  # noqa: E731

    from plant_sim.models import get_model

    model = get_model(raw["arm"]["model"])
    n = model.n
    params_raw = raw["arm"]["parameters"]
    for key in params_raw:
        if key not in model.physical_names:
            raise ConfigError(
                f"{where('arm.parameters.' + key)}: unknown parameter for {model.name} (known: {', '.join(model.physical_names)})"
            )
    parameters = {}
    for key in model.physical_names:
        if key not in params_raw:
            raise ConfigError(f"{where('arm.parameters.' + key)}: missing required parameter of {model.name}")
        parameters[key] = _parameter(params_raw[key], where("arm.parameters." + key))

    for key in ("theta_max", "dtheta_max", "ddtheta_max"):
        broadcast(raw["arm"]["limits"][key], n, where("arm.limits." + key))
    for key in ("initial_error", "initial_velocity_error"):
        broadcast(raw["arm"][key], n, where("arm." + key))
    broadcast(raw["plant"]["viscous_friction"], n, where("plant.viscous_friction"))

    _check_trajectory(raw["trajectory"], n, raw["arm"]["model"], where)

    fw = raw["firmware"]
    scheme = fw["scheme"]
    for key in REGISTRY[scheme].required:
        if fw.get(key) is None:
            raise ConfigError(f"{where('firmware.' + key)}: missing required field for scheme {scheme}")
    lower_ns = seconds_to_ns(fw["period_s"], where("firmware.period_s"))
    upper_ratio = 1
    if REGISTRY[scheme].multirate:
        upper_ns = seconds_to_ns(fw["upper_period_s"], where("firmware.upper_period_s"))
        if upper_ns % lower_ns != 0:
            raise ConfigError(
                f"{where('firmware.upper_period_s')}: T_low = {fw['upper_period_s']} s is not a whole multiple "
                f"of T_high = firmware.period_s = {fw['period_s']} s"
            )
        upper_ratio = upper_ns // lower_ns
    elif fw.get("upper_period_s") is not None:
        raise ConfigError(f"{where('firmware.upper_period_s')}: only ch6_hierarchical has an upper loop")
    duration_ns = seconds_to_ns(raw["duration_s"], where("duration_s"))
    substep_ns = seconds_to_ns(raw["plant"]["substep_s"], where("plant.substep_s"))
    if substep_ns > lower_ns:
        raise ConfigError(f"{where('plant.substep_s')}: the integrator step must not exceed firmware.period_s")
    delay_ns = seconds_to_ns(fw["computation_delay_s"], where("firmware.computation_delay_s"))
    if delay_ns >= lower_ns:
        raise ConfigError(f"{where('firmware.computation_delay_s')}: must be shorter than firmware.period_s")

    cpr_raw = raw["sensors"]["encoder_counts_per_rev"]
    cpr_list = cpr_raw if isinstance(cpr_raw, list) else [cpr_raw] * n
    if len(cpr_list) != n:
        raise ConfigError(f"{where('sensors.encoder_counts_per_rev')}: expected {n} values, got {len(cpr_list)}")
    for i, c in enumerate(cpr_list):
        if isinstance(c, bool) or not isinstance(c, int) or c <= 0:
            raise ConfigError(f"{where('sensors.encoder_counts_per_rev')}[{i}]: expected a positive integer, got {c!r}")
    rated = broadcast(raw["actuators"]["rated_torque_nm"], n, where("actuators.rated_torque_nm"))
    unit = raw["actuators"]["torque_unit"]
    max_nm = raw["actuators"]["max_torque_nm"]
    max_nm_list = broadcast(max_nm, n, where("actuators.max_torque_nm")) if max_nm is not None else rated
    max_counts = [int(math.floor(m / (r * unit) + 1e-9)) for m, r in zip(max_nm_list, rated)]

    arm_raw = raw["arm"]
    lim = arm_raw["limits"]
    arm = ArmSection(
        model=model.name,
        parameters=parameters,
        limits=Limits(*(tuple(broadcast(lim[k], n, where("arm.limits." + k))) for k in ("theta_max", "dtheta_max", "ddtheta_max"))),
        initial_error=tuple(broadcast(arm_raw["initial_error"], n, where("arm.initial_error"))),
        initial_velocity_error=tuple(broadcast(arm_raw["initial_velocity_error"], n, where("arm.initial_velocity_error"))),
    )
    pl = raw["plant"]
    plant = PlantSection(pl["integrator"], substep_ns, tuple(broadcast(pl["viscous_friction"], n, where("plant.viscous_friction"))),
                         pl["record_decimation"])  # fmt: skip
    drives = DriveSection(tuple(cpr_list), tuple(rated), unit, tuple(max_counts))
    params = {k: v for k, v in fw.items() if k not in ("scheme", "period_s", "upper_period_s", "computation_delay_s")}
    firmware = FirmwareSection(scheme, lower_ns, upper_ratio, delay_ns, params)
    d = raw["design"]
    design = DesignSection(dict(d["overrides"]), dict(d["printed"]), d["samples"], d["accel_set"], d["seed"], d["state_set"])
    m = raw["metrics"]
    metrics = MetricsSection(seconds_to_ns(m["bound_after_s"], where("metrics.bound_after_s")), m["ripple_window_s"],
                             m["max_overrun_fraction"], m["max_missed_feedback_fraction"])
    if metrics.bound_after_ns >= duration_ns:
        raise ConfigError(f"{where('metrics.bound_after_s')}: {m['bound_after_s']} s leaves no samples to evaluate "
                          f"(duration_s is {raw['duration_s']} s)")  # fmt: skip
    b = raw["bus"]
    bus = BusSection(b["transport"], b["channel"], b["bitrate"], b["data_bitrate"], b["layout"], b["actuation"], dict(b["options"]),
                     b["recorder_rx_queue"], b["wire_accurate"])
    r = raw["run"]
    run = RunSection(r["mode"], r["trace"], r["fifo_priority"], tuple(r["cpus"]) if r["cpus"] is not None else None,
                     round(r["spin_us"] * 1000), r["feedback_timeout_fraction"], r["handshake_timeout_s"],
                     r["lockstep_timeout_s"], r["max_ticks"], r["max_log_mb"], r["trace_truth_decimation"])  # fmt: skip
    _check_physical(model, parameters, arm.limits, where)
    _check_representable(arm, drives, raw["bus"]["layout"], where)
    _check_reference_limits(raw["trajectory"], n, arm.limits, duration_ns, where)
    _check_run_size(n, duration_ns, lower_ns, substep_ns, pl["record_decimation"], run, where)
    if bus.channel is not None and bus.transport.lower() in PLAIN_CHANNEL_TRANSPORTS:
        _check_channel_name(bus.channel, where("bus.channel"))
    if bus.options:
        check_bus_options(bus.transport, bus.options, where("bus.options"))
    faults = parse_faults(raw["faults"], where("faults"))
    base = Path(base_dir) if base_dir is not None else Path(path).parent
    timing = parse_timing(raw["timing"], path, base_dir=base)
    return RunConfig(
        path=path,
        name=raw["name"] or Path(path).stem,
        n=n,
        duration_ns=duration_ns,
        arm=arm,
        trajectory={k: v for k, v in raw["trajectory"].items() if v is not None},
        plant=plant,
        drives=drives,
        firmware=firmware,
        design=design,
        metrics=metrics,
        bus=bus,
        run=run,
        faults=faults,
        raw=raw,
        timing=timing,
        base_dir=str(base),
    )


def _check_trajectory(t: dict, n: int, model: str, where) -> None:
    kind = t["type"]
    if t.get("omega") is None and t.get("period_s") is None:
        raise ConfigError(f"{where('trajectory.omega')}: give omega (rad/s) or period_s")
    if kind == "cosine":
        for key in ("offset", "amplitude"):
            if t.get(key) is None:
                raise ConfigError(f"{where('trajectory.' + key)}: missing required field for a cosine trajectory")
            if len(t[key]) != n:
                raise ConfigError(f"{where('trajectory.' + key)}: expected {n} values (one per joint), got {len(t[key])}")
        if t.get("phase") is not None and len(t["phase"]) != n:
            raise ConfigError(f"{where('trajectory.phase')}: expected {n} values, got {len(t['phase'])}")
    else:
        if model != "two_link_planar":
            raise ConfigError(f"{where('trajectory.type')}: {kind} needs the two_link_planar arm")
        for key in ("l1", "l2", "x0", "ax", "y0", "ay"):
            if t.get(key) is None:
                raise ConfigError(f"{where('trajectory.' + key)}: missing required field for {kind}")


# --- checks of the whole config (each one ConfigError line with file, key and value) -----------------------

_KIND_OF_PARAMETER = (("I", "inertia"), ("m", "mass"), ("l", "length"))


def _article(word: str) -> str:
    return ("an " if word[0] in "aeiou" else "a ") + word


def _parameter_kind(name: str) -> str:
    return next((kind for prefix, kind in _KIND_OF_PARAMETER if name.startswith(prefix)), "parameter")


def _check_physical(model, parameters: dict[str, Parameter], limits: Limits, where) -> None:
    """Every physical parameter of the arm models is a mass, an inertia or a length: positive (real,
    nominal and the whole range). Then M(q) positive definite: sampled over the joint range at the real
    and nominal parameters, the range's two ends and seeded random points of the parameter box."""
    import numpy as np

    for key, p in parameters.items():
        for what, v in (("real", p.real), ("nominal", p.nominal), ("range min", p.lo)):
            if not v > 0.0:
                sub = "" if p.lo == p.hi else ("." + what.split()[0])
                raise ConfigError(f"{where('arm.parameters.' + key + sub)}: {_article(_parameter_kind(key))} must be > 0, "
                                  f"got {what} {v:g}")  # fmt: skip
    rng = np.random.default_rng(12345)
    names = list(parameters)
    lo = np.array([parameters[k].lo for k in names])
    hi = np.array([parameters[k].hi for k in names])
    points = [("real", {k: p.real for k, p in parameters.items()}), ("nominal", {k: p.nominal for k, p in parameters.items()})]
    if np.any(hi > lo):
        points += [("range min", dict(zip(names, lo))), ("range max", dict(zip(names, hi)))]
        points += [("a point of the ranges", dict(zip(names, x))) for x in lo + (hi - lo) * rng.random((16, len(names)))]
    qmax = np.asarray(limits.theta_max)
    qs = np.vstack([np.zeros(model.n), qmax, -qmax, qmax * (2.0 * rng.random((61, model.n)) - 1.0)])
    for label, phys in points:
        phi = model.phi_from_physical(phys)
        Ms = np.asarray([model.mass_matrix(phi, list(q)) for q in qs], dtype=float)
        eig = np.linalg.eigvalsh(Ms).min(axis=1)
        bad = int(np.argmin(eig))
        if not eig[bad] > 0.0:
            q = ", ".join(f"{v:.3g}" for v in qs[bad])
            raise ConfigError(f"{where('arm.parameters')}: the inertia matrix M(q) of {model.name} is not positive "
                              f"definite at q = [{q}] rad with the {label} parameters (smallest eigenvalue "
                              f"{eig[bad]:.3g}): the parameters do not describe a physical arm")  # fmt: skip


def _check_representable(arm: ArmSection, drives: DriveSection, layout: str, where) -> None:
    """The counts a run can produce must fit the bus layout's widest fields (the codec's own width rule,
    `protocol.layout.pick_widths` + `Layout.build`): refused here, not as an error when the first frame is
    encoded (after the whole run, in `hil simulate`'s trace)."""
    from .protocol.layout import CIA_WIDTHS, VEL, CodecError, Layout, pick_widths, signed_bits
    from .protocol.layout import POS as POS_Q
    from .protocol.layout import TORQUE as TORQUE_Q

    if max(drives.max_torque_counts) < 1:
        raise ConfigError(f"{where('actuators.torque_unit')}: {drives.torque_unit:g} of the rated torque per count leaves "
                          f"no torque step below actuators.max_torque_nm (0 counts)")  # fmt: skip
    cpr = max(drives.counts_per_rev)
    # the same maxima as protocol.from_config.max_counts (which needs a RunConfig)
    pos = max(math.ceil(2.0 * t * c / (2 * math.pi)) + 1 for t, c in zip(arm.limits.theta_max, drives.counts_per_rev))
    vel = max(math.ceil(4.0 * v * c / (2 * math.pi)) + 1 for v, c in zip(arm.limits.dtheta_max, drives.counts_per_rev))
    torque = max(drives.max_torque_counts)
    checks = (
        (TORQUE_Q, "actuators.torque_unit", f"torque_unit {drives.torque_unit:g} makes actuators.max_torque_nm "
         f"{torque} counts", torque),
        (POS_Q, "sensors.encoder_counts_per_rev", f"{cpr} counts/rev over twice arm.limits.theta_max "
         f"{max(arm.limits.theta_max):g} rad is {pos} counts", pos),
        (VEL, "sensors.encoder_counts_per_rev", f"{cpr} counts/rev at 4 x arm.limits.dtheta_max "
         f"{max(arm.limits.dtheta_max):g} rad/s is {vel} counts/s", vel),
    )  # fmt: skip
    for quantity, key, text, counts in checks:
        bits = signed_bits(counts)
        widest = 64 if layout == "packed" else max(CIA_WIDTHS[quantity])
        if bits > widest:
            raise ConfigError(f"{where(key)}: {text}, which needs {bits} bits: more than the {widest}-bit field of "
                              f"bus.layout {layout} (a coarser resolution fits)")  # fmt: skip
    try:  # the rule above is the codec's; anything else it refuses is still one line
        Layout.build(len(arm.limits.theta_max), layout, **pick_widths(pos, vel, torque, layout=layout))
    except CodecError as e:
        raise ConfigError(f"{where('bus.layout')}: {layout}: {e}") from None


_REFERENCE_SAMPLES = 4001


def _check_reference_limits(spec: dict, n: int, limits: Limits, duration_ns: int, where) -> None:
    """The reference theta_d, dtheta_d, ddtheta_d over the run must stay within arm.limits: the design's
    worst cases are taken over that box, so a reference outside it is a run no bound speaks about.
    Sampled on a grid over one period of the (periodic) reference, or the duration if shorter."""
    from firmware_model import trajectory as trj

    t = {k: v for k, v in spec.items() if v is not None}
    try:
        traj = trj.build(t, n)
        omega = t.get("omega") or 2.0 * math.pi / float(t["period_s"])
        span = min(duration_ns * 1e-9, 2.0 * math.pi / omega)
        worst = [[(0.0, 0.0)] * n for _ in range(3)]  # per quantity, per joint: (|value|, t)
        for i in range(_REFERENCE_SAMPLES):
            ti = span * i / (_REFERENCE_SAMPLES - 1)
            for qi, vals in enumerate(traj.eval(ti)):
                for j, v in enumerate(vals):
                    if not math.isfinite(v):
                        raise ValueError(f"the reference is not finite at t = {ti:.6g} s")
                    if abs(v) > worst[qi][j][0]:
                        worst[qi][j] = (abs(v), ti)
    except (ValueError, ZeroDivisionError, ArithmeticError) as e:
        raise ConfigError(f"{where('trajectory')}: {e}") from None
    for qi, (key, sym, unit) in enumerate((("theta_max", "theta", "rad"), ("dtheta_max", "dtheta", "rad/s"),
                                           ("ddtheta_max", "ddtheta", "rad/s^2"))):  # fmt: skip
        lim = getattr(limits, key)
        for j in range(n):
            v, ti = worst[qi][j]
            if v > lim[j] * (1.0 + 1e-9):
                raise ConfigError(f"{where('trajectory')}: the reference reaches |{sym}_d{j + 1}| = {v:.6g} {unit} at "
                                  f"t = {ti:.6g} s, beyond arm.limits.{key} = {lim[j]:.6g}")  # fmt: skip


#: in-memory cost of the logs at their peak (the time series being built from them): measured with
#: tracemalloc on `hil simulate` of ch5_fig5_4 (2 joints) and ch6_case_ii (3 joints), 1 s and 2 s runs
#: after a warm-up run, record_decimation 1 and 50 (tools/bench/bench_log_estimate.py): 140 / 152 B per
#: recorded integrator step and 2.65 / 2.43 kB per tick (the firmware's samples and internals, the
#: plant's instants): the slopes between the 1 s and 2 s runs; modelled as 80 + 40 n B per step and
#: 2000 + 400 n B per tick (1.06-1.32x the slopes; a short run's peak has ~0.7 MB more that does not grow)
_TRUTH_ROW_BYTES = (80, 40)
_TICK_BYTES = (2000, 400)


def log_bytes_estimate(n: int, ticks: int, truth_rows: int) -> int:
    """Estimated bytes of a run's in-memory logs (n joints, ticks, recorded integrator steps)."""
    base, per_joint = _TRUTH_ROW_BYTES
    tick_base, tick_per_joint = _TICK_BYTES
    return truth_rows * (base + per_joint * n) + ticks * (tick_base + tick_per_joint * n)


def _check_run_size(n: int, duration_ns: int, lower_ns: int, substep_ns: int, decimation: int, run: RunSection,
                    where) -> None:  # fmt: skip
    """Refuse a run that would never end or not fit in memory, before it starts, with the numbers."""
    ticks = -(-duration_ns // lower_ns)
    if ticks > run.max_ticks:
        raise ConfigError(f"{where('duration_s')}: {duration_ns * 1e-9:g} s at firmware.period_s = {lower_ns * 1e-9:g} s "
                          f"is {ticks:.3g} ticks, more than run.max_ticks = {run.max_ticks:.3g} (raise it if you "
                          f"mean it)")  # fmt: skip
    steps = -(-duration_ns // substep_ns) + ticks  # sub-steps, plus the splits at sample / actuation instants
    rows = steps // decimation + 1
    mb = log_bytes_estimate(n, ticks, rows) / 1e6
    if mb > run.max_log_mb:
        raise ConfigError(f"{where('duration_s')}: {duration_ns * 1e-9:g} s is {ticks:.3g} ticks and {rows:.3g} recorded "
                          f"integrator steps (plant.substep_s = {substep_ns * 1e-9:g} s, plant.record_decimation = "
                          f"{decimation}): about {mb:.3g} MB of logs, more than run.max_log_mb = {run.max_log_mb:g} "
                          f"(raise plant.record_decimation, shorten the run or raise the limit)")  # fmt: skip


#: transports whose channel is a plain name (local bus sockets; SocketCAN network devices)
PLAIN_CHANNEL_TRANSPORTS = ("local", "hil_local", "socketcan", "auto")


def _check_channel_name(channel: str, where: str) -> None:
    from .transports import TransportError, check_channel

    try:
        check_channel(channel)
    except TransportError as e:
        raise ConfigError(f"{where}: {e}") from None


#: options every node sets itself: a config must not give them
_RESERVED_BUS_OPTIONS = ("channel", "interface", "bustype", "fd", "self", "kwargs", "args", "config_context", "context")


def bus_option_names(transport: str) -> set[str] | None:
    """The keyword options `can.Bus` of this transport accepts (from its class signature), None where unknowable
    (an interface whose module does not import here)."""
    import importlib
    import inspect

    import can

    t = transport.lower()
    if t == "auto":  # local or socketcan, decided when the run starts: what neither takes is certainly unused
        return (bus_option_names("local") or set()) | (bus_option_names("socketcan") or set())
    if t in ("local", "hil_local"):
        from .transports.localbus import LocalBus as cls
    elif t == "socketcan":
        from can.interfaces.socketcan import SocketcanBus as cls
    else:
        backend = can.interfaces.BACKENDS.get(t)
        if backend is None:
            return None
        try:
            cls = getattr(importlib.import_module(backend[0]), backend[1])
        except Exception:  # noqa: BLE001 - a driver missing here: the interface checks its options itself
            return None
    names = {"can_filters"}  # BusABC's own
    for name, p in inspect.signature(cls.__init__).parameters.items():
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
            names.add(name)
    return names - set(_RESERVED_BUS_OPTIONS)


def check_bus_options(transport: str, options: dict[str, Any], where: str) -> None:
    """Unknown or reserved `bus.options` keys: one line (python-can would silently ignore most of them)."""
    for key in options:
        if key in _RESERVED_BUS_OPTIONS:
            raise ConfigError(f"{where}.{key}: set by the nodes themselves (bus.channel / bus.transport / "
                              f"bus.layout), not an option")  # fmt: skip
    known = bus_option_names(transport)
    if known is None:
        return
    for key, value in options.items():
        if key not in known:
            raise ConfigError(f"{where}.{key}: not an option of the {transport} transport (value {value!r}; "
                              f"it accepts: {', '.join(sorted(known)) or 'none'})")  # fmt: skip


def dump(cfg: RunConfig) -> str:
    return yaml.safe_dump(cfg.raw, sort_keys=False)
