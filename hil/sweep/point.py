"""One run of a sweep: a base config mapping + dotted-key overrides + a seed -> a validated RunConfig,
its key (sha256 of the resolved config and the seed), and the run itself.

This is the narrow interface to the rest of hil: `hil.config.SCHEMA` (which keys exist),
`hil.config.from_mapping` (validation, defaults), `hil.config.dump` (the resolved YAML the key is
computed from), `hil.simulate.simulate` (virtual runs) and `hil.runtime.launcher.run` (real-time runs).
Workers (local processes, Dask) call `execute(task)`, which never raises.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import os
import platform
import shutil
import sys
import threading
import traceback
import uuid
from pathlib import Path
from typing import Any

import yaml

from ..errors import ConfigError, HilError
from ..schema import Field

KEY_VERSION = "hil-sweep-run/1"


# --- keys ---------------------------------------------------------------------------------------


def _schema() -> Field:
    from ..config import SCHEMA

    return SCHEMA


def default_seed_key() -> str:
    """Where a sweep's seed goes: timing.seed once the config has a `timing` section, else design.seed."""
    children = _schema().children or {}
    return "timing.seed" if "timing" in children else "design.seed"


def check_key(key: str, where: str) -> Field | None:
    """The schema field a dotted key names (None: a key under an open map, whose keys are free).
    A key the schema does not have is one ConfigError line naming `where` and the key."""
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(f"{where}: {key!r} is not a dotted config key (e.g. firmware.computation_delay_s)")
    node = _schema()
    parts = key.split(".")
    for i, part in enumerate(parts):
        prefix = ".".join(parts[:i]) or "the top level"
        if node.kind != "map":
            raise ConfigError(f"{where}: {'.'.join(parts[:i])} is a value ({node.kind}), it has no key {part!r}")
        if node.open_keys:
            return None
        children = node.children or {}
        if part not in children:
            raise ConfigError(f"{where}: unknown config key {key!r} ({prefix} has: {', '.join(children)})")
        node = children[part]
    return node


def _set(doc: dict[str, Any], key: str, value: Any, where: str) -> None:
    parts = key.split(".")
    node = doc
    for i, part in enumerate(parts[:-1]):
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = {}
        elif not isinstance(nxt, dict):
            raise ConfigError(f"{where}: {key}: {'.'.join(parts[: i + 1])} is {nxt!r} in the base config, not a mapping")
        node = nxt
    node[parts[-1]] = value


def period_s(doc: dict[str, Any]) -> float:
    fw = doc.get("firmware")
    T = fw.get("period_s") if isinstance(fw, dict) else None
    if isinstance(T, bool) or not isinstance(T, int | float) or T <= 0:
        raise ConfigError(f"firmware.period_s: {T!r} is not a positive number, so a value in T cannot be resolved")
    return float(T)


def resolve_value(v: Any, doc: dict[str, Any]) -> Any:
    """A TMultiple against the doc's firmware.period_s (rounded to whole ns), anything else unchanged."""
    from .spec import TMultiple

    if isinstance(v, TMultiple):
        return round(v.factor * period_s(doc) * 1e9) / 1e9
    return v


def apply_overrides(doc: dict[str, Any], overrides: dict[str, Any], where: str = "<sweep>") -> dict[str, Any]:
    """A deep copy of `doc` with the dotted overrides set; values in T resolved after the others."""
    from .spec import TMultiple

    out = copy.deepcopy(doc)
    for key, v in overrides.items():
        check_key(key, where)
        if not isinstance(v, TMultiple):
            _set(out, key, v, where)
    for key, v in overrides.items():
        if isinstance(v, TMultiple):
            try:
                _set(out, key, resolve_value(v, out), where)
            except ConfigError as e:
                raise ConfigError(f"{where}: {key} = {v}: {e}") from None
    return out


def read_config_doc(path: Path) -> dict[str, Any]:
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"{path}: YAML syntax error: {problem}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return doc


def resolve(base_doc: dict[str, Any], base_path: str, overrides: dict[str, Any], seed: int,
            seed_key: str | None = None, where: str | None = None):  # fmt: skip
    """(doc, cfg): the point's mapping (overrides and seed set) and its validated RunConfig."""
    from ..config import from_mapping

    seed_key = seed_key or default_seed_key()
    doc = apply_overrides(base_doc, overrides, where or base_path)
    _set(doc, seed_key, seed, where or base_path)
    return doc, from_mapping(doc, str(base_path))


def run_key(cfg, seed: int, mode: str) -> str:
    """sha256 of the resolved config (the dumped YAML, every default filled in), the seed and the mode."""
    from ..config import dump

    h = hashlib.sha256()
    h.update(f"{KEY_VERSION}\nmode: {mode}\nseed: {seed}\n".encode())
    h.update(dump(cfg).encode())
    return h.hexdigest()


# --- the host ------------------------------------------------------------------------------------


