"""Results of a run: the typed logs the two nodes produce, the time series and the summary built from them.

`PlantLog` and `FirmwareLog` cross process boundaries as versioned NPZ files (`save` / `load`: arrays
and scalars only, never pickle); the in-process runner passes them directly. The bus nodes do not keep
their samples in memory: they append them while the run goes to a `Spool` (a directory of append-only
column files with a JSON header, no pickle) and at the end write a footer NPZ holding only the scalars
and the spool's name (`save_spooled`); `load` reads either kind back. `timeseries()` and
`summary_of()` are the one place that turns logs into `timeseries.npz` / `summary.json`, for
`hil simulate`, `hil run` and `hil twin` alike.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .config import RunConfig, dump
from .errors import HilError
from .metrics import summarize
from .nodes import TELEMETRY_KEYS, FirmwareCore, GroundTruth, PlantCore

LOG_FORMAT = 1  # an NPZ with every field
SPOOLED_FORMAT = 2  # an NPZ footer with the scalars; the arrays in the spool directory it names
SPOOL_FORMAT = 1
SPOOL_HEADER = "header.json"
JSON_FIELDS = ("anomalies", "timing_model")  # dict fields stored as one JSON string
DICT_FIELDS = ("telemetry", "schedule")  # dict fields stored as one array per key ("field.key")


def _i64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.int64)


def _str(x) -> np.ndarray:
    return np.asarray(x, dtype=np.str_)  # unicode, never object: NPZ without pickle


def anomaly_events(P: PlantLog, F: FirmwareLog) -> list[dict[str, Any]]:
    """The nodes' ignored-frame events as `/run/event` messages (`t_ns`: their schedule time), time-ordered;
    one more per node whose count exceeds what it kept."""
    out: list[dict[str, Any]] = []
    for source, log in (("plant", P), ("firmware", F)):
        for t, kind, cid in zip(log.event_t_ns.tolist(), log.event_kind.tolist(), log.event_cob_id.tolist()):
            out.append({"t_ns": int(t), "level": "warning", "source": source, "kind": str(kind), "cob_id": int(cid),
                        "text": f"{source}: {_kind_text(str(kind))}: frame 0x{int(cid):03X} at t = {int(t) * 1e-9:.6f} s"})  # fmt: skip
        total = sum(log.anomalies.values())
        if total > len(log.event_t_ns):
            counts = ", ".join(f"{k} {v}" for k, v in sorted(log.anomalies.items()))
            out.append({"t_ns": int(log.event_t_ns[-1]) if len(log.event_t_ns) else 0, "level": "warning", "source": source,
                        "text": f"{source}: {total} frames ignored ({counts}); only the first {len(log.event_t_ns)} are "
                                f"events"})  # fmt: skip
    out.sort(key=lambda e: e["t_ns"])
    return out


_KIND_TEXTS = {
    "wrong_length": "ignored a frame of the wrong length (a CANopen drive answers EMCY 0x8210)",
    "unknown_id": "ignored a frame of an id it does not use",
    "extended_id": "ignored an extended-id frame",
    "duplicate_pdo": "a second PDO of one id in one period (a TPDO: ignored; an RPDO: latched, the last one wins)",
    "incomplete_command": "dropped an incomplete RPDO set at the next SYNC",
    "foreign_nmt": "saw an NMT command it did not send",
    "nmt_stop_early": "obeyed an NMT stop before the run's last sample (not the firmware's end-of-run stop)",
    "drive_stopped": "a drive reported NMT state stopped during the run",
    "time_backwards": "ignored a TIME frame going backwards (another run's?)",
    "unanswered_sync": "wrote off a TPDO that never answered its SYNC (periods of late-only answers: a frame lost on the way)",
}


def _kind_text(kind: str) -> str:
    return _KIND_TEXTS.get(kind, kind.replace("_", " "))


@dataclass
class PlantLog:
    """What the plant saw and did. Ground truth at every recorded integrator step; wall-clock stamps
    (CLOCK_MONOTONIC ns) of SYNC arrivals and torque applications for the latency statistics."""

    t_ns: np.ndarray  # (m,) int64
    q: np.ndarray  # (m, n)
    dq: np.ndarray
    u: np.ndarray  # applied torque, N m
    sync_rx_mono: np.ndarray = field(default_factory=lambda: _i64([]))
    apply_mono: np.ndarray = field(default_factory=lambda: _i64([]))
    frames_in: int = 0
    anomalies: dict[str, int] = field(default_factory=dict)  # frames ignored, by kind
    # the first of them (common.MAX_ANOMALY_EVENTS) with their schedule time and id: the trace's events
    event_t_ns: np.ndarray = field(default_factory=lambda: _i64([]))
    event_kind: np.ndarray = field(default_factory=lambda: _str([]))
    event_cob_id: np.ndarray = field(default_factory=lambda: _i64([]))
    # bus runs: plant time (ns since the run's origin) of each sample (SYNC) and torque application, with
    # their position in the plant's sequence of events (hil twin replays them)
    sample_t_ns: np.ndarray = field(default_factory=lambda: _i64([]))
    sample_seq: np.ndarray = field(default_factory=lambda: _i64([]))
    applied_t_ns: np.ndarray = field(default_factory=lambda: _i64([]))
    applied_seq: np.ndarray = field(default_factory=lambda: _i64([]))

    @classmethod
    def of(cls, truth: GroundTruth, **kw) -> PlantLog:
        n = truth.n  # q, dq, u are flat, n per sample
        return cls(_i64(truth.t_ns), np.asarray(truth.q, dtype=float).reshape(-1, n),
                   np.asarray(truth.dq, dtype=float).reshape(-1, n), np.asarray(truth.u, dtype=float).reshape(-1, n), **kw)  # fmt: skip


@dataclass
class FirmwareLog:
    """The firmware's samples (counts in, counts out, controller internals) and its loop timing."""

    k: np.ndarray  # (k,) tick index of each computed sample
    t_ns: np.ndarray  # (k,) its sample instant
    pos: np.ndarray  # (k, n) int64 encoder counts
    vel: np.ndarray
    cmd: np.ndarray  # (k, n) int64 torque counts
    telemetry: dict[str, np.ndarray]  # TELEMETRY_KEYS present in every sample
    ticks_planned: int = 0
    tick_k: np.ndarray = field(default_factory=lambda: _i64([]))  # executed ticks (SYNC sent)
    sync_tx_mono: np.ndarray = field(default_factory=lambda: _i64([]))
    lateness_ns: np.ndarray = field(default_factory=lambda: _i64([]))  # real time only
    computed_k: np.ndarray = field(default_factory=lambda: _i64([]))
    compute_lower_ns: np.ndarray = field(default_factory=lambda: _i64([]))
    compute_upper_ns: np.ndarray = field(default_factory=lambda: _i64([]))
    overruns: int = 0
    missed_feedback: int = 0
    stale_feedback: int = 0
    anomalies: dict[str, int] = field(default_factory=dict)  # frames ignored, by kind
    event_t_ns: np.ndarray = field(default_factory=lambda: _i64([]))  # as PlantLog's
    event_kind: np.ndarray = field(default_factory=lambda: _str([]))
    event_cob_id: np.ndarray = field(default_factory=lambda: _i64([]))
    # virtual time with timing models (hil.schedule.Timeline): per-tick modelled instants, and the facts
    # of the model (summary["timing_model"]); empty without a timing section
    schedule: dict[str, np.ndarray] = field(default_factory=dict)
    timing_model: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, core: FirmwareCore, **kw) -> FirmwareLog:
        n = len(core.actuators)
        tel = core.log_telemetry
        telemetry = {}
        for key in TELEMETRY_KEYS:
            vals = [d.get(key) for d in tel]
            if vals and all(v is not None for v in vals):
                telemetry[key] = np.asarray(vals, dtype=float)
        return cls(_i64(core.log_k), _i64(core.log_t), _i64(core.log_pos).reshape(-1, n), _i64(core.log_vel).reshape(-1, n),
                   _i64(core.log_cmd).reshape(-1, n), telemetry, **kw)  # fmt: skip

    def torque_digest(self) -> str:
        return torque_digest(self.cmd)


