"""Chapter 6: hierarchical robust control (Theorem 6.1) and its single-rate (non-hierarchical) counterpart."""

from __future__ import annotations

from firmware_model import controllers as ctl

from .base import Bound, Design, DesignInputs, Scheme, position_error_norm


def _table(i: DesignInputs, hierarchical: bool):
    from firmware_model.design.ch6 import design_ch6

    # design_ch6's T is the period of the loop that computes the linearizing input (the upper loop)
    return design_ch6(
        i.model, i.nominal, i.ranges, T=i.upper_period_s, T_high=i.period_s if hierarchical else None, lam=i.p("lam"),
        eps=i.p("eps"), k=i.p("k"), p=i.p("p"), trajectory=i.trajectory, duration=i.duration_s, **i.limits(),
        state_set=i.state_set, e0=list(i.initial_error) + list(i.initial_velocity_error), **i.sampling(),
    )  # fmt: skip


def _bound(i: DesignInputs, basis: str) -> Bound:
    return Bound(
        error_bound=i.p("eps"),
        velocity_bound=2.0 * i.p("lam") * i.p("eps"),
        error_norm_definition="||theta - theta_d||, continuous time; velocity ||dtheta - dtheta_d||",
        basis=basis,
    )


def design_hierarchical(i: DesignInputs) -> Design:
    tab = _table(i, True)
    params = ctl.Ch6Params(
        lower_period_ns=i.period_ns, upper_ratio=i.upper_ratio, lam=i.p("lam"),
        alpha=tab.value("alpha"), a=tuple(tab.value("a")), k=i.p("k"), eps=i.p("eps"), rho=tab.value("rho"), p=i.p("p"),
    )  # fmt: skip
    return Design("ch6_hierarchical", tab, _bound(i, "Theorem 6.1 (6.46)-(6.47), lower loop assumed continuous"), params)


def design_nonhierarchical(i: DesignInputs) -> Design:
    tab = _table(i, False)
    # rho is the table's (0 by Remark 6.2 unless design.overrides.rho gives one): the controller runs with
    # exactly what the table shows
    params = ctl.Ch6NonHierarchicalParams(
        period_ns=i.period_ns, lam=i.p("lam"), alpha=tab.value("alpha"), a=tuple(tab.value("a")), k=i.p("k"),
        eps=i.p("eps"), rho=tab.value("rho"), p=i.p("p"), computation_lag=i.p("computation_lag"),
    )  # fmt: skip
    basis = ("design precision of Theorem 6.1 applied to a single-rate sampled loop: "
             "not guaranteed by the theory (its lower loop is continuous)")  # fmt: skip
    return Design("ch6_nonhierarchical", tab, _bound(i, basis), params)


HIERARCHICAL = Scheme(
    name="ch6_hierarchical",
    required=("upper_period_s", "lam", "eps", "k", "p"),
    controller=ctl.Ch6Hierarchical,
    params_type=ctl.Ch6Params,
    design=design_hierarchical,
    error_norm=position_error_norm,
    design_key="firmware.eps",
    multirate=True,
)

NONHIERARCHICAL = Scheme(
    name="ch6_nonhierarchical",
    required=("lam", "eps", "k", "p"),
    controller=ctl.Ch6NonHierarchical,
    params_type=ctl.Ch6NonHierarchicalParams,
    design=design_nonhierarchical,
    error_norm=position_error_norm,
    design_key="firmware.eps",
)
