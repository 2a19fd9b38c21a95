"""Sampling helpers for the worst-case constants of the design procedures.

The thesis defines alpha_m, alpha_M, nu, g_bar, g_max (Ch.5) and alpha, beta, a_k (Ch.6) as
extrema over products of boxes (states, reachable sets, parameter box). They are estimated here by
seeded random search (`search`): every variable is a coordinate z in [-1, 1] of one normalised box;
a first batch is drawn with half of the coordinates snapped to a face (extrema of these smooth maps
sit on the boundary more often than not) and the parameter coordinates at a vertex half of the
time; then a few rounds of local perturbation around the best samples of each objective, clipped to
the box, polish the extremes. A sampled extremum is an inner estimate of the true sup/inf, so every
design reports the sample count and seed it used.

The arm model is injected (ArmModel duck type, plain-float methods); the batch helpers loop over
samples in Python and do the linear algebra on stacked numpy arrays, which at n <= 3 is fast
enough (~2-4 us per model call).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.optimize


def joint_vector(v: float | Sequence[float], n: int, name: str, positive: bool = True) -> np.ndarray:
    """A per-joint limit given as a scalar (all joints) or an n-sequence."""
    a = np.asarray(v, dtype=float)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have {n} elements, got shape {a.shape}")
    if positive and not np.all(a > 0.0):
        raise ValueError(f"{name} must be positive, got {a.tolist()}")
    return a


@dataclass(frozen=True)
class ParamBox:
    """Physical parameter box Omega_phi: the uncertain parameters span [lo, hi], the others are
    known and fixed at their nominal value. The nominal values give phi_hat."""

    names: tuple[str, ...]
    lo: np.ndarray
    hi: np.ndarray
    nominal: Mapping[str, float]

    @classmethod
    def build(
        cls, model: Any, nominal: Mapping[str, float], ranges: Mapping[str, Sequence[float]]
    ) -> ParamBox:
        missing = [k for k in model.physical_names if k not in nominal]
        if missing:
            raise ValueError(f"nominal parameters missing for {missing}")
        unknown = [k for k in list(nominal) + list(ranges) if k not in model.physical_names]
        if unknown:
            raise ValueError(f"parameters {unknown} are not physical parameters of {model.name}")
        names = tuple(k for k in model.physical_names if k in ranges)
        lo = np.array([float(ranges[k][0]) for k in names])
        hi = np.array([float(ranges[k][1]) for k in names])
        if np.any(lo > hi):
            raise ValueError(f"parameter ranges must have min <= max: {dict(ranges)}")
        return cls(names, lo, hi, {k: float(nominal[k]) for k in model.physical_names})

    @property
    def nominal_inside(self) -> bool:
        x = np.array([self.nominal[k] for k in self.names])
        return bool(np.all(self.lo <= x) and np.all(x <= self.hi))

    def physical(self, x: Sequence[float]) -> dict[str, float]:
        p = dict(self.nominal)
        p.update({k: float(v) for k, v in zip(self.names, x)})
        return p

    def corners(self) -> np.ndarray:
        if not self.names:
            return np.zeros((1, 0))
        return np.array(list(itertools.product(*zip(self.lo, self.hi))), dtype=float)

    def sample(self, rng: np.random.Generator, count: int, corner_fraction: float = 0.5) -> np.ndarray:
        """`count` points of the box: all vertices first, then vertices with probability
        `corner_fraction`, uniform interior points otherwise."""
        u = len(self.names)
        corners = self.corners()
        x = self.lo + (self.hi - self.lo) * rng.random((count, u))
        at_corner = rng.random(count) < corner_fraction
        x[at_corner] = corners[rng.integers(0, len(corners), int(at_corner.sum()))]
        k = min(count, len(corners))
        x[:k] = corners[:k]
        return x

    def phis(self, model: Any, x: np.ndarray) -> np.ndarray:
        """Base parameter vectors phi for rows of physical parameters (vertices repeat: cache them)."""
        cache: dict[tuple[float, ...], tuple[float, ...]] = {}
        out = []
        for row in x.tolist():
            key = tuple(row)
            phi = cache.get(key)
            if phi is None:
                phi = tuple(model.phi_from_physical(self.physical(row)))
                cache[key] = phi
            out.append(phi)
        return np.array(out, dtype=float).reshape(len(x), -1)

    def from_unit(self, z: np.ndarray) -> np.ndarray:
        """Physical values for normalised coordinates z in [-1, 1] (rows)."""
        return self.lo + 0.5 * (np.asarray(z) + 1.0) * (self.hi - self.lo)

    def unit_sample(self, rng: np.random.Generator, count: int, corner_fraction: float = 0.5) -> np.ndarray:
        """Normalised counterpart of `sample`: all vertices first, then vertices or uniform points."""
        u = len(self.names)
        z = rng.uniform(-1.0, 1.0, (count, u))
        if u == 0:
            return z
        at_corner = rng.random(count) < corner_fraction
        z[at_corner] = np.where(rng.random((int(at_corner.sum()), u)) < 0.5, -1.0, 1.0)
        corners = np.array(list(itertools.product((-1.0, 1.0), repeat=u))).reshape(-1, u)
        k = min(count, len(corners))
        z[:k] = corners[:k]
        return z

    def phi_hat(self, model: Any) -> tuple[float, ...]:
        return tuple(float(v) for v in model.phi_from_physical(dict(self.nominal)))


class Layout:
    """Named blocks of the coordinates z of one normalised search box."""

    def __init__(self) -> None:
        self.blocks: dict[str, tuple[slice, tuple[int, ...]]] = {}
        self.dim = 0

    def add(self, name: str, *shape: int) -> None:
        size = int(np.prod(shape)) if shape else 1
        self.blocks[name] = (slice(self.dim, self.dim + size), tuple(shape))
        self.dim += size

    def get(self, z: np.ndarray, name: str) -> np.ndarray:
        sl, shape = self.blocks[name]
        return z[:, sl].reshape((len(z), *shape))

    def set(self, z: np.ndarray, name: str, value: np.ndarray) -> None:
        sl, _ = self.blocks[name]
        z[:, sl] = np.asarray(value).reshape(len(z), -1)

    def mask(self, *names: str) -> np.ndarray:
        m = np.zeros(self.dim, dtype=bool)
        for name in names:
            m[self.blocks[name][0]] = True
        return m


def box_offsets(rng: np.random.Generator, shape: tuple[int, ...], edge_prob: float = 0.5) -> np.ndarray:
    """Uniform in [-1, 1] per coordinate, each coordinate snapped to +-1 with probability edge_prob."""
    u = rng.uniform(-1.0, 1.0, shape)
    snap = rng.random(shape) < edge_prob
    u[snap] = np.where(u[snap] < 0.0, -1.0, 1.0)
    return u


def stratified(rng: np.random.Generator, count: int, lo: float, hi: float) -> np.ndarray:
    """One uniform point per equal sub-interval of [lo, hi], shuffled: even coverage of time."""
    t = lo + (hi - lo) * (np.arange(count) + rng.random(count)) / count
    rng.shuffle(t)
    return t


def trajectory_samples(traj: Any, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    many = getattr(traj, "eval_many", None)
    if many is not None:
        return many(ts)
    q, dq, ddq = zip(*(traj.eval(float(t)) for t in ts))
    return np.array(q, dtype=float), np.array(dq, dtype=float), np.array(ddq, dtype=float)


def _phi_rows(phi: np.ndarray | Sequence[float], count: int) -> list:
    a = np.asarray(phi, dtype=float)
    if a.ndim == 1:
        t = tuple(a.tolist())
        return [t] * count
    return [tuple(r) for r in a.tolist()]


def mass_matrices(model: Any, phi: np.ndarray | Sequence[float], q: np.ndarray) -> np.ndarray:
    """M(phi, q) for stacked q [N, n]; phi is one vector or one per sample [N, p]. The model's batched
    form where it has one (bit for bit its scalar `mass_matrix`), else one call per sample."""
    batch = getattr(model, "mass_matrices", None)
    if batch is not None:
        return batch(phi, np.asarray(q, dtype=float))
    mm = model.mass_matrix
    return np.array([mm(p, x) for p, x in zip(_phi_rows(phi, len(q)), q.tolist())], dtype=float)


def biases(model: Any, phi: np.ndarray | Sequence[float], q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    batch = getattr(model, "biases", None)
    if batch is not None:
        return batch(phi, np.asarray(q, dtype=float), np.asarray(dq, dtype=float))
    b = model.bias
    return np.array(
        [b(p, x, v) for p, x, v in zip(_phi_rows(phi, len(q)), q.tolist(), dq.tolist())], dtype=float
    )


def regressors(model: Any, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
    y = model.regressor
    return np.array([y(x, v, a) for x, v, a in zip(q.tolist(), dq.tolist(), ddq.tolist())], dtype=float)


def E_matrices(model: Any, phi: np.ndarray) -> np.ndarray:
    cache: dict[tuple[float, ...], Any] = {}
    out = []
    for p in _phi_rows(phi, len(phi)):
        e = cache.get(p)
        if e is None:
            e = model.E(p)
            cache[p] = e
        out.append(e)
    return np.array(out, dtype=float)


def rowwise_dynamics(
    model: Any, phi: np.ndarray, xi: np.ndarray, zeta: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """The mean-value quantities of (5.24)-(5.25): row k of N~ is row k of M(phi, xi^k)^-1 and
    f~_k = {M^-1(phi, xi^k) h(phi, xi^k, zeta^k)}_k, each row at its own point.
    xi, zeta: [N, n (row k), n]. Returns (N~ [N, n, n], f~ [N, n] or None)."""
    count, n, _ = xi.shape
    N = np.empty((count, n, n))
    f = np.empty((count, n)) if zeta is not None else None
    for k in range(n):
        inv = np.linalg.inv(mass_matrices(model, phi, xi[:, k, :]))
        N[:, k, :] = inv[:, k, :]
        if zeta is not None:
            h = biases(model, phi, xi[:, k, :], zeta[:, k, :])
            f[:, k] = np.einsum("ij,ij->i", inv[:, k, :], h)
    return N, f


def row_box_points(
    model: Any, phi: np.ndarray, q: np.ndarray, dq: np.ndarray, rq: np.ndarray, rdq: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(M^-1, h) of the true dynamics at the centre (q, dq) and at +-r along each of the 2n axes
    of Pi_p x Pi_v, in that order: centre, then (+, -) per axis. See `row_box_sup`."""
    n = q.shape[1]
    shifts = [(np.zeros_like(q), np.zeros_like(dq))]
    for c in range(2 * n):
        for sign in (1.0, -1.0):
            sq, sdq = np.zeros_like(q), np.zeros_like(dq)
            if c < n:
                sq[:, c] = sign * rq[c]
            else:
                sdq[:, c - n] = sign * rdq[c - n]
            shifts.append((sq, sdq))
    out = []
    for sq, sdq in shifts:
        qq, dd = q + sq, dq + sdq
        out.append((np.linalg.inv(mass_matrices(model, phi, qq)), biases(model, phi, qq, dd)))
    return out


