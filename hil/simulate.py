"""`hil simulate`: plant and firmware in one process on a virtual clock.

Exact multirate sample instants (integer ns); the two sides exchange only the integers the bus
frames carry (encoder increments, increments/s, torque counts), so a lockstep run over a bus must
reproduce this run bit for bit. Per lower-loop tick k at t_k = k T:
  plant integrates to t_k and samples -> firmware reads, updates (upper loop first on shared
  ticks), writes counts -> the plant applies them at t_k + computation delay.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__, compose
from .config import RunConfig
from .metrics import summarize
from .nodes import FirmwareCore, GroundTruth, PlantCore


def run_virtual(cfg: RunConfig, design: compose.Design | None = None) -> tuple[PlantCore, FirmwareCore, compose.Design]:
    design = design or compose.design_of(cfg)
    truth = GroundTruth(cfg.raw["plant"]["record_decimation"])
    plant = compose.plant_of(cfg, truth)
    fw = compose.firmware_of(cfg, design)
    T = cfg.lower_period_ns
    delay = cfg.computation_delay_ns
    at_sync = cfg.bus["actuation"] == "next_sync"
    pending = None
    for k in range(compose.ticks(cfg)):
        t = k * T
        if pending is not None:
            # CiA 402 synchronous mode: the command received in period k-1 takes effect at SYNC k
            plant.apply(t, pending)
            pending = None
        pos, vel = plant.sample(t)
        cmd = fw.step(k, t, pos, vel)
        if at_sync:
            pending = cmd
        else:
            plant.apply(t + delay, cmd)
    plant.finish(cfg.duration_ns)
    return plant, fw, design


def torque_digest(commands: list[list[int]]) -> str:
    """sha256 of the torque-count sequence: equal digests = bit-identical command histories."""
    h = hashlib.sha256()
    for row in commands:
        h.update(np.asarray(row, dtype=np.int64).tobytes())
    return h.hexdigest()


def timeseries(cfg: RunConfig, plant: PlantCore, fw: FirmwareCore) -> dict[str, np.ndarray]:
    traj = compose.trajectory_of(cfg)
    tr = plant.truth
    t = np.asarray(tr.t_ns, dtype=np.int64)
    q = np.asarray(tr.q)
    dq = np.asarray(tr.dq)
    ref = [traj.eval(x * 1e-9) for x in tr.t_ns]
    qd = np.asarray([r[0] for r in ref])
    dqd = np.asarray([r[1] for r in ref])
    lam = cfg.firmware.get("lam") or 1.0
    if cfg.scheme == "ch5_digital_robust":
        # (5.17): the state error in x = [theta; lam dtheta]
        err = np.sqrt(np.sum((q - qd) ** 2, axis=1) + lam * lam * np.sum((dq - dqd) ** 2, axis=1))
    else:
        err = np.linalg.norm(q - qd, axis=1)
    derr = np.linalg.norm(dq - dqd, axis=1)
    tel = fw.log_telemetry
    out = {
        "t_ns": t,
        "q": q,
        "dq": dq,
        "q_d": qd,
        "dq_d": dqd,
        "u_applied": np.asarray(tr.u),
        "error_norm": err,
        "error_velocity_norm": derr,
        "fw_t_ns": np.asarray(fw.log_t, dtype=np.int64),
        "pos_counts": np.asarray(fw.log_pos, dtype=np.int64),
        "vel_counts": np.asarray(fw.log_vel, dtype=np.int64),
        "torque_counts": np.asarray(fw.log_cmd, dtype=np.int64),
    }
    acts = compose.actuators_of(cfg)
    out["u_command"] = np.asarray([[a.to_nm(c) for a, c in zip(acts, row)] for row in fw.log_cmd])
    for key in ("e", "de", "s", "switching_gain", "weight", "u_linearizing", "u_robust", "u"):
        vals = [d.get(key) for d in tel]
        if vals and all(v is not None for v in vals):
            out["fw_" + key] = np.asarray(vals, dtype=float)
    return out


def summary_of(cfg: RunConfig, ts: dict[str, np.ndarray], design: compose.Design, fw: FirmwareCore,
               duration_ns: int | None = None) -> dict[str, Any]:
    """duration_ns: what was actually run (an interrupted bus run), default the configured duration."""
    m = cfg.raw["metrics"]
    s = summarize(
        truth_t_ns=ts["t_ns"],
        error_norm=ts["error_norm"],
        error_velocity_norm=ts["error_velocity_norm"],
        fw_t_ns=ts["fw_t_ns"],
        u_applied=ts["u_command"],
        switching_gain=ts.get("fw_switching_gain", np.zeros(0)),
        duration_s=(cfg.duration_ns if duration_ns is None else duration_ns) * 1e-9,
        bound=design.bound,
        bound_after_s=m["bound_after_s"],
        ripple_window_s=m["ripple_window_s"],
    )
    s.update(
        {
            "config": cfg.name,
            "scheme": cfg.scheme,
            "samples": int(len(ts["fw_t_ns"])),
            "torque_sequence_sha256": torque_digest(fw.log_cmd),
            "software_version": __version__,
            "design": design.table.to_dict(),
        }
    )
    return s


def write_outputs(out_dir: Path, cfg: RunConfig, ts: dict[str, np.ndarray], summary: dict[str, Any], fmt: str) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    if fmt == "npz":
        p = out_dir / "timeseries.npz"
        np.savez_compressed(p, **ts)
        written.append(p)
    else:
        written += write_csv(out_dir, ts, cfg.n)
    p = out_dir / "summary.json"
    p.write_text(json.dumps(summary, indent=2, allow_nan=False, default=_json_default) + "\n")
    written.append(p)
    p = out_dir / "config.resolved.yaml"
    from .config import dump

    p.write_text(dump(cfg))
    written.append(p)
    return written


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)


def write_csv(out_dir: Path, ts: dict[str, np.ndarray], n: int) -> list[Path]:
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


def simulate(cfg: RunConfig, out_dir: Path | None, fmt: str = "npz") -> tuple[dict[str, Any], list[Path]]:
    plant, fw, design = run_virtual(cfg)
    ts = timeseries(cfg, plant, fw)
    summary = summary_of(cfg, ts, design, fw)
    written = write_outputs(out_dir, cfg, ts, summary, fmt) if out_dir is not None else []
    if out_dir is not None:
        from .recording import record_simulation

        written.append(record_simulation(out_dir, cfg, ts, summary))  # out_dir/trace.mcap
    return summary, written
