"""Fixed-step integrators for the arm dynamics with the torque held over the step (zero-order hold).

The state is (q, dq) and the right-hand side is (dq, ddq) with

    M(phi, q) ddq + h(phi, q, dq) = u - b * dq

where b * dq is optional per-joint viscous friction.  Friction is a plant property, not part of the
arm model (the firmware's model has none), so it is folded into the torque here rather than into
ArmModel.accel.

Everything is plain float lists: at n <= 3 a numpy array op costs more than the whole scalar
expression.  Steppers take h in seconds; the Plant converts from integer nanoseconds.

Two interfaces:
  * `rk4_step(model, phi, q, dq, u, h, friction=None)` / `euler_step(...)`: plain functions, the
    reference the tests compare against;
  * `make_stepper(name, model, phi, friction)`: returns `step(q, dq, u, h) -> (q, dq)` with the
    model, phi and friction bound once, specialised for n = 2 and n = 3 (unrolled, no per-stage
    list comprehensions).  This is the Plant's hot path; it computes bit-for-bit the same
    arithmetic as the plain functions, which the tests check.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Callable, Sequence

from .models.base import ArmModel, Vector

State = tuple[list[float], list[float]]
Stepper = Callable[[Vector, Vector, Vector, float], State]


def _u_eff(u: Vector, friction: Sequence[float] | None, dq: Vector) -> Vector:
    if friction is None:
        return u
    return [ui - bi * di for ui, bi, di in zip(u, friction, dq, strict=True)]


def rk4_step(
    model: ArmModel,
    phi: Vector,
    q: Vector,
    dq: Vector,
    u: Vector,
    h: float,
    friction: Sequence[float] | None = None,
) -> State:
    """One classical Runge-Kutta step of length h [s] with u held constant over the step."""
    acc = model.accel
    hh = 0.5 * h
    k1q = dq
    k1v = acc(phi, q, dq, _u_eff(u, friction, dq))
    q2 = [a + hh * b for a, b in zip(q, k1q, strict=True)]
    k2q = [a + hh * b for a, b in zip(dq, k1v, strict=True)]
    k2v = acc(phi, q2, k2q, _u_eff(u, friction, k2q))
    q3 = [a + hh * b for a, b in zip(q, k2q, strict=True)]
    k3q = [a + hh * b for a, b in zip(dq, k2v, strict=True)]
    k3v = acc(phi, q3, k3q, _u_eff(u, friction, k3q))
    q4 = [a + h * b for a, b in zip(q, k3q, strict=True)]
    k4q = [a + h * b for a, b in zip(dq, k3v, strict=True)]
    k4v = acc(phi, q4, k4q, _u_eff(u, friction, k4q))
    h6 = h / 6.0
    qn = [x + h6 * (a + 2.0 * b + 2.0 * c + d) for x, a, b, c, d in zip(q, k1q, k2q, k3q, k4q, strict=True)]
    dqn = [x + h6 * (a + 2.0 * b + 2.0 * c + d) for x, a, b, c, d in zip(dq, k1v, k2v, k3v, k4v, strict=True)]
    return qn, dqn


def euler_step(
    model: ArmModel,
    phi: Vector,
    q: Vector,
    dq: Vector,
    u: Vector,
    h: float,
    friction: Sequence[float] | None = None,
) -> State:
    """One explicit Euler step (the integrator of the thesis simulations, sec. 5.5: 0.1 ms)."""
    a = model.accel(phi, q, dq, _u_eff(u, friction, dq))
    return [x + h * v for x, v in zip(q, dq, strict=True)], [v + h * w for v, w in zip(dq, a, strict=True)]


INTEGRATORS: dict[str, Callable[..., State]] = {"rk4": rk4_step, "euler": euler_step}


def _normalise_friction(model: ArmModel, friction: Sequence[float] | None) -> tuple[float, ...] | None:
    if friction is None:
        return None
    b = tuple(float(x) for x in friction)
    if len(b) != model.n:
        raise ValueError(f"friction has {len(b)} entries, model {model.name} has {model.n} joints")
    if any(x < 0.0 for x in b):
        raise ValueError("viscous friction coefficients must be >= 0 (negative ones inject energy)")
    # all-zero friction is the same dynamics; dropping it keeps the hot path free of the extra term
    return b if any(b) else None


def make_stepper(name: str, model: ArmModel, phi: Vector, friction: Sequence[float] | None = None) -> Stepper:
    """`step(q, dq, u, h) -> (q, dq)` for integrator `name` with model, phi and friction bound."""
    if name not in INTEGRATORS:
        raise KeyError(f"unknown integrator {name!r} (known: {', '.join(sorted(INTEGRATORS))})")
    b = _normalise_friction(model, friction)
    phi = tuple(float(x) for x in phi)
    n = model.n
    if name == "rk4" and b is None:
        # the model's bound kernel (no per-call phi unpacking, tuple building or attribute lookups)
        kernel = model.accel_kernel(phi)
        if kernel is not None:
            if model.name == "three_dof":
                return _rk4_three_dof(kernel)
            if model.name == "two_link_planar":
                return _rk4_two_link(kernel)
    if name == "rk4" and n == 3:
        return _rk4_3(model, phi, b)
    if name == "rk4" and n == 2:
        return _rk4_2(model, phi, b)
    fn = INTEGRATORS[name]

    def step(q: Vector, dq: Vector, u: Vector, h: float) -> State:
        return fn(model, phi, q, dq, u, h, b)

    return step


# The unrolled steppers below repeat the arithmetic of rk4_step operation by operation (same
# operand order, so the same rounding): the Plant and the reference function agree exactly.


def _rk4_3(model: ArmModel, phi: tuple[float, ...], b: tuple[float, ...] | None) -> Stepper:
    acc = model.accel
    if b is None:

        def step(q: Vector, dq: Vector, u: Vector, h: float) -> State:
            hh = 0.5 * h
            q0, q1, q2 = q
            v0, v1, v2 = dq
            a0, a1, a2 = acc(phi, q, dq, u)
            w0 = v0 + hh * a0
            w1 = v1 + hh * a1
            w2 = v2 + hh * a2
            b0, b1, b2 = acc(phi, (q0 + hh * v0, q1 + hh * v1, q2 + hh * v2), (w0, w1, w2), u)
            x0 = v0 + hh * b0
            x1 = v1 + hh * b1
            x2 = v2 + hh * b2
            c0, c1, c2 = acc(phi, (q0 + hh * w0, q1 + hh * w1, q2 + hh * w2), (x0, x1, x2), u)
            y0 = v0 + h * c0
            y1 = v1 + h * c1
            y2 = v2 + h * c2
            d0, d1, d2 = acc(phi, (q0 + h * x0, q1 + h * x1, q2 + h * x2), (y0, y1, y2), u)
            h6 = h / 6.0
            return (
                [
                    q0 + h6 * (v0 + 2.0 * w0 + 2.0 * x0 + y0),
                    q1 + h6 * (v1 + 2.0 * w1 + 2.0 * x1 + y1),
                    q2 + h6 * (v2 + 2.0 * w2 + 2.0 * x2 + y2),
                ],
                [
                    v0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0),
                    v1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
                    v2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
                ],
            )

        return step

    f0, f1, f2 = b

    def step_f(q: Vector, dq: Vector, u: Vector, h: float) -> State:
        hh = 0.5 * h
        u0, u1, u2 = u
        q0, q1, q2 = q
        v0, v1, v2 = dq
        a0, a1, a2 = acc(phi, q, dq, (u0 - f0 * v0, u1 - f1 * v1, u2 - f2 * v2))
        w0 = v0 + hh * a0
        w1 = v1 + hh * a1
        w2 = v2 + hh * a2
        b0, b1, b2 = acc(
            phi,
            (q0 + hh * v0, q1 + hh * v1, q2 + hh * v2),
            (w0, w1, w2),
            (u0 - f0 * w0, u1 - f1 * w1, u2 - f2 * w2),
        )
        x0 = v0 + hh * b0
        x1 = v1 + hh * b1
        x2 = v2 + hh * b2
        c0, c1, c2 = acc(
            phi,
            (q0 + hh * w0, q1 + hh * w1, q2 + hh * w2),
            (x0, x1, x2),
            (u0 - f0 * x0, u1 - f1 * x1, u2 - f2 * x2),
        )
        y0 = v0 + h * c0
        y1 = v1 + h * c1
        y2 = v2 + h * c2
        d0, d1, d2 = acc(
            phi,
            (q0 + h * x0, q1 + h * x1, q2 + h * x2),
            (y0, y1, y2),
            (u0 - f0 * y0, u1 - f1 * y1, u2 - f2 * y2),
        )
        h6 = h / 6.0
        return (
            [
                q0 + h6 * (v0 + 2.0 * w0 + 2.0 * x0 + y0),
                q1 + h6 * (v1 + 2.0 * w1 + 2.0 * x1 + y1),
                q2 + h6 * (v2 + 2.0 * w2 + 2.0 * x2 + y2),
            ],
            [
                v0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0),
                v1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
                v2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
            ],
        )

    return step_f


def _rk4_2(model: ArmModel, phi: tuple[float, ...], b: tuple[float, ...] | None) -> Stepper:
    acc = model.accel
    f0, f1 = b if b is not None else (0.0, 0.0)
    has_f = b is not None

    def step(q: Vector, dq: Vector, u: Vector, h: float) -> State:
        hh = 0.5 * h
        q0, q1 = q
        v0, v1 = dq
        if has_f:
            u0, u1 = u
            a0, a1 = acc(phi, q, dq, (u0 - f0 * v0, u1 - f1 * v1))
        else:
            a0, a1 = acc(phi, q, dq, u)
        w0 = v0 + hh * a0
        w1 = v1 + hh * a1
        uu = (u0 - f0 * w0, u1 - f1 * w1) if has_f else u
        b0, b1 = acc(phi, (q0 + hh * v0, q1 + hh * v1), (w0, w1), uu)
        x0 = v0 + hh * b0
        x1 = v1 + hh * b1
        uu = (u0 - f0 * x0, u1 - f1 * x1) if has_f else u
        c0, c1 = acc(phi, (q0 + hh * w0, q1 + hh * w1), (x0, x1), uu)
        y0 = v0 + h * c0
        y1 = v1 + h * c1
        uu = (u0 - f0 * y0, u1 - f1 * y1) if has_f else u
        d0, d1 = acc(phi, (q0 + h * x0, q1 + h * x1), (y0, y1), uu)
        h6 = h / 6.0
        return (
            [q0 + h6 * (v0 + 2.0 * w0 + 2.0 * x0 + y0), q1 + h6 * (v1 + 2.0 * w1 + 2.0 * x1 + y1)],
            [v0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0), v1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)],
        )

    return step


# Steppers over a model's accel_kernel (see ArmModel.accel_kernel): the same stages as rk4_step,
# operation by operation, with the state unpacked once per step.  Neither arm's dynamics depend on
# q0 (the base joint's angle), so the stages' q0 values are not formed; q0 advances in the final sum.


def _rk4_three_dof(acc) -> Stepper:
    def step(q: Vector, dq: Vector, u: Vector, h: float) -> State:
        hh = 0.5 * h
        q0, q1, q2 = q
        v0, v1, v2 = dq
        u0, u1, u2 = u
        a0, a1, a2 = acc(q1, q2, v0, v1, v2, u0, u1, u2)
        w0 = v0 + hh * a0
        w1 = v1 + hh * a1
        w2 = v2 + hh * a2
        b0, b1, b2 = acc(q1 + hh * v1, q2 + hh * v2, w0, w1, w2, u0, u1, u2)
        x0 = v0 + hh * b0
        x1 = v1 + hh * b1
        x2 = v2 + hh * b2
        c0, c1, c2 = acc(q1 + hh * w1, q2 + hh * w2, x0, x1, x2, u0, u1, u2)
        y0 = v0 + h * c0
        y1 = v1 + h * c1
        y2 = v2 + h * c2
        d0, d1, d2 = acc(q1 + h * x1, q2 + h * x2, y0, y1, y2, u0, u1, u2)
        h6 = h / 6.0
        return (
            [
                q0 + h6 * (v0 + 2.0 * w0 + 2.0 * x0 + y0),
                q1 + h6 * (v1 + 2.0 * w1 + 2.0 * x1 + y1),
                q2 + h6 * (v2 + 2.0 * w2 + 2.0 * x2 + y2),
            ],
            [
                v0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0),
                v1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
                v2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
            ],
        )

    return step


def _rk4_two_link(acc) -> Stepper:
    def step(q: Vector, dq: Vector, u: Vector, h: float) -> State:
        hh = 0.5 * h
        q0, q1 = q
        v0, v1 = dq
        u0, u1 = u
        a0, a1 = acc(q1, v0, v1, u0, u1)
        w0 = v0 + hh * a0
        w1 = v1 + hh * a1
        b0, b1 = acc(q1 + hh * v1, w0, w1, u0, u1)
        x0 = v0 + hh * b0
        x1 = v1 + hh * b1
        c0, c1 = acc(q1 + hh * w1, x0, x1, u0, u1)
        y0 = v0 + h * c0
        y1 = v1 + h * c1
        d0, d1 = acc(q1 + h * x1, y0, y1, u0, u1)
        h6 = h / 6.0
        return (
            [q0 + h6 * (v0 + 2.0 * w0 + 2.0 * x0 + y0), q1 + h6 * (v1 + 2.0 * w1 + 2.0 * x1 + y1)],
            [v0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0), v1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)],
        )

    return step


# The fused multi-step RK4: `multistep(q, dq, u, h, steps, box, stop, qs_append, dqs_append) -> (q, dq)`
# runs `steps` steps of length h under u, with the model's kernel_source written out in each of the four
# stages and the state kept in locals between steps: no per-step or per-stage call, tuple or unpacking
# (the plant's sub-step loop spends a third of its time on those).  The same stages, operation by
# operation, as the kernel steppers above (tests/plant_sim/test_integrators checks it bit for bit).
# box = (-lim0, lim0, -lim1, lim1, ..) or None: after a step with any joint outside it (or NaN), the
# plant's stop rule `stop(q_before, q, dq) -> (q, dq)` decides; qs_append / dqs_append (or None) get
# every step's new q and dq.  States are tuples here (as cheap to build as lists, and a tuple of floats
# leaves the garbage collector's tracking at its first collection: a recorder may keep millions).
Multistep = Callable[..., State]

_MULTISTEP_NAMES = re.compile(r"\b(q\d|v\d|w\d|x\d|y\d|k[abcd]\d|n[qv]\d|hh|h6|h|u|q|dq|steps|box|stop|lo\d|hi\d|"
                              r"qs_append|dqs_append|nq|ndq|_)\b")  # fmt: skip


def make_multistep(name: str, model: ArmModel, phi: Vector, friction: Sequence[float] | None = None) -> Multistep | None:
    """The fused RK4 for a frictionless model with a kernel_source, else None (use make_stepper)."""
    if name != "rk4" or _normalise_friction(model, friction) is not None or model.kernel_source is None:
        return None
    consts = model.kernel_constants(phi)
    source, code = _multistep_code(model.name, model.n, tuple(model.kernel_positions), model.kernel_source.strip(),
                                   tuple(consts))  # fmt: skip
    ns: dict = {"_K": consts, "_sin": math.sin, "_cos": math.cos}
    exec(code, ns)  # noqa: S102 (our own source text)
    fn = ns["multistep"]
    fn.source = source  # what runs, for reading and debugging
    return fn


@functools.lru_cache(maxsize=16)
def _multistep_code(model_name: str, n: int, pos: tuple[int, ...], src: str, consts: tuple[str, ...]):
    """(source, code object) of the fused RK4 for one kernel: generated and compiled once per process,
    each Plant then only binds its constants (a compile costs milliseconds, a Plant is made per run)."""
    assigned = {m.group(1) for m in re.finditer(r"^(\w+) =", src, re.M)}
    clash = sorted(x for x in assigned | set(consts) if _MULTISTEP_NAMES.fullmatch(x))
    if clash:
        raise ValueError(f"{model_name}.kernel_source uses the fused RK4's own names {clash}")
    J = range(n)

    def stage(xs: list[str], vs: list[str], out: str) -> list[str]:
        body = [f"X{i} = {x}" for i, x in zip(pos, xs, strict=True)] + [f"V{j} = {v}" for j, v in zip(J, vs, strict=True)]
        body += src.splitlines()
        return [re.sub(r"\bA(\d)\b", out + r"\1", line) for line in body]

    lines = ["hh = 0.5 * h", "h6 = h / 6.0", f"{', '.join(f'q{j}' for j in J)}, = q",
             f"{', '.join(f'v{j}' for j in J)}, = dq", f"{', '.join(f'U{j}' for j in J)}, = u", "nq, ndq = q, dq",
             "if box is not None:", f"    {', '.join(f'lo{j}, hi{j}' for j in J)} = box", "for _ in range(steps):"]  # fmt: skip
    loop = stage([f"q{i}" for i in pos], [f"v{j}" for j in J], "ka")
    loop += [f"w{j} = v{j} + hh * ka{j}" for j in J]
    loop += stage([f"q{i} + hh * v{i}" for i in pos], [f"w{j}" for j in J], "kb")
    loop += [f"x{j} = v{j} + hh * kb{j}" for j in J]
    loop += stage([f"q{i} + hh * w{i}" for i in pos], [f"x{j}" for j in J], "kc")
    loop += [f"y{j} = v{j} + h * kc{j}" for j in J]
    loop += stage([f"q{i} + h * x{i}" for i in pos], [f"y{j}" for j in J], "kd")
    loop += [f"nq{j} = q{j} + h6 * (v{j} + 2.0 * w{j} + 2.0 * x{j} + y{j})" for j in J]
    loop += [f"nv{j} = v{j} + h6 * (ka{j} + 2.0 * kb{j} + 2.0 * kc{j} + kd{j})" for j in J]
    loop += [f"nq = ({', '.join(f'nq{j}' for j in J)},)", f"ndq = ({', '.join(f'nv{j}' for j in J)},)"]
    loop += [f"if box is not None and not ({' and '.join(f'lo{j} <= nq{j} <= hi{j}' for j in J)}):",
             f"    nq, ndq = stop([{', '.join(f'q{j}' for j in J)}], nq, ndq)",
             "    nq, ndq = tuple(nq), tuple(ndq)",
             f"    {', '.join(f'nq{j}' for j in J)}, = nq", f"    {', '.join(f'nv{j}' for j in J)}, = ndq",
             "if qs_append is not None:", "    qs_append(nq)", "    dqs_append(ndq)"]  # fmt: skip
    loop += [f"{', '.join(f'q{j}' for j in J)} = {', '.join(f'nq{j}' for j in J)}",
             f"{', '.join(f'v{j}' for j in J)} = {', '.join(f'nv{j}' for j in J)}"]  # fmt: skip
    lines += [f"    {line}" for line in loop] + ["return nq, ndq"]
    kw = ", ".join(f"{k}=_K[{k!r}]" for k in consts)
    code = (f"def multistep(q, dq, u, h, steps, box=None, stop=None, qs_append=None, dqs_append=None, *, {kw}, "
            f"sin=_sin, cos=_cos):\n" + "".join(f"    {line}\n" for line in lines))  # fmt: skip
    return code, compile(code, f"<{model_name} fused rk4>", "exec")
