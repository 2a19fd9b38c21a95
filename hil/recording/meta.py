"""Run facts stored with every trace: software versions, host, the resolved config, the design table."""

from __future__ import annotations

import json
import os
import platform
import socket
import subprocess
import sys
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from .. import __version__

_PACKAGES = ("python-can", "mcap", "numpy", "scipy", "cantools", "pyyaml", "matplotlib")


def software_facts() -> dict[str, str]:
    out = {"hil_emulator": __version__, "python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            continue
    commit = _git_commit()
    if commit:
        out["git_commit"] = commit
    return out


def _git_commit() -> str | None:
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        r = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty", "--abbrev=12"],
                           capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() or None


def host_facts() -> dict[str, str]:
    out = {
        "hostname": socket.gethostname(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": str(os.cpu_count()),
        "python_implementation": platform.python_implementation(),
        "executable": sys.executable,
    }
    try:
        out["affinity"] = json.dumps(sorted(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        pass
    for path, key in (("/proc/sys/kernel/osrelease", "kernel"), ("/sys/kernel/realtime", "preempt_rt")):
        try:
            out[key] = Path(path).read_text().strip()
        except OSError:
            pass
    return out


def config_facts(cfg) -> dict[str, str]:
    return {"name": cfg.name, "path": str(cfg.path), "scheme": cfg.scheme, "n_joints": str(cfg.n),
            "duration_ns": str(cfg.duration_ns), "lower_period_ns": str(cfg.lower_period_ns),
            "upper_ratio": str(cfg.upper_ratio), "computation_delay_ns": str(cfg.computation_delay_ns)}


def write_run_facts(writer, cfg, *, mode: str, time_base: str, extra: dict[str, Any] | None = None,
                    design_table: dict[str, Any] | None = None, config_text: str | None = None) -> None:
    """Metadata records config / host / software / run, attachments config.resolved.yaml and design.json.
    config_text: `hil.config.dump(cfg)` if the caller has it already."""
    from ..config import dump  # noqa: PLC0415

    writer.metadata("config", config_facts(cfg))
    writer.metadata("host", host_facts())
    writer.metadata("software", software_facts())
    writer.metadata("run", {"mode": mode, "time_base": time_base, **(extra or {})})
    timing = getattr(cfg, "timing", None)
    if timing is not None and timing.to_dict() != type(timing)().to_dict():  # the seeded timing models and seed
        writer.metadata("timing_model", {"seed": str(timing.seed), "spec": json.dumps(timing.to_dict(), sort_keys=True)})
    writer.attach("config.resolved.yaml", "application/yaml", dump(cfg) if config_text is None else config_text)
    if design_table is not None:
        writer.attach("design.json", "application/json", json.dumps(design_table, indent=2, default=str))
