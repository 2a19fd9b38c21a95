"""The contract between a sampled controller and whatever runs it (in-process, lockstep, real time).

Tick k of the lower loop happens at t_ns = k * lower_period_ns. At ticks where
k % upper_ratio == 0 the runner first calls `update_upper(k // upper_ratio, t_ns, q, dq)` and then
`update_lower(k, t_ns, q, dq)`; otherwise only `update_lower`. Single-rate schemes have
upper_ratio == 1 and do everything in `update_lower`. Both calls take the joint positions and
velocities the firmware has *measured* (already converted from encoder increments to rad, rad/s)
and `update_lower` returns the torque command in N*m (the runner quantizes it).

Phase order per tick is fixed: read (measurement) -> update -> write (torque); nothing here reads
a clock, so the same object runs on a virtual or a real clock.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol


class SampledController(Protocol):
    n: int
    lower_period_ns: int
    upper_ratio: int
    scheme: str

    def reset(self) -> None:
        """Back to the initial state (the object is reusable across runs)."""

    def update_upper(self, i: int, t_ns: int, q: Sequence[float], dq: Sequence[float]) -> None:
        """Upper (slow) loop sample i at t_ns = i * upper_period."""

    def update_lower(self, k: int, t_ns: int, q: Sequence[float], dq: Sequence[float]) -> list[float]:
        """Lower (fast) loop sample k; returns the torque command u (N*m)."""

    def telemetry(self) -> dict[str, Any]:
        """Internals of the last update: floats or lists of floats, keys from TELEMETRY_KEYS."""


#: telemetry keys every scheme reports (None where a scheme has no such quantity)
TELEMETRY_KEYS = (
    "e",  # position error used by the control law, theta - theta_d (or theta_M), rad
    "de",  # velocity error, rad/s
    "s",  # extended error: s_i (5.39), s (2.13) or s~ (6.21)
    "switching_gain",  # scalar: z w g (5.106), (W/alpha)(g+k) (6.23), or k (2.11)/(2.20)
    "weight",  # z(e) (5.107) or W(s~) (6.22); 1.0 where none
    "u_linearizing",  # u_L (5.38)/(6.14), N*m
    "u_robust",  # u_R (5.45)/(5.106)/(6.23), N*m
    "u",  # total command, N*m
)