def torque_digest(commands) -> str:
    """sha256 of the torque-count sequence: equal digests = bit-identical command histories."""
    h = hashlib.sha256()
    for row in commands:
        h.update(np.asarray(row, dtype=np.int64).tobytes())
    return h.hexdigest()


# --- the process boundary: versioned NPZ ------------------------------------------------------------------


def save(path: Path, log: PlantLog | FirmwareLog) -> None:
    """Write atomically (a reader never sees half a log)."""
    arrays: dict[str, Any] = {"_format": np.asarray(LOG_FORMAT), "_kind": np.asarray(type(log).__name__)}
    for f in dataclasses.fields(log):
        v = getattr(log, f.name)
        if isinstance(v, dict):
            if f.name in JSON_FIELDS:
                arrays[f.name] = np.asarray(json.dumps(v, default=_json_default))
            else:  # DICT_FIELDS
                for k, a in v.items():
                    arrays[f"{f.name}.{k}"] = a
        else:
            arrays[f.name] = np.asarray(v)
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def load(path: Path, kind: type) -> Any:
    try:
        with np.load(path, allow_pickle=False) as z:
            fmt = int(z["_format"])
            if fmt not in (LOG_FORMAT, SPOOLED_FORMAT) or str(z["_kind"]) != kind.__name__:
                raise HilError(f"{path}: a {str(z['_kind'])} log of format {fmt}, expected {kind.__name__} "
                               f"format {LOG_FORMAT} or {SPOOLED_FORMAT}")  # fmt: skip
            arrays: dict[str, np.ndarray] = {k: z[k] for k in z.files}
        if fmt == SPOOLED_FORMAT:
            spooled = read_spool(path.parent / str(arrays.pop("_spool")), kind.__name__)
            arrays.update({k: v for k, v in spooled.items() if k not in arrays})
        kw: dict[str, Any] = {}
        for f in dataclasses.fields(kind):
            if f.name in JSON_FIELDS:
                kw[f.name] = json.loads(str(arrays[f.name])) if f.name in arrays else {}
            elif f.name == "telemetry":  # a key missing from some samples is no column (as FirmwareLog.of)
                rows = len(arrays["k"]) if "k" in arrays else None
                kw["telemetry"] = {k.split(".", 1)[1]: v for k, v in arrays.items()
                                   if k.startswith("telemetry.") and (rows is None or len(v) == rows)}  # fmt: skip
            elif f.name in DICT_FIELDS:
                kw[f.name] = {k.split(".", 1)[1]: v for k, v in arrays.items() if k.startswith(f.name + ".")}
            elif f.name in arrays:
                a = arrays[f.name]
                kw[f.name] = a.item() if a.ndim == 0 else a
        return kind(**kw)
    except (OSError, ValueError, KeyError) as e:
        raise HilError(f"{path}: unreadable node log: {e}") from None


