"""Composition: builds the plant, the firmware's controller and its design from a RunConfig.
The only place where plant_sim and firmware_model meet.

The design is the expensive step (worst cases sampled over the parameter ranges: seconds). It is
computed once per distinct design input and cached as JSON (`design_of(cfg)`; `HIL_CACHE_DIR`, else
`$XDG_CACHE_HOME/hil-emulator`, else `~/.cache/hil-emulator`), keyed by the content hash of what the design
reads (arm, trajectory, firmware constants, design options, duration) and of the design code itself,
so a sweep over timing keys or a `hil run` never recomputes it. `hil run` computes it once and hands
the JSON to its child processes (`load_design`).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from firmware_model import trajectory as trj
from firmware_model.design.table import DesignError
from plant_sim.models import get_model
from plant_sim.sensors import Encoder, TorqueActuator

from . import __version__
from .config import RunConfig
from .errors import ConfigError, HilError
from .nodes import FirmwareCore, GroundTruth, PlantCore
from .schemes import REGISTRY, Design, DesignInputs, Scheme


def scheme_of(cfg: RunConfig) -> Scheme:
    return REGISTRY[cfg.scheme]


def model_of(cfg: RunConfig):
    return get_model(cfg.arm.model)


def trajectory_of(cfg: RunConfig) -> trj.Trajectory:
    try:
        return trj.build(dict(cfg.trajectory), cfg.n)
    except ValueError as e:
        raise ConfigError(f"{cfg.path}: trajectory: {e}") from None


def encoders_of(cfg: RunConfig) -> list[Encoder]:
    return [Encoder(c) for c in cfg.drives.counts_per_rev]


def actuators_of(cfg: RunConfig) -> list[TorqueActuator]:
    d = cfg.drives
    return [TorqueActuator(r, d.torque_unit, max_counts=m) for r, m in zip(d.rated_torque_nm, d.max_torque_counts)]


def design_inputs(cfg: RunConfig) -> DesignInputs:
    a, d = cfg.arm, cfg.design
    return DesignInputs(
        model=model_of(cfg), nominal=a.nominal_physical(), ranges=a.uncertain_ranges(), period_ns=cfg.lower_period_ns,
        upper_ratio=cfg.upper_ratio, duration_s=cfg.duration_ns * 1e-9, trajectory=trajectory_of(cfg),
        theta_max=a.limits.theta_max, dtheta_max=a.limits.dtheta_max, ddtheta_max=a.limits.ddtheta_max,
        initial_error=a.initial_error, initial_velocity_error=a.initial_velocity_error, params=cfg.firmware.params,
        overrides=d.overrides, printed=d.printed, samples=d.samples, seed=d.seed, accel_set=d.accel_set,
        state_set=d.state_set,
    )  # fmt: skip


# --- the design, computed once -------------------------------------------------------------------------------


def design_of(cfg: RunConfig, *, cache: bool = True) -> Design:
    """The design of `cfg`, from the cache when its inputs were designed before (cache=False: always compute)."""
    path = _cache_path(cfg) if cache else None
    if path is not None and path.is_file():
        try:
            return Design.from_json(json.loads(path.read_text()), scheme_of(cfg))
        except (OSError, ValueError, KeyError, TypeError):
            pass  # unreadable or from another format: recompute and replace it
    design = compute_design(cfg)
    if path is not None:
        _write_atomic(path, json.dumps(design.to_json()))
    return design


def compute_design(cfg: RunConfig) -> Design:
    scheme = scheme_of(cfg)
    try:
        return scheme.design(design_inputs(cfg))
    except DesignError as e:
        raise ConfigError(f"{cfg.path}: {scheme.design_key}: {e}") from None
    except ValueError as e:
        raise ConfigError(f"{cfg.path}: design: {e}") from None


def save_design(design: Design, path: Path) -> None:
    _write_atomic(path, json.dumps(design.to_json()))


def load_design(cfg: RunConfig, path: str | Path) -> Design:
    """A design handed over by `hil run` (the JSON `save_design` wrote for this very config)."""
    try:
        return Design.from_json(json.loads(Path(path).read_text()), scheme_of(cfg))
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise HilError(f"{path}: not a usable design file for {cfg.path}: {e}") from None


def design_key(cfg: RunConfig) -> str:
    """Content hash of everything the design reads, and of the design code."""
    doc = {"version": __version__, "code": _code_digest(), **cfg.design_document()}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=repr).encode()).hexdigest()


def cache_dir() -> Path:
    if os.environ.get("HIL_CACHE_DIR"):
        return Path(os.environ["HIL_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hil-emulator"


def _cache_path(cfg: RunConfig) -> Path | None:
    d = cache_dir() / "design"
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # no writable cache: compute every time
    return d / f"{cfg.scheme}-{design_key(cfg)[:32]}.json"


_CODE_DIGEST: list[str] = []


def _code_digest() -> str:
    """Digest of the design procedures' and schemes' source: a changed procedure never reuses old results."""
    if not _CODE_DIGEST:
        import firmware_model.design as fd

        from . import schemes

        h = hashlib.sha256()
        for pkg in (fd, schemes):
            for p in sorted(Path(pkg.__file__).parent.glob("*.py")):
                h.update(p.name.encode())
                h.update(p.read_bytes())
        _CODE_DIGEST.append(h.hexdigest())
    return _CODE_DIGEST[0]


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)


# --- the two cores -------------------------------------------------------------------------------------------


def controller_of(cfg: RunConfig, design: Design):
    model = model_of(cfg)
    phi_hat = model.phi_from_physical(cfg.arm.nominal_physical())
    return scheme_of(cfg).controller(model, phi_hat, trajectory_of(cfg), design.controller_params)


def initial_state(cfg: RunConfig) -> tuple[list[float], list[float]]:
    q, dq, _ = trajectory_of(cfg).eval(0.0)
    return ([a + b for a, b in zip(q, cfg.arm.initial_error)], [a + b for a, b in zip(dq, cfg.arm.initial_velocity_error)])


def plant_of(cfg: RunConfig, record: GroundTruth | None = None) -> PlantCore:
    model = model_of(cfg)
    q0, dq0 = initial_state(cfg)
    friction = list(cfg.plant.viscous_friction)
    core = PlantCore(
        model, model.phi_from_physical(cfg.arm.real_physical()), integrator=cfg.plant.integrator,
        substep_ns=cfg.plant.substep_ns, q0=q0, dq0=dq0, encoders=encoders_of(cfg), actuators=actuators_of(cfg),
        friction=friction if any(friction) else None, record=record, actuation=cfg.bus.actuation,
    )  # fmt: skip
    core.set_joint_limits(cfg.arm.limits.theta_max)  # mechanical hard stops, in every runner
    return core


def firmware_of(cfg: RunConfig, design: Design, keep_telemetry: bool = True) -> FirmwareCore:
    return FirmwareCore(controller_of(cfg, design), encoders_of(cfg), actuators_of(cfg), keep_telemetry)
