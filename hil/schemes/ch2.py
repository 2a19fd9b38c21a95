"""Chapter 2 (sec. 2.5): the robust and the adaptive robust law, run as naive sampled controllers."""

from __future__ import annotations

from firmware_model import controllers as ctl

from .base import Bound, Design, DesignInputs, Scheme, position_error_norm


def _table(i: DesignInputs, adaptive: bool):
    from firmware_model.design.ch2 import design_ch2

    sampling = i.sampling()
    if i.p("gamma") is not None:  # firmware.gamma is a given value of the table's gamma
        sampling["overrides"] = {**sampling["overrides"], "gamma": i.p("gamma")}
    return design_ch2(i.model, i.nominal, i.ranges, eps_P=i.p("eps_P"), eps_V=i.p("eps_V"), theta_max=i.theta_max,
                      adaptive=adaptive, **sampling)  # fmt: skip


def _bound(i: DesignInputs, basis: str) -> Bound:
    return Bound(error_bound=i.p("eps_P"), velocity_bound=i.p("eps_V"),
                 error_norm_definition="||theta - theta_d||; velocity ||dtheta - dtheta_d||", basis=basis)  # fmt: skip


def design_robust(i: DesignInputs) -> Design:
    tab = _table(i, False)
    params = ctl.Ch2Params(period_ns=i.period_ns, eps_P=i.p("eps_P"), eps_V=i.p("eps_V"), gamma=tab.value("gamma"))
    return Design("ch2_robust", tab,
                  _bound(i, "Theorem 2.1 (2.12), continuous-time analysis; run here as a naive sampled controller"),
                  params)  # fmt: skip


def design_adaptive(i: DesignInputs) -> Design:
    tab = _table(i, True)
    params = ctl.Ch2AdaptiveParams(
        period_ns=i.period_ns, eps_P=i.p("eps_P"), eps_V=i.p("eps_V"), eps=i.p("adapt_eps"), rho=i.p("adapt_rho"),
        delta=i.p("adapt_delta"), gamma0=i.p("gamma0"),
    )  # fmt: skip
    return Design("ch2_adaptive_robust", tab,
                  _bound(i, "Theorem 2.2 (2.25): after some finite time T (evaluated from metrics.bound_after_s)"),
                  params)  # fmt: skip


ROBUST = Scheme(
    name="ch2_robust",
    required=("eps_P", "eps_V"),
    controller=ctl.Ch2Robust,
    params_type=ctl.Ch2Params,
    design=design_robust,
    error_norm=position_error_norm,
    design_key="firmware",
)

ADAPTIVE = Scheme(
    name="ch2_adaptive_robust",
    required=("eps_P", "eps_V", "adapt_eps", "adapt_rho", "adapt_delta"),
    controller=ctl.Ch2AdaptiveRobust,
    params_type=ctl.Ch2AdaptiveParams,
    design=design_adaptive,
    error_norm=position_error_norm,
    design_key="firmware",
)
