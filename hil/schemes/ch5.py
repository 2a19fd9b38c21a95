"""Chapter 5: digital robust control (Theorems 5.1-5.2)."""

from __future__ import annotations

from firmware_model import controllers as ctl

from .base import Bound, Design, DesignInputs, Scheme, state_error_norm


def design(i: DesignInputs) -> Design:
    from firmware_model.design.ch5 import design_ch5

    lam = i.p("lam")
    e0 = list(i.initial_error) + [lam * v for v in i.initial_velocity_error]
    tab = design_ch5(
        i.model, i.nominal, i.ranges, T=i.period_s, lam=lam, k1=i.p("k1"), k2=i.p("k2"), q1=i.p("q1"), q2=i.p("q2"),
        q3=i.p("q3"), omega_d=i.p("omega_d"), omega_0=i.p("omega_0"), e0=e0, trajectory=i.trajectory,
        duration=i.duration_s, w=i.p("w"), kappa=i.p("kappa"), zeta=i.p("zeta"), accel_set=i.accel_set,
        state_set=i.state_set,
        **i.limits(), **i.sampling(),
    )  # fmt: skip
    zeta = i.p("zeta") if i.p("zeta") is not None else tab.value("zeta_bound")
    params = ctl.Ch5Params(
        period_ns=i.period_ns, lam=lam, k1=i.p("k1"), k2=i.p("k2"), q1=i.p("q1"), q2=i.p("q2"), q3=i.p("q3"),
        alpha_m=tab.value("alpha_m"), g_bar=tab.value("g_bar"), w=tab.value("w"), zeta=zeta, kappa=i.p("kappa"),
    )  # fmt: skip
    bound = Bound(
        error_bound=tab.value("omega"),
        velocity_bound=None,
        error_norm_definition="||[theta - theta_M; lam (dtheta - dtheta_M)]||, continuous time",
        basis="Theorem 5.2 (5.101): ||e(t)|| < omega = max(omega_d, eps_0 + eps_t)",
    )
    return Design("ch5_digital_robust", tab, bound, params)


SCHEME = Scheme(
    name="ch5_digital_robust",
    required=("lam", "k1", "k2", "q1", "q2", "q3", "omega_d", "omega_0", "w"),
    controller=ctl.Ch5DigitalRobust,
    params_type=ctl.Ch5Params,
    design=design,
    # (5.17): the error is the state error in x = [theta; lam dtheta], against the reference model's
    # theta_M: the plant records the distance to the desired trajectory, which the reference model tracks
    error_norm=state_error_norm,
    design_key="firmware.omega_d",
)
