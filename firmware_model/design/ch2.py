"""Gains of the Ch.2 robust controller: alpha (2.3), beta (2.4) and gamma = beta / alpha (2.9) from
the parameter region, lambda (2.10). The adaptive scheme (2.20)-(2.21) needs none of them.

Sampling: theta over the joint box |theta_j| <= theta_jmax (the bounds of (2.3)-(2.4) must hold for
any theta), parameters over the physical box (all vertices plus uniform interior points).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from . import worst_case as wc
from .table import DesignTable

OVERRIDABLE = ("alpha", "beta", "gamma")


def design_ch2(
    model: Any,
    nominal: Mapping[str, float],
    ranges: Mapping[str, Sequence[float]],
    *,
    eps_P: float,
    eps_V: float,
    theta_max: float | Sequence[float],
    adaptive: bool,
    overrides: Mapping[str, float] | None = None,
    printed: Mapping[str, Any] | None = None,
    samples: int = 20000,
    seed: int = 0,
) -> DesignTable:
    overrides = dict(overrides or {})
    bad = sorted(set(overrides) - set(OVERRIDABLE))
    if bad:
        raise ValueError(f"cannot override {bad}: overridable are {list(OVERRIDABLE)}")
    printed = dict(printed or {})
    n = model.n
    tab = DesignTable("Ch.2 robust control (Theorem 2.1)" if not adaptive else "Ch.2 adaptive robust control (Theorem 2.2)")
    lam = eps_V / (2.0 * eps_P)
    tab.add("lam", "lambda", "(2.10)", lam, printed=printed.get("lam"))
    tab.theorem = "Theorem 2.2" if adaptive else "Theorem 2.1"
    tab.target = f"eps_P = {eps_P:g}"
    tab.guarantee = f"||e|| < eps_P = {eps_P:g} and ||de/dt|| < eps_V = {eps_V:g}"
    tab.scope = f"{tab.theorem} is a continuous-time result and this controller runs sampled"
    tab.in_scope = False
    if adaptive:
        tab.info["note"] = "adaptive: gamma is estimated on line (2.21); no a priori region needed"
        return tab
    box = wc.ParamBox.build(model, nominal, ranges)
    rng = np.random.default_rng(seed)
    x = box.sample(rng, samples)
    phis = box.phis(model, x)
    phi_hat = box.phi_hat(model)
    th_max = wc.joint_vector(theta_max, n, "theta_max")
    q = rng.uniform(-1.0, 1.0, (samples, n)) * th_max
    M = wc.mass_matrices(model, phis, q)
    M_hat = wc.mass_matrices(model, phi_hat, q)
    Minv = np.linalg.inv(M)
    I_hat = Minv @ M_hat  # (2.3)
    alpha_s = wc.sym_min_eig(I_hat)
    dE = wc.E_matrices(model, np.tile(np.asarray(phi_hat), (samples, 1))) - wc.E_matrices(model, phis)
    beta_s = wc.spectral_norm(Minv @ dE)  # (2.4)
    alpha_c = float(alpha_s.min())
    beta_c = float(beta_s.max())
    a = tab.add("alpha", "alpha", "(2.3)", alpha_c, given=overrides.get("alpha"), printed=printed.get("alpha"),
                worst_case=True, note="min eigenvalue of sym(M^-1 M^)")  # fmt: skip
    b = tab.add("beta", "beta", "(2.4)", beta_c, given=overrides.get("beta"), printed=printed.get("beta"),
                worst_case=True, note="max singular value of M^-1 (E^ - E)")  # fmt: skip
    tab.add("gamma", "gamma", "(2.9)", b.value / a.value, given=overrides.get("gamma"),
            printed=printed.get("gamma"))  # fmt: skip
    tab.check("alpha_positive", a.value > 0.0, f"alpha = {a.value:.4g} > 0 (Assumption 2.3)", "(2.3)")
    tab.info.update({"samples": samples, "seed": seed, "parameters_sampled": list(box.names)})
    return tab
