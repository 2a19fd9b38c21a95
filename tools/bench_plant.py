"""Benchmark of the plant's hot path (not a test: timing belongs here, never in tests/).

    python tools/bench_plant.py [--reps N]

Times single calls with perf_counter_ns and prints p50 / p99 / max in microseconds:
  * one RK4 step of each arm through the bound stepper the Plant uses (make_stepper),
  * the same through the plain reference function rk4_step, for comparison,
  * Plant.advance_to by one sub-step (stepper + bookkeeping), with and without a recorder hook,
  * Plant.advance_to over 1000 sub-steps in one call, per sub-step.
The target is one RK4 step of the 3-DOF arm <= 40 us; it is judged on p99, since a real-time
loop has to absorb the tail, not the median.  Exit status 1 if it is missed.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from plant_sim import Plant, get_model, make_stepper, rk4_step  # noqa: E402

TARGET_US = 40.0

PARAMS = {
    # thesis Tables 5.1/5.2 and 6.3/6.4, real values
    "two_link_planar": {"m1": 5.0, "I1": 0.104, "l1": 0.5, "lg1": 0.25, "m2": 5.0, "I2": 0.104, "l2": 0.5, "lg2": 0.25},
    "three_dof": {
        "I1z": 0.4, "m2": 8.0, "I2x": 0.4, "I2y": 0.4, "I2z": 0.4, "lg2": 0.25, "lg3": 0.25, "la": 0.5,
        "m3": 6.0, "I3x": 0.3, "I3y": 0.3, "I3z": 0.3,
    },
}  # fmt: skip


def percentiles(samples_ns: list[int]) -> tuple[float, float, float]:
    s = sorted(samples_ns)
    n = len(s)
    return s[n // 2] / 1e3, s[min(n - 1, math.ceil(0.99 * n) - 1)] / 1e3, s[-1] / 1e3


def timer_overhead_ns(reps: int) -> int:
    clock = time.perf_counter_ns
    samples = []
    for _ in range(reps):
        t0 = clock()
        samples.append(clock() - t0)
    samples.sort()
    return samples[len(samples) // 2]


def time_calls(fn, reps: int, warmup: int = 1000) -> list[int]:
    clock = time.perf_counter_ns
    for _ in range(warmup):
        fn()
    out = [0] * reps
    for i in range(reps):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def bench_model(name: str, reps: int) -> list[tuple[str, tuple[float, float, float]]]:
    model = get_model(name)
    phi = model.phi_from_physical(PARAMS[name])
    n = model.n
    q, dq, u = [0.3, -0.5, 0.9][:n], [0.4, 1.0, -0.6][:n], [1.0, -2.0, 0.5][:n]
    h = 1e-4
    substep = 100_000
    rows = []

    step = make_stepper("rk4", model, phi)
    rows.append(
        (f"{name}: RK4 step (make_stepper)", percentiles(time_calls(lambda: step(q, dq, u, h), reps)))
    )
    stepf = make_stepper("rk4", model, phi, friction=[0.1] * n)
    rows.append(
        (f"{name}: RK4 step, with friction", percentiles(time_calls(lambda: stepf(q, dq, u, h), reps)))
    )
    ref = percentiles(time_calls(lambda: rk4_step(model, phi, q, dq, u, h), reps))
    rows.append((f"{name}: RK4 step (rk4_step reference)", ref))
    euler = make_stepper("euler", model, phi)
    rows.append((f"{name}: Euler step", percentiles(time_calls(lambda: euler(q, dq, u, h), reps))))

    for label, hook in (("", None), (", recorder hook", _Recorder())):
        plant = Plant(model, phi, substep_ns=substep, q0=q, dq0=dq, on_substep=hook)
        plant.apply_torque(u)
        clock = [0]

        def one_substep(plant=plant, clock=clock):
            clock[0] += substep
            plant.advance_to(clock[0])

        rows.append(
            (f"{name}: Plant.advance_to one sub-step{label}", percentiles(time_calls(one_substep, reps)))
        )

    plant = Plant(model, phi, substep_ns=substep, q0=q, dq0=dq)
    plant.apply_torque(u)
    k = 1000
    clock = [0]

    def many():
        clock[0] += k * substep
        plant.advance_to(clock[0])

    per = [t // k for t in time_calls(many, max(10, reps // 200), warmup=2)]
    rows.append((f"{name}: Plant.advance_to x{k} sub-steps, per step", percentiles(per)))
    return rows


def bench(reps: int) -> bool:
    rows = bench_model("three_dof", reps) + bench_model("two_link_planar", reps)
    overhead = timer_overhead_ns(reps)
    width = max(len(r[0]) for r in rows)
    print(
        f"python {sys.version.split()[0]}, {reps} reps per row, timer overhead ~{overhead} ns (not subtracted)"
    )
    print(f"{'':{width}}  {'p50 us':>8} {'p99 us':>8} {'max us':>8}")
    for label, (p50, p99, mx) in rows:
        print(f"{label:{width}}  {p50:8.2f} {p99:8.2f} {mx:8.2f}")
    p50, p99, _ = rows[0][1]
    ok = p99 <= TARGET_US
    print(
        f"target: one RK4 step of the 3-DOF arm <= {TARGET_US:.0f} us (p99): "
        f"{'MET' if ok else 'MISSED'} (p50 {p50:.2f} us, p99 {p99:.2f} us)"
    )
    return ok


class _Recorder:
    """A minimal ground-truth logger, as a caller would attach it."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def __call__(self, t, q, dq, u) -> None:
        self.rows.append((t, q, dq, u))
        if len(self.rows) > 100_000:
            self.rows.clear()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=20_000, help="timed calls per row (default 20000)")
    args = ap.parse_args(argv)
    return 0 if bench(args.reps) else 1


if __name__ == "__main__":
    sys.exit(main())
