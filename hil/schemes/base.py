"""What every scheme declares once: its config keys, its design procedure, its controller, its error norm
and bound. `hil.schemes.REGISTRY` maps the config's `firmware.scheme` to one `Scheme`.

A new scheme is one module here (a `Scheme(...)` built from its design function and controller class)
plus one line in `hil/schemes/__init__.py`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_model.design.table import Check, DesignTable, Entry, Readings


@dataclass(frozen=True)
class DesignInputs:
    """Everything a design procedure reads, gathered once from the config (no keyword lists at call sites)."""

    model: Any  # plant_sim.models.ArmModel, evaluated at the nominal parameters
    nominal: dict[str, float]
    ranges: dict[str, tuple[float, float]]
    period_ns: int  # lower-loop (or only) period T
    upper_ratio: int  # upper period / lower period (1 for single-rate schemes)
    duration_s: float
    trajectory: Any
    theta_max: tuple[float, ...]
    dtheta_max: tuple[float, ...]
    ddtheta_max: tuple[float, ...]
    initial_error: tuple[float, ...]
    initial_velocity_error: tuple[float, ...]
    params: Mapping[str, Any]  # the config's firmware section (scheme constants)
    overrides: Mapping[str, Any]
    printed: Mapping[str, Any]
    samples: int
    seed: int
    accel_set: str
    state_set: str  # mechanical | tube

    @property
    def period_s(self) -> float:
        return self.period_ns * 1e-9

    @property
    def upper_period_s(self) -> float:
        return self.period_s * self.upper_ratio

    def p(self, key: str) -> Any:
        return self.params.get(key)

    def limits(self) -> dict[str, tuple[float, ...]]:
        return {"theta_max": self.theta_max, "dtheta_max": self.dtheta_max, "ddtheta_max": self.ddtheta_max}

    def sampling(self) -> dict[str, Any]:
        """The options every design procedure takes: given/printed values and the worst-case search."""
        return {"overrides": dict(self.overrides), "printed": dict(self.printed), "samples": self.samples, "seed": self.seed}


@dataclass(frozen=True)
class Bound:
    """The bound a run is held to and what guarantees it."""

    error_bound: float | None
    velocity_bound: float | None
    error_norm_definition: str
    basis: str


@dataclass
class Design:
    """A design procedure's result: its table, the bound, and the exact constants the controller runs with."""

    scheme: str
    table: DesignTable
    bound: Bound
    controller_params: Any  # the controller's params dataclass

    def to_json(self) -> dict[str, Any]:
        return {"format": DESIGN_FORMAT, "scheme": self.scheme, "table": table_to_json(self.table),
                "bound": dataclasses.asdict(self.bound), "controller_params": _params_json(self.controller_params)}  # fmt: skip

    @classmethod
    def from_json(cls, doc: Mapping[str, Any], scheme: Scheme) -> Design:
        if doc.get("format") != DESIGN_FORMAT or doc.get("scheme") != scheme.name:
            raise ValueError(f"not a {scheme.name} design of format {DESIGN_FORMAT}")
        return cls(scheme.name, table_from_json(doc["table"]), Bound(**doc["bound"]),
                   _params_from_json(scheme.params_type, doc["controller_params"]))  # fmt: skip


DESIGN_FORMAT = "hil-design/2"


def _params_json(p: Any) -> dict[str, Any]:
    return {f.name: (list(v) if isinstance(v := getattr(p, f.name), tuple) else v) for f in dataclasses.fields(p)}


def _params_from_json(cls: type, d: Mapping[str, Any]) -> Any:
    kinds = {f.name: f.type for f in dataclasses.fields(cls)}
    unknown = set(d) - set(kinds)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}")
    return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


def table_to_json(table: DesignTable) -> dict[str, Any]:
    """Every field of the table (entries, checks, readings, theorem and scope), for the cache and for
    hil run's child processes: `table_from_json` gives back an equal table."""
    return dataclasses.asdict(table)


def table_from_json(d: Mapping[str, Any]) -> DesignTable:
    kw = dict(d)
    kw["entries"] = [Entry(**e) for e in d["entries"]]
    kw["checks"] = [Check(**c) for c in d["checks"]]
    r = d.get("readings")
    if r is not None:
        kw["readings"] = Readings(r["in_force"], [(lab, dict(vals)) for lab, vals in r["rows"]], list(r["notes"]))
    names = {f.name for f in dataclasses.fields(DesignTable)}
    unknown = set(kw) - names
    if unknown:
        raise ValueError(f"unknown design table fields {sorted(unknown)}")
    return DesignTable(**kw)


def state_error_norm(e: np.ndarray, de: np.ndarray, lam: float) -> np.ndarray:
    """||[e; lam de]|| per row: the Ch.5 state error in x = [theta; lam dtheta] (5.17)."""
    return np.sqrt(np.sum(e**2, axis=1) + lam * lam * np.sum(de**2, axis=1))


def position_error_norm(e: np.ndarray, de: np.ndarray, lam: float) -> np.ndarray:  # noqa: ARG001
    """||theta - theta_d|| per row."""
    return np.linalg.norm(e, axis=1)


@dataclass(frozen=True)
class Scheme:
    name: str
    required: tuple[str, ...]  # firmware.* keys the scheme needs
    controller: type  # firmware_model.controllers class: Cls(model, phi_hat, trajectory, params)
    params_type: type
    design: Callable[[DesignInputs], Design]
    error_norm: Callable[[np.ndarray, np.ndarray, float], np.ndarray]
    design_key: str  # the config key a DesignError is about (for the one-line error)
    multirate: bool = False  # has an upper loop (firmware.upper_period_s)
    summary_note: str = ""

    def check_params(self, params: Mapping[str, Any], where: Callable[[str], str]) -> Sequence[str]:
        return [k for k in self.required if params.get(k) is None]
