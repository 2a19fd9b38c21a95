"""After skipped ticks (real-time overruns) the Ch.5 reference model (5.32) stays on the sample grid."""

import math

from firmware_model.controllers import Ch5DigitalRobust, Ch5Params
from firmware_model.trajectory import Cosine
from plant_sim.models import TwoLinkPlanar


def make():
    model = TwoLinkPlanar()
    phi = model.phi_from_physical({"m1": 5, "I1": 0.104, "l1": 0.5, "lg1": 0.25, "m2": 6, "I2": 0.125, "l2": 0.5, "lg2": 0.25})
    traj = Cosine((0.0, -1.0), (-0.5, -0.5), math.pi / 3)
    p = Ch5Params(period_ns=1_000_000, lam=1.0, k1=-1.0, k2=-1.0, q1=0.01, q2=0.0, q3=0.01,
                  alpha_m=1.032, g_bar=0.47, w=0.992)  # fmt: skip
    return Ch5DigitalRobust(model, phi, traj, p), traj


def test_reference_model_catches_up_over_skipped_ticks():
    every, traj = make()
    skipping, _ = make()
    T = every.lower_period_ns
    for k in range(6):
        q, dq, _ = traj.eval(k * T * 1e-9)
        q = [q[0] + 0.01, q[1]]
        u_every = every.update_lower(k, k * T, q, dq)
        if k in (0, 5):  # ticks 1-4 missed
            u_skip = skipping.update_lower(k, k * T, q, dq)
    assert every.telemetry()["theta_M"] == skipping.telemetry()["theta_M"]
    assert every.telemetry()["dtheta_M"] == skipping.telemetry()["dtheta_M"]
    assert u_every == u_skip
