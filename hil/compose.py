"""Composition: builds the plant, the firmware's controller and its design table from a RunConfig.
The only place where plant_sim and firmware_model meet."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from firmware_model import controllers as ctl
from firmware_model import trajectory as trj
from firmware_model.design.table import DesignError, DesignTable
from plant_sim.models import get_model
from plant_sim.sensors import Encoder, TorqueActuator

from .config import RunConfig
from .errors import ConfigError
from .nodes import FirmwareCore, GroundTruth, PlantCore

# design-table entry -> config key that the user would change, for one-line errors
_DESIGN_KEYS = {"ch5_digital_robust": "firmware.omega_d", "ch6_hierarchical": "firmware.eps",
                "ch6_nonhierarchical": "firmware.eps"}  # fmt: skip


@dataclass
class Design:
    table: DesignTable
    bound: dict[str, Any]  # error_bound, velocity_bound, error_norm_definition, basis
    controller_params: Any


def model_of(cfg: RunConfig):
    return get_model(cfg.model_name)


def trajectory_of(cfg: RunConfig) -> trj.Trajectory:
    spec = {k: v for k, v in cfg.raw["trajectory"].items() if v is not None}
    try:
        return trj.build(spec, cfg.n)
    except ValueError as e:
        raise ConfigError(f"{cfg.path}: trajectory: {e}") from None


def encoders_of(cfg: RunConfig) -> list[Encoder]:
    return [Encoder(c) for c in cfg.counts_per_rev]


def actuators_of(cfg: RunConfig) -> list[TorqueActuator]:
    return [TorqueActuator(r, cfg.torque_unit, max_counts=m) for r, m in zip(cfg.rated_torque_nm, cfg.max_torque_counts)]


def design_of(cfg: RunConfig) -> Design:
    try:
        return _design(cfg)
    except DesignError as e:
        key = _DESIGN_KEYS.get(cfg.scheme, "firmware")
        raise ConfigError(f"{cfg.path}: {key}: {e}") from None
    except ValueError as e:
        raise ConfigError(f"{cfg.path}: design: {e}") from None


def _design(cfg: RunConfig) -> Design:
    model = model_of(cfg)
    traj = trajectory_of(cfg)
    fw = cfg.firmware
    d = cfg.raw["design"]
    lim = cfg.raw["arm"]["limits"]
    common = dict(overrides=d["overrides"], printed=d["printed"], samples=d["samples"], seed=d["seed"])
    nominal, ranges = cfg.nominal_physical(), _uncertain_ranges(cfg)
    T = cfg.lower_period_ns * 1e-9
    duration = cfg.duration_ns * 1e-9
    scheme = cfg.scheme
    if scheme == "ch5_digital_robust":
        from firmware_model.design.ch5 import design_ch5

        lam = fw["lam"]
        e0 = cfg.per_joint("arm.initial_error") + [lam * v for v in cfg.per_joint("arm.initial_velocity_error")]
        tab = design_ch5(
            model, nominal, ranges, T=T, lam=lam, k1=fw["k1"], k2=fw["k2"], q1=fw["q1"], q2=fw["q2"], q3=fw["q3"],
            theta_max=lim["theta_max"], dtheta_max=lim["dtheta_max"], ddtheta_max=lim["ddtheta_max"],
            omega_d=fw["omega_d"], omega_0=fw["omega_0"], e0=e0, trajectory=traj, duration=duration,
            w=fw["w"], kappa=fw["kappa"], zeta=fw["zeta"], accel_set=d["accel_set"], state_set=d["state_set"], **common,
        )  # fmt: skip
        zeta = fw["zeta"] if fw["zeta"] is not None else tab.value("zeta_bound")
        params = ctl.Ch5Params(
            period_ns=cfg.lower_period_ns, lam=lam, k1=fw["k1"], k2=fw["k2"], q1=fw["q1"], q2=fw["q2"], q3=fw["q3"],
            alpha_m=tab.value("alpha_m"), g_bar=tab.value("g_bar"), w=tab.value("w"), zeta=zeta, kappa=fw["kappa"],
        )  # fmt: skip
        bound = {
            "error_bound": tab.value("omega"),
            "velocity_bound": None,
            "error_norm_definition": "||[theta - theta_M; lam (dtheta - dtheta_M)]||, continuous time",
            "basis": "Theorem 5.2 (5.101): ||e(t)|| < omega = max(omega_d, eps_0 + eps_t)",
        }
        return Design(tab, bound, params)
    if scheme in ("ch6_hierarchical", "ch6_nonhierarchical"):
        from firmware_model.design.ch6 import design_ch6

        hier = scheme == "ch6_hierarchical"
        T_low = T * cfg.upper_ratio if hier else T
        tab = design_ch6(
            model, nominal, ranges, T=T_low, T_high=T if hier else None, lam=fw["lam"], eps=fw["eps"], k=fw["k"],
            p=fw["p"], theta_max=lim["theta_max"], dtheta_max=lim["dtheta_max"], ddtheta_max=lim["ddtheta_max"],
            trajectory=traj, duration=duration, state_set=d["state_set"],
            e0=cfg.per_joint("arm.initial_error") + cfg.per_joint("arm.initial_velocity_error"), **common,
        )  # fmt: skip
        a = tuple(tab.value("a"))
        if hier:
            params = ctl.Ch6Params(
                lower_period_ns=cfg.lower_period_ns, upper_ratio=cfg.upper_ratio, lam=fw["lam"], alpha=tab.value("alpha"),
                a=a, k=fw["k"], eps=fw["eps"], rho=tab.value("rho"), p=fw["p"],
            )  # fmt: skip
            basis = "Theorem 6.1 (6.46)-(6.47), lower loop assumed continuous"
        else:
            params = ctl.Ch6NonHierarchicalParams(
                period_ns=cfg.lower_period_ns, lam=fw["lam"], alpha=tab.value("alpha"), a=a, k=fw["k"], eps=fw["eps"],
                rho=0.0, p=fw["p"], computation_lag=fw["computation_lag"],
            )  # fmt: skip
            basis = ("design precision of Theorem 6.1 applied to a single-rate sampled loop: "
                     "not guaranteed by the theory (its lower loop is continuous)")  # fmt: skip
        bound = {
            "error_bound": fw["eps"],
            "velocity_bound": 2.0 * fw["lam"] * fw["eps"],
            "error_norm_definition": "||theta - theta_d||, continuous time; velocity ||dtheta - dtheta_d||",
            "basis": basis,
        }
        return Design(tab, bound, params)
    # Ch.2
    from firmware_model.design.ch2 import design_ch2

    adaptive = scheme == "ch2_adaptive_robust"
    tab = design_ch2(model, nominal, ranges, eps_P=fw["eps_P"], eps_V=fw["eps_V"], theta_max=lim["theta_max"],
                     adaptive=adaptive, **{**common, "overrides": {**d["overrides"],
                     **({"gamma": fw["gamma"]} if fw.get("gamma") is not None else {})}})  # fmt: skip
    if adaptive:
        params = ctl.Ch2AdaptiveParams(
            period_ns=cfg.lower_period_ns, eps_P=fw["eps_P"], eps_V=fw["eps_V"], eps=fw["adapt_eps"],
            rho=fw["adapt_rho"], delta=fw["adapt_delta"], gamma0=fw["gamma0"],
        )  # fmt: skip
        basis = "Theorem 2.2 (2.25): after some finite time T (evaluated from metrics.bound_after_s)"
    else:
        params = ctl.Ch2Params(period_ns=cfg.lower_period_ns, eps_P=fw["eps_P"], eps_V=fw["eps_V"],
                               gamma=tab.value("gamma"))  # fmt: skip
        basis = "Theorem 2.1 (2.12), continuous-time analysis; run here as a naive sampled controller"
    bound = {
        "error_bound": fw["eps_P"],
        "velocity_bound": fw["eps_V"],
        "error_norm_definition": "||theta - theta_d||; velocity ||dtheta - dtheta_d||",
        "basis": basis,
    }
    return Design(tab, bound, params)


def _uncertain_ranges(cfg: RunConfig) -> dict[str, tuple[float, float]]:
    return {k: (p.lo, p.hi) for k, p in cfg.parameters.items() if p.hi > p.lo}


def controller_of(cfg: RunConfig, design: Design):
    model = model_of(cfg)
    phi_hat = model.phi_from_physical(cfg.nominal_physical())
    cls = ctl.SCHEMES[cfg.scheme]
    return cls(model, phi_hat, trajectory_of(cfg), design.controller_params)


def initial_state(cfg: RunConfig) -> tuple[list[float], list[float]]:
    q, dq, _ = trajectory_of(cfg).eval(0.0)
    e = cfg.per_joint("arm.initial_error")
    de = cfg.per_joint("arm.initial_velocity_error")
    return [a + b for a, b in zip(q, e)], [a + b for a, b in zip(dq, de)]


def plant_of(cfg: RunConfig, record: GroundTruth | None = None) -> PlantCore:
    model = model_of(cfg)
    q0, dq0 = initial_state(cfg)
    friction = cfg.per_joint("plant.viscous_friction")
    return PlantCore(
        model, model.phi_from_physical(cfg.real_physical()), integrator=cfg.raw["plant"]["integrator"],
        substep_ns=cfg.substep_ns, q0=q0, dq0=dq0, encoders=encoders_of(cfg), actuators=actuators_of(cfg),
        friction=friction if any(friction) else None, record=record,
    )  # fmt: skip


def firmware_of(cfg: RunConfig, design: Design, keep_telemetry: bool = True) -> FirmwareCore:
    return FirmwareCore(controller_of(cfg, design), encoders_of(cfg), actuators_of(cfg), keep_telemetry)


def ticks(cfg: RunConfig) -> int:
    """Number of lower-loop samples in [0, duration)."""
    return math.ceil(cfg.duration_ns / cfg.lower_period_ns)