def row_box_sup(values: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-row sup of |v_k| and range of v_k over the box, to first order in the half-widths.

    For the mean-value quantities (5.24)-(5.26) row k is evaluated at its own point of the box
    Pi_p x Pi_v, independently of the other rows, so the sup of a norm decouples row by row. The
    half-widths are dtheta_max T and ddtheta_max T (~1e-3), so the first-order range
    sum_c |v_k(x + r_c e_c) - v_k(x - r_c e_c)| is exact up to O(T^2) and needs no sampling.
    `values` follows `row_box_points`. Returns (sup |v_k|, range of v_k), both [N, n]."""
    centre = values[0]
    span = np.zeros_like(centre)
    for i in range(1, len(values), 2):
        span += np.abs(values[i] - values[i + 1])
    return np.abs(centre) + 0.5 * span, span


def sym_min_eig(A: np.ndarray) -> np.ndarray:
    """lambda_m of the symmetric part, per stacked matrix."""
    return np.linalg.eigvalsh(0.5 * (A + np.swapaxes(A, -1, -2)))[..., 0]


def spectral_norm(A: np.ndarray) -> np.ndarray:
    """Largest singular value per stacked matrix (the thesis's lambda_M of a non-symmetric matrix)."""
    return np.linalg.norm(A, ord=2, axis=(-2, -1))


def matvec(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    return np.einsum("nij,nj->ni", A, x)


def describe(box: ParamBox, x: np.ndarray, **state: np.ndarray) -> dict[str, Any]:
    """Where a worst case was attained: the parameter values and state, for the record."""
    d: dict[str, Any] = {k: round(float(v), 6) for k, v in zip(box.names, x)}
    for k, v in state.items():
        d[k] = [round(float(e), 6) for e in np.ravel(v)]
    return d


@dataclass
class Extremum:
    value: float
    z: np.ndarray  # normalised coordinates of the sample that attained it


def search(
    evaluate: Any,
    init: Any,
    objectives: Mapping[str, int],
    *,
    samples: int,
    rng: np.random.Generator,
    rounds: int = 8,
    top: int = 4,
    spreads: Sequence[float] = (0.2, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002, 0.001),
    budget: float = 1.0,
    frozen: np.ndarray | None = None,
    polish_starts: int = 0,
    polish_iter: int = 40,
) -> dict[str, Extremum]:
    """Extremes of the per-sample arrays returned by `evaluate(z [N, d]) -> {name: [N]}`.

    `init(rng, N)` draws the first batch; `objectives` maps names to +1 (sup) or -1 (inf). Then
    `rounds` rounds share `budget * samples` evaluations evenly among rounds and objectives: Gaussian
    perturbations (std `spreads[r]`, shrinking) of that objective's `top` best samples so far.
    Coordinates flagged in `frozen` are vertex-valued (+-1: ones whose extremum is known to sit at a
    vertex) and move by sign flips instead, each with probability min(0.5, spreads[r]).
    With `polish_starts` > 0, the refined best and the best mutually distant samples of the first
    batch (`polish_starts` in all) are polished by a bounded local ascent (`_polish`), for maps with
    several narrow local extrema of similar height, which random perturbation approaches slowly.
    """
    z = init(rng, samples)
    vals = evaluate(z)
    pool_z, pool_v = [z], [vals]
    free = np.ones(z.shape[1], dtype=bool) if frozen is None else ~frozen

    def ranked(name: str, k: int, first_batch: bool = False) -> tuple[np.ndarray, np.ndarray]:
        zz = pool_z[0] if first_batch else np.concatenate(pool_z)
        v = (pool_v[0][name] if first_batch else np.concatenate([pv[name] for pv in pool_v])) * objectives[
            name
        ]
        v = np.where(np.isnan(v), -np.inf, v)
        k = min(k, len(v))
        # stable sort, not argpartition: numpy's SIMD argpartition segfaults on the emulated CPU of
        # the vcan VM (X86_V3 dispatch), and 20k elements sort in about a millisecond anyway
        idx = np.argsort(-v, kind="stable")[:k]
        return zz[idx], v[idx]

    for r in range(rounds):
        spread = spreads[min(r, len(spreads) - 1)]
        per = max(1, int(budget * samples) // (rounds * len(objectives)))
        children = []
        for name in objectives:
            parents, _ = ranked(name, top)
            pick = parents[np.arange(per) % len(parents)]
            child = np.clip(pick + spread * rng.standard_normal(pick.shape), -1.0, 1.0)
            if frozen is not None and frozen.any():
                flip = rng.random((per, int(frozen.sum()))) < min(0.5, spread)
                child[:, frozen] = np.where(flip, -pick[:, frozen], pick[:, frozen])
            children.append(child)
        cz = np.concatenate(children)
        pool_z.append(cz)
        pool_v.append(evaluate(cz))

    out = {}
    for name, sign in objectives.items():
        cand, cval = ranked(name, 1)
        best_z, best_v = cand[0], float(cval[0])
        # the refined best, then distinct basins from the first (unrefined, spread-out) batch
        starts: list[np.ndarray] = [best_z] if polish_starts > 0 else []
        for c in ranked(name, 512, first_batch=True)[0]:
            if len(starts) >= polish_starts:
                break
            if all(np.linalg.norm((c - s0)[free]) > 0.25 for s0 in starts):
                starts.append(c)
        for s0 in starts:
            zp, vp = _polish(evaluate, name, sign, s0, free, polish_iter)
            if vp > best_v:
                best_z, best_v = zp, vp
        out[name] = Extremum(best_v * sign, best_z)
    return out


def _polish(
    evaluate: Any, name: str, sign: int, z0: np.ndarray, free: np.ndarray, maxiter: int
) -> tuple[np.ndarray, float]:
    """Local ascent of sign * evaluate(z)[name] from z0 within [-1, 1]: L-BFGS-B on the `free`
    coordinates (forward differences, batched into one `evaluate` call), alternated with single
    jumps of face coordinates (vertex-valued or pressed against a bound) to the opposite face,
    which the ascent cannot reach."""
    idx = np.flatnonzero(free)
    step = 1e-6
    best = {"z": z0.copy(), "v": float(sign * evaluate(z0[None, :])[name][0])}

    def ascend(start: np.ndarray) -> None:
        def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
            base = start.copy()
            base[idx] = x
            h = np.where(x + step <= 1.0, step, -step)
            pts = np.repeat(base[None, :], len(idx) + 1, axis=0)
            pts[np.arange(1, len(idx) + 1), idx] += h
            v = sign * evaluate(pts)[name]
            if not np.all(np.isfinite(v)):
                return 1e300, np.zeros(len(idx))
            if v[0] > best["v"]:
                best["z"], best["v"] = base.copy(), float(v[0])
            return -float(v[0]), -(v[1:] - v[0]) / h

        if len(idx):
            scipy.optimize.minimize(fun, start[idx], jac=True, method="L-BFGS-B",
                                    bounds=[(-1.0, 1.0)] * len(idx), options={"maxiter": maxiter})  # fmt: skip

    ascend(z0)
    for _ in range(4):
        zp = best["z"]
        on_face = np.flatnonzero(~free | (np.abs(zp) >= 1.0))
        if len(on_face) == 0:
            break
        flips = np.repeat(zp[None, :], len(on_face), axis=0)
        flips[np.arange(len(flips)), on_face] *= -1.0
        fv = sign * evaluate(flips)[name]
        fv = np.where(np.isfinite(fv), fv, -np.inf)
        j = int(np.argmax(fv))
        if not fv[j] > best["v"]:
            break
        best["z"], best["v"] = flips[j].copy(), float(fv[j])
        ascend(flips[j])
    return best["z"], best["v"]