def _fifo_allowed() -> bool:
    """Try SCHED_FIFO on a throwaway thread (Linux applies the policy per thread)."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    result = [False]

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            result[0] = True
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass

    t = threading.Thread(target=probe, name="fifo-probe")
    t.start()
    t.join()
    return result[0]


def host_fingerprint() -> dict[str, Any]:
    """What a real-time result depends on: kernel, CPUs, whether SCHED_FIFO is permitted."""
    from ..runtime.rt import rt_throttle

    rt_runtime, rt_period = rt_throttle()
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        allowed = None
    return {
        "system": platform.system(),
        "kernel": platform.release(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "cpus_allowed": allowed,
        "fifo_allowed": _fifo_allowed(),
        "rt_runtime_us": rt_runtime,
        "rt_period_us": rt_period,
        "python": platform.python_version(),
    }


def fingerprint_text(fp: dict[str, Any] | None) -> str:
    if not fp:
        return ""
    n = len(fp["cpus_allowed"]) if fp.get("cpus_allowed") is not None else fp.get("cpus")
    return f"{fp['system']} {fp['kernel']} {fp['machine']}, {n} CPUs, FIFO {'allowed' if fp['fifo_allowed'] else 'not allowed'}"


# --- running -------------------------------------------------------------------------------------


@contextlib.contextmanager
def _stdout_to_stderr():
    """Keep stdout clean (`--json`): Python-level prints and child processes' fd 1 go to stderr."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def run_point(base: str | Path | dict[str, Any], overrides: dict[str, Any], seed: int, out_dir: str | Path | None, *,
              seed_key: str | None = None, mode: str = "virtual", outputs: str = "all",
              base_path: str | None = None) -> dict[str, Any]:  # fmt: skip
    """Run one point and return its summary.

    base: a config path, or its already-read mapping (then `base_path` names it in messages).
    out_dir: where the run's outputs go (written under a temporary name, renamed when complete, so a
    killed run never looks done); None or outputs="summary": no files (virtual mode only).
    mode: "virtual" (hil simulate) or "realtime" (hil run --mode realtime on the config's transport).
    """
    if isinstance(base, dict):
        doc0, path = base, str(base_path or "<config>")
    else:
        from ..config import resolve_path

        p = resolve_path(base)
        doc0, path = read_config_doc(p), str(p)
    doc, cfg = resolve(doc0, path, overrides, seed, seed_key)
    if mode not in ("virtual", "realtime"):
        raise ConfigError(f"mode: expected virtual or realtime, got {mode!r}")
    if out_dir is None or outputs == "summary":
        if mode == "realtime":
            raise HilError("a real-time point needs an output directory")
        from ..simulate import simulate

        summary, _ = simulate(cfg, None)
        return summary
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    part = out_dir.parent / f".{out_dir.name}.part-{uuid.uuid4().hex[:8]}"
    part.mkdir()
    try:
        if mode == "virtual":
            from ..simulate import simulate

            summary, _ = simulate(cfg, part)
        else:
            from ..config import from_mapping
            from ..runtime import launcher

            # the node processes load the config from a file: the point's own
            point_file = part / "config.point.yaml"
            point_file.write_text(yaml.safe_dump(doc, sort_keys=False))
            cfg = from_mapping(doc, str(point_file))
            with _stdout_to_stderr():
                summary = launcher.run(cfg, "realtime", "config", part)
        write_json(part / "summary.json", summary)
        if out_dir.exists():  # an incomplete leftover (complete runs are skipped before they start)
            shutil.rmtree(out_dir)
        os.replace(part, out_dir)
    except BaseException:
        shutil.rmtree(part, ignore_errors=True)
        raise
    return summary


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def write_json(path: Path, obj: Any) -> None:
    """Atomically (a temporary file renamed into place)."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}")
    tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


def error_line(e: BaseException) -> str:
    if isinstance(e, HilError):
        return str(e)
    tb = traceback.extract_tb(e.__traceback__)
    at = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
    msg = str(e).splitlines()[0] if str(e) else ""
    return f"{type(e).__name__}: {msg}{at}"


def execute(task: dict[str, Any]) -> dict[str, Any]:
    """Worker entry point (local processes and Dask): run one task, never raise.
    task: base_doc, base_path, overrides, seed, seed_key, mode, outputs, out_dir."""
    host = host_fingerprint() if task["mode"] == "realtime" else None  # the host the run is about to see
    try:
        with contextlib.redirect_stdout(sys.stderr):
            summary = run_point(task["base_doc"], task["overrides"], task["seed"], task["out_dir"],
                                seed_key=task["seed_key"], mode=task["mode"], outputs=task["outputs"],
                                base_path=task["base_path"])  # fmt: skip
        return {"ok": True, "summary": json.loads(json.dumps(summary, default=_json_default)), "host": host}
    except KeyboardInterrupt:
        raise
    except BaseException as e:  # noqa: BLE001 - a worker reports every failure as data
        return {"ok": False, "error": error_line(e), "traceback": traceback.format_exc(), "host": host}
