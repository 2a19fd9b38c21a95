"""The controllers' unrolled lower loops equal their plain per-vector forms bit for bit (signed zeros included).

The references below are the per-vector forms the hot paths replaced, written with the module's own
helpers (weight_W, the _robust law, _u_M, _step_M, desired_interpolated) and a generator-sum matvec: the
same operations in the same order, so every output and every telemetry value must have the same bits.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_model.controllers import ch5 as ch5_mod
from firmware_model.controllers import ch6 as ch6_mod
from firmware_model.controllers.common import norm, weight_W, weight_z


def _bits(x):
    if isinstance(x, dict):
        return {k: _bits(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_bits(v) for v in x]
    return float(x).hex()


def _matvec(M, v):
    return [sum(M[r][c] * v[c] for c in range(len(v))) for r in range(len(M))]


def _ch6_lower_reference(ctl, k, t_ns, q, dq):
    """Ch6Hierarchical.update_lower as (6.11)-(6.13), (6.21)-(6.25) read, through the helpers."""
    n, lam = ctl.n, ctl._lam
    qd, dqd = ctl.desired_interpolated(t_ns)
    s = [(dq[j] - dqd[j]) + lam * (q[j] - qd[j]) for j in range(n)]
    u_L, M, g = ctl._active
    ns = norm(s)
    W = weight_W(ns, ctl._delta, ctl._p)
    W_gain = W * (g + ctl._k) * ctl._inv_alpha
    u_R = [0.0] * n if ns == 0.0 else [(-W_gain / ns) * x for x in _matvec(M, s)]
    u = [a + b for a, b in zip(u_L, u_R, strict=True)]
    ctl._last_meas = (t_ns, list(q), list(dq))
    ctl._last = (s, W_gain, W, u_L, u_R, u)
    return list(u)


def _ch6_telemetry_reference(ctl):
    """Ch6Hierarchical.telemetry: e, de against the full trajectory evaluation at the last lower tick."""
    t_ns, q, dq = ctl._last_meas
    qd, dqd, _ = ctl.trajectory.eval(t_ns * 1e-9)
    s, W_gain, W, u_L, u_R, u = ctl._last
    return {"e": [a - b for a, b in zip(q, qd, strict=True)], "de": [a - b for a, b in zip(dq, dqd, strict=True)],
            "s": s, "switching_gain": W_gain, "weight": W, "u_linearizing": u_L, "u_robust": u_R, "u": u}  # fmt: skip


def _ch5_lower_reference(ctl, k, t_ns, q, dq):
    """Ch5DigitalRobust.update_lower in its per-vector form (one comprehension per quantity)."""
    n, lam = ctl.n, ctl._lam
    qd0, vd0 = ctl._xd(t_ns)
    t_next = t_ns + ctl.lower_period_ns
    qd1, vd1 = ctl._xd(t_next)
    ctl._cache_t_ns, ctl._cache_xd = t_next, (qd1, vd1)
    if ctl._thM is None:
        thM, vM = list(qd0), list(vd0)
    else:
        thM, vM = ctl._thM, ctl._vM
        if k > ctl._kM:
            thM, vM = ctl._catch_up(thM, vM, ctl._kM, k, t_ns)
    c1, c2 = ctl._c
    k1, k2 = ctl._k1, ctl._k2
    uM = ctl._u_M(qd0, vd0, qd1, vd1)
    e = [x - m for x, m in zip(q, thM, strict=True)]
    ev = [lam * v - m for v, m in zip(dq, vM, strict=True)]
    s = [c1 * a + c2 * b for a, b in zip(e, ev, strict=True)]
    acc = [um + k1 * x + k2 * lam * v for um, x, v in zip(uM, q, dq, strict=True)]
    norm_e = norm(e + ev)
    M = ctl.model.mass_matrix(ctl.phi_hat, q)
    h = ctl.model.bias(ctl.phi_hat, q, dq)
    u_L = [hr + x for hr, x in zip(h, _matvec(M, acc), strict=True)]
    z = weight_z(norm_e, ctl._zeta, ctl._kappa)
    sg = z * ctl._gain
    ns = norm(s)
    u_R = [0.0] * n if ns == 0.0 else [(-sg * ctl._inv_alpha / ns) * x for x in _matvec(M, s)]
    u = [a + b for a, b in zip(u_L, u_R, strict=True)]
    ctl._thM, ctl._vM = ctl._step_M(thM, vM, uM)
    ctl._kM = k + 1
    inv_lam = 1.0 / lam
    tel = {"e": e, "de": [v * inv_lam for v in ev], "s": s, "switching_gain": sg, "weight": z, "u_linearizing": u_L,
           "u_robust": u_R, "u": u, "theta_M": list(thM), "dtheta_M": [v * inv_lam for v in vM], "u_M": uM}  # fmt: skip
    return list(u), tel


def _inputs(ctl, ticks, rng, scale):
    """(k, t_ns, q, dq) near the desired path: noise of `scale`, exact desired values on some ticks (s = 0)
    and an exact negative-zero velocity error, and a few skipped ticks (k jumps)."""
    T = ctl.lower_period_ns
    k = 0
    out = []
    for i in range(ticks):
        t = k * T
        qd, dqd, _ = ctl.trajectory.eval(t * 1e-9)
        if i % 7 == 3:
            q, dq = list(qd), list(dqd)
        else:
            q = (np.array(qd) + rng.normal(scale=scale, size=len(qd))).tolist()
            dq = (np.array(dqd) + rng.normal(scale=10 * scale, size=len(qd))).tolist()
        out.append((k, t, q, dq))
        k += 1 + (i % 11 == 5)  # a skipped tick now and then
    return out


def _check_ch6(fast, plain, scale):
    assert type(fast) is ch6_mod.Ch6Hierarchical
    R = fast.upper_ratio
    seen_zero = seen_inner = 0
    for k, t, q, dq in _inputs(fast, 200, np.random.default_rng(1), scale):
        for c in (fast, plain):
            if k % R == 0:
                c.update_upper(k // R, t, q, dq)
        got = fast.update_lower(k, t, q, dq)
        want = _ch6_lower_reference(plain, k, t, q, dq)
        assert _bits(got) == _bits(want)
        assert _bits(fast.telemetry()) == _bits(_ch6_telemetry_reference(plain))
        ns = norm(plain._last[0])
        seen_zero += ns == 0.0
        seen_inner += 0.0 < ns <= plain._delta
    assert seen_inner or scale >= 1e-2  # both branches of W (6.22) and psi(0) (6.25) were taken
    assert seen_zero or scale > 0.0


@pytest.mark.parametrize("example", ["ch6_case_ii", "ch6_case_iii"])
@pytest.mark.parametrize("scale", [0.0, 1e-6, 1e-4, 1e-2])
def test_ch6_lower_loop_equals_its_plain_form(example, scale):
    """The 3-DOF examples: the written-out 3-joint path (Ch6Hierarchical._lower3)."""
    from hil import compose, config

    cfg = config.load(example)
    design = compose.design_of(cfg)
    _check_ch6(compose.firmware_of(cfg, design).controller, compose.firmware_of(cfg, design).controller, scale)


@pytest.mark.parametrize("scale", [0.0, 1e-6, 1e-4, 1e-2])
def test_ch6_lower_loop_of_other_joint_counts_equals_its_plain_form(scale):
    """A 2-joint arm: the general path of Ch6Hierarchical.update_lower."""
    from firmware_model.trajectory import Cosine
    from plant_sim.models import TwoLinkPlanar

    two = TwoLinkPlanar()
    phi = two.phi_from_physical(dict(m1=5.0, I1=0.104, l1=0.5, lg1=0.25, l2=0.5, lg2=0.25, m2=6.0, I2=0.125))
    traj = Cosine((0.0, -1.0), (-0.5, -0.5), math.pi / 3.0)
    params = ch6_mod.Ch6Params(500_000, 16, 1.0, 0.58, (1.0, 0.5, 0.7, 0.2), 0.3, 0.0045, 8e-6, 1.0)
    fast, plain = (ch6_mod.Ch6Hierarchical(two, phi, traj, params) for _ in range(2))
    assert fast.n == 2
    _check_ch6(fast, plain, scale)


def _check_ch5(fast, plain, scale):
    assert type(fast) is ch5_mod.Ch5DigitalRobust
    for k, t, q, dq in _inputs(fast, 200, np.random.default_rng(2), scale):
        got = fast.update_lower(k, t, q, dq)
        want, tel = _ch5_lower_reference(plain, k, t, q, dq)
        assert _bits(got) == _bits(want)
        assert _bits(fast.telemetry()) == _bits(tel)
        assert _bits([fast._thM, fast._vM]) == _bits([plain._thM, plain._vM])
    assert math.isfinite(fast._thM[0])


@pytest.mark.parametrize("example", ["ch5_fig5_4", "ch5_fig5_5"])
@pytest.mark.parametrize("scale", [0.0, 1e-6, 1e-3])
def test_ch5_lower_loop_equals_its_plain_form(example, scale):
    """The 2-link examples: the written-out 2-joint path (Ch5DigitalRobust._lower2)."""
    from hil import compose, config

    cfg = config.load(example)
    design = compose.design_of(cfg)
    fast, plain = compose.firmware_of(cfg, design).controller, compose.firmware_of(cfg, design).controller
    assert fast.n == 2
    _check_ch5(fast, plain, scale)


@pytest.mark.parametrize("scale", [0.0, 1e-6, 1e-3])
def test_ch5_lower_loop_of_other_joint_counts_equals_its_plain_form(scale):
    """A 3-DOF arm: the general path of Ch5DigitalRobust.update_lower."""
    from firmware_model.trajectory import Cosine
    from plant_sim.models import ThreeDof

    three = ThreeDof()
    known = dict(I1z=0.4, m2=8.0, I2x=0.4, I2y=0.4, I2z=0.4, lg2=0.25, la=0.5, lg3=0.25)
    phi = three.phi_from_physical({**known, "m3": 9.0, "I3x": 0.6, "I3y": 0.6, "I3z": 0.6})
    traj = Cosine((-1.0, 0.0, -1.0), (0.5, -0.5, -0.5), math.pi / 3.0)
    params = ch5_mod.Ch5Params(1_000_000, 1.0, -1.0, -1.0, 0.01, 0.0, 0.01, 1.032, 0.47, 0.992, 0.01, 1.0)
    fast, plain = (ch5_mod.Ch5DigitalRobust(three, phi, traj, params) for _ in range(2))
    assert fast.n == 3
    _check_ch5(fast, plain, scale)