class Spool:
    """The array fields of one node log, appended while the run goes, so a node's memory stays flat:

        DIR/header.json   {"format": 1, "kind": "PlantLog", "fields": {name: {"dtype": "<i8", "width": 0}}}
        DIR/<name>.bin    the rows of one field, raw little-endian, appended (width 0: scalars per row)

    Plain data only (no pickle). A field may be declared late (`append` declares it, `sync` writes the
    header: once per chunk, not once per new field: a header rewrite costs 1-4 ms on a loaded VM, and a
    node's first chunk declares some twenty fields inside its control loop); a reader takes whole rows
    only, so a file cut by a killed writer loses at most its last partial row (and a field declared after
    the last `sync`). `append` is one os.write per field (page cache: tens of microseconds for a chunk),
    never a flush to disk."""

    def __init__(self, directory: str | Path, kind: str) -> None:
        self.dir = Path(directory)
        self.kind = kind
        if self.dir.exists():
            for p in self.dir.iterdir():  # a stale spool of an earlier run in the same output directory
                p.unlink()
        self.dir.mkdir(parents=True, exist_ok=True)
        self.fields: dict[str, dict[str, Any]] = {}
        self._fds: dict[str, int] = {}
        self.rows: dict[str, int] = {}
        self.closed = False
        self._dirty = False
        self._write_header()

    def _write_header(self) -> None:
        tmp = self.dir / f".{SPOOL_HEADER}.tmp"
        tmp.write_text(json.dumps({"format": SPOOL_FORMAT, "kind": self.kind, "fields": self.fields}))
        os.replace(tmp, self.dir / SPOOL_HEADER)

    def append(self, name: str, values, dtype) -> None:
        if self.closed:
            raise ValueError(f"{self.dir}: the spool is closed")
        a = np.ascontiguousarray(values, dtype=np.dtype(dtype).newbyteorder("<"))
        fd = self._fds.get(name)
        if fd is None:
            self.fields[name] = {"dtype": a.dtype.str, "width": int(a.shape[1]) if a.ndim == 2 else 0}
            self._dirty = True  # the header is written by sync() (the end of the chunk) or close()
            fd = self._fds[name] = os.open(self.dir / f"{name}.bin", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            self.rows[name] = 0
        if a.size:
            os.write(fd, a.tobytes())
        self.rows[name] += a.shape[0] if a.ndim else 1

    def sync(self) -> None:
        """Write the header if fields were declared since the last time (the end of each chunk)."""
        if self._dirty:
            self._dirty = False
            self._write_header()

    def close(self) -> None:
        self.sync()
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()
        self.closed = True


def read_spool(directory: str | Path, kind: str | None = None) -> dict[str, np.ndarray]:
    """The fields of a spool (whole rows only). Fields that were not appended on every chunk of their
    group are the caller's business (the logs declare every field at the first chunk)."""
    d = Path(directory)
    head = json.loads((d / SPOOL_HEADER).read_text())
    if head.get("format") != SPOOL_FORMAT or (kind is not None and head.get("kind") != kind):
        raise ValueError(f"{d}: a {head.get('kind')} spool of format {head.get('format')}, expected {kind} format {SPOOL_FORMAT}")
    out = {}
    for name, spec in head["fields"].items():
        dt = np.dtype(spec["dtype"])
        w = int(spec["width"])
        raw = np.fromfile(d / f"{name}.bin", dtype=np.uint8)
        row = dt.itemsize * max(w, 1)
        a = raw[: raw.size - raw.size % row].view(dt)
        out[name] = (a.reshape(-1, w) if w else a).astype(dt.newbyteorder("="))
    return out


# The fields a node appends to its spool together, once per chunk (hil.recording.live PlantStream.flush /
# FirmwareStream.flush, filled by hil.runtime.plant_node / firmware_node): equal-length rows in every chunk,
# so a spool cut by a killed writer is trimmed to each group's shortest member. "telemetry.*" joins the samples
# group where a column is there (a key missing from some samples is no column, as FirmwareLog.of).
_SAMPLES = ("k", "t_ns", "pos", "vel", "cmd")
RECOVERY_GROUPS: dict[str, dict[str, tuple[tuple[str, ...], ...]]] = {
    "PlantLog": {"any": (("t_ns", "q", "dq", "u"), ("sync_rx_mono",), ("apply_mono",), ("sample_t_ns", "sample_seq"),
                         ("applied_t_ns", "applied_seq"))},
    # ticks: real time appends tick_k and lateness_ns at every tick, sync_tx_mono unless the tick was silenced
    # (a fault); lockstep appends tick_k and sync_tx_mono at every tick, never lateness_ns
    "FirmwareLog": {"realtime": (_SAMPLES, ("tick_k", "lateness_ns"), ("sync_tx_mono",), ("computed_k", "compute_lower_ns"),
                                 ("compute_upper_ns",)),
                    "lockstep": (_SAMPLES, ("tick_k", "sync_tx_mono"), ("lateness_ns",), ("computed_k", "compute_lower_ns"),
                                 ("compute_upper_ns",))},
}  # fmt: skip
# (field, bound): at most as many rows as bound (a SYNC is sent at an executed tick; the upper loop runs at a
# computed tick)
RECOVERY_BOUNDS = {"PlantLog": (), "FirmwareLog": (("sync_tx_mono", "tick_k"), ("compute_upper_ns", "computed_k"))}


def footer_fields(kind: type) -> list[str]:
    """The fields of a spooled log its footer holds (counts, anomalies, events, ...): what a log recovered
    from its spool alone (`recover_spooled`) does not know, left at their defaults."""
    spooled = {f for group in next(iter(RECOVERY_GROUPS[kind.__name__].values())) for f in group}
    return [f.name for f in dataclasses.fields(kind) if f.name not in spooled and f.name != "telemetry"]


def recover_spooled(directory: str | Path, kind: type, mode: str | None = None) -> Any:
    """The log of a node that died before writing its footer, from its spool alone: whole rows only, each
    group of fields appended together (RECOVERY_GROUPS) trimmed to its shortest member, so every field is a
    prefix of what was appended and a group's fields have equal lengths; a telemetry column shorter than the
    samples is left out. The footer's fields (`footer_fields`: counts, anomalies, events) are unknown and
    stay at their defaults. mode: "realtime" or "lockstep" (which tick fields go together); None: real time
    where the spool has lateness rows. HilError where the spool is missing or unreadable."""
    d = Path(directory)
    name = kind.__name__
    try:
        arrays = read_spool(d, name)
    except (OSError, ValueError, KeyError, TypeError) as e:  # json errors are ValueErrors
        raise HilError(f"{d}: no readable {name} spool ({e})") from None
    groups = RECOVERY_GROUPS[name]
    if mode is None:
        mode = "realtime" if arrays.get("lateness_ns", np.zeros(0)).size else "lockstep"
    if mode not in groups:
        mode = "any"
    required = [f.name for f in dataclasses.fields(kind)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING and f.name != "telemetry"]  # fmt: skip
    missing = [f for f in required if f not in arrays]
    if missing:
        raise HilError(f"{d}: the {name} spool has no field {', '.join(missing)} (the node died before its first chunk)")
    out: dict[str, np.ndarray] = {}
    telemetry: dict[str, np.ndarray] = {}
    for group in groups[mode]:
        present = [f for f in group if f in arrays]
        if not present:
            continue
        rows = min(len(arrays[f]) for f in present)
        out.update({f: arrays[f][:rows] for f in present})
        if group == _SAMPLES:
            telemetry = {key.split(".", 1)[1]: a[:rows] for key, a in arrays.items()
                         if key.startswith("telemetry.") and len(a) >= rows}  # fmt: skip
    for f, bound in RECOVERY_BOUNDS[name]:
        if f in out and bound in out:
            out[f] = out[f][: len(out[bound])]
    if name == "FirmwareLog":
        return kind(**out, telemetry=telemetry)
    return kind(**out)


def save_spooled(path: Path, kind: type, spool: Spool, scalars: dict[str, Any]) -> None:
    """The footer of a spooled log: format, kind, the spool's name (relative to path) and the scalar fields
    (counts, anomalies). Atomic, like `save`."""
    spool.close()
    arrays: dict[str, Any] = {"_format": np.asarray(SPOOLED_FORMAT), "_kind": np.asarray(kind.__name__),
                              "_spool": np.asarray(os.path.relpath(spool.dir, path.parent))}  # fmt: skip
    for k, v in scalars.items():
        if k in JSON_FIELDS:
            arrays[k] = np.asarray(json.dumps(v, default=_json_default))
        elif k in DICT_FIELDS:
            arrays.update({f"{k}.{key}": np.asarray(a) for key, a in v.items()})
        else:
            arrays[k] = np.asarray(v)
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


# --- time series and summary ------------------------------------------------------------------------------


def plant_log_of(plant: PlantCore) -> PlantLog:
    return PlantLog.of(plant.truth)


class TruthSeries:
    """The reference and error columns of ground-truth samples (row by row, so any split of the samples into
    chunks gives the same numbers: the live trace of a bus run equals `timeseries`)."""

    def __init__(self, cfg: RunConfig) -> None:
        from .compose import scheme_of, trajectory_of

        self.traj = trajectory_of(cfg)
        self.n = cfg.n
        self.lam = cfg.firmware.get("lam", 1.0)
        self.error_norm = scheme_of(cfg).error_norm

    # rows evaluated at once: the reference's temporaries (Python lists, ~0.4 KB a row, for a trajectory
    # without an array form) and the error temporaries exist for one block only (64k-row blocks and
    # whole-array errors were 80 MiB of a 60 s real-time run's end)
    BLOCK = 1 << 13

    def __call__(self, t: np.ndarray, q: np.ndarray, dq: np.ndarray) -> dict[str, np.ndarray]:
        m = len(t)
        qd = np.empty((m, self.n), dtype=float)
        dqd = np.empty((m, self.n), dtype=float)
        en = np.empty(m, dtype=float)
        evn = np.empty(m, dtype=float)
        many = self.traj.eval_many  # eval's numbers bit for bit, over arrays where the trajectory has the form
        for lo in range(0, m, self.BLOCK):
            hi = min(m, lo + self.BLOCK)
            qd[lo:hi], dqd[lo:hi], _ = many(t[lo:hi] * 1e-9)
            de = dq[lo:hi] - dqd[lo:hi]
            en[lo:hi] = self.error_norm(q[lo:hi] - qd[lo:hi], de, self.lam)
            evn[lo:hi] = np.linalg.norm(de, axis=1)
        return {"q_d": qd, "dq_d": dqd, "error_norm": en, "error_velocity_norm": evn}


def timeseries(cfg: RunConfig, P: PlantLog, F: FirmwareLog) -> dict[str, np.ndarray]:
    from .compose import actuators_of

    t = P.t_ns
    n = cfg.n
    ref = TruthSeries(cfg)(t, P.q, P.dq)
    out = {
        "t_ns": t,
        "q": P.q,
        "dq": P.dq,
        "q_d": ref["q_d"],
        "dq_d": ref["dq_d"],
        "u_applied": P.u,
        "error_norm": ref["error_norm"],
        "error_velocity_norm": ref["error_velocity_norm"],
        "fw_k": F.k,
        "fw_t_ns": F.t_ns,
        "pos_counts": F.pos,
        "vel_counts": F.vel,
        "torque_counts": F.cmd,
    }
    acts = actuators_of(cfg)
    u = out["u_command"] = np.empty((len(F.cmd), n), dtype=float)
    for lo in range(0, len(F.cmd), TruthSeries.BLOCK):  # a block of rows as Python floats at a time
        rows = F.cmd[lo : lo + TruthSeries.BLOCK].tolist()
        u[lo : lo + len(rows)] = np.asarray([[a.to_nm(int(c)) for a, c in zip(acts, row)] for row in rows],
                                            dtype=float).reshape(-1, n)  # fmt: skip
    for key, vals in F.telemetry.items():
        out["fw_" + key] = vals
    for key, vals in F.schedule.items():  # the modelled instants per tick (timing models on)
        out["tick_" + key] = vals
    return out


def summary_of(cfg: RunConfig, ts: dict[str, np.ndarray], design, F: FirmwareLog,
               duration_ns: int | None = None) -> dict[str, Any]:  # fmt: skip
    """duration_ns: what was actually run (an interrupted bus run), default the configured duration."""
    b = design.bound
    s = summarize(
        truth_t_ns=ts["t_ns"],
        error_norm=ts["error_norm"],
        error_velocity_norm=ts["error_velocity_norm"],
        fw_t_ns=ts["fw_t_ns"],
        u_applied=ts["u_command"],
        switching_gain=ts.get("fw_switching_gain", np.zeros(0)),
        duration_s=(cfg.duration_ns if duration_ns is None else duration_ns) * 1e-9,
        bound=dataclasses.asdict(b),
        bound_after_s=cfg.metrics.bound_after_ns * 1e-9,
        ripple_window_s=cfg.metrics.ripple_window_s,
    )
    s.update(
        {
            "config": cfg.name,
            "scheme": cfg.scheme,
            "samples": int(len(ts["fw_t_ns"])),
            "torque_sequence_sha256": F.torque_digest(),
            "software_version": __version__,
            "design": design.table.to_dict(),
        }
    )
    if F.timing_model:  # the seeded timing models of `timing:` (parameters, seed, counters, wire)
        s["timing_model"] = {k: v for k, v in F.timing_model.items() if k != "timing"}
    return s


def finalize(summary: dict[str, Any], cfg: RunConfig) -> dict[str, Any]:
    """Stamp the verdict, once every section (run, timing, bus) is in."""
    from .verdict import stamp

    return stamp(summary, cfg)


def write_outputs(out_dir: Path, cfg: RunConfig, ts: dict[str, np.ndarray], summary: dict[str, Any], fmt: str) -> list[Path]:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        written = []
        if fmt == "npz":
            p = out_dir / "timeseries.npz"
            # uncompressed: deflate took 0.21 s of a 1.8 s `hil simulate ch6_case_ii` for 3.6 instead of 6.0 MB
            # (the float columns hardly compress); np.load reads both
            save_npz(p, ts)
            written.append(p)
        else:
            written += write_csv(out_dir, ts)
        p = out_dir / "summary.json"
        p.write_text(json.dumps(summary, indent=2, allow_nan=False, default=_json_default) + "\n")
        written.append(p)
        p = out_dir / "config.resolved.yaml"
        p.write_text(dump(cfg))
        written.append(p)
    except OSError as e:
        raise HilError(f"cannot write the results to {out_dir}: {e.strerror or e}") from None
    return written


NPZ_WRITE_CHUNK = 1 << 20


def save_npz(path: Path, arrays: dict[str, Any]) -> None:
    """`np.savez(path, **arrays)`, the same members byte for byte, with a numeric C-contiguous array's data
    written from views a chunk at a time: np.savez copies each array whole (`tobytes`) into the zip, at the
    end of a bus run a copy of its largest column (the plant's q: ~0.2x the logs)."""
    import zipfile

    from numpy.lib import format as npy

    with zipfile.ZipFile(path, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, val in arrays.items():
            val = np.asanyarray(val)
            with zf.open(key + ".npy", "w", force_zip64=True) as fid:
                if type(val) is not np.ndarray or val.dtype.kind not in "biuf" or not val.flags.c_contiguous:
                    npy.write_array(fid, val, allow_pickle=True)
                    continue
                # the header write_array writes for these (format 1.0 fits any numeric array's header)
                npy.write_array_header_1_0(fid, npy.header_data_from_array_1_0(val))
                data = memoryview(val.reshape(-1).view(np.uint8))
                for lo in range(0, len(data), NPZ_WRITE_CHUNK):
                    fid.write(data[lo : lo + NPZ_WRITE_CHUNK])


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)


def write_csv(out_dir: Path, ts: dict[str, np.ndarray]) -> list[Path]:
    def columns(keys: list[str], time_key: str):
        names, cols = [time_key], [ts[time_key][:, None]]
        for k in keys:
            if k not in ts:
                continue
            a = ts[k]
            if a.ndim == 1:
                names.append(k)
                cols.append(a[:, None])
            else:
                names += [f"{k}_{j + 1}" for j in range(a.shape[1])]
                cols.append(a)
        return names, np.hstack([c.astype(float) if c.dtype.kind == "f" else c for c in cols])

    out = []
    for fname, tkey, keys in (
        ("plant.csv", "t_ns", ["q", "dq", "q_d", "dq_d", "u_applied", "error_norm", "error_velocity_norm"]),
        ("firmware.csv", "fw_t_ns", ["pos_counts", "vel_counts", "torque_counts", "u_command", "fw_e", "fw_de", "fw_s",
                                     "fw_switching_gain", "fw_weight", "fw_u_linearizing", "fw_u_robust", "fw_u"]),
    ):  # fmt: skip
        names, data = columns(keys, tkey)
        p = out_dir / fname
        with p.open("w") as f:
            f.write(",".join(names) + "\n")
            for row in data:
                f.write(",".join(repr(int(v)) if float(v).is_integer() and abs(v) < 2**53 else repr(float(v)) for v in row) + "\n")
        out.append(p)
    return out
