"""The config-to-layout rule: which frame layout (and field widths) a run of a config puts on the bus."""

from __future__ import annotations

import math

from .layout import Layout, pick_widths


def max_counts(cfg) -> tuple[int, int, int]:
    """Largest |counts| a run can put on the bus: position over twice the joint range (a tracking error
    beyond the limits still has to be representable), velocity with a 4x margin over dtheta_max."""
    lim, d = cfg.arm.limits, cfg.drives
    pos = max(math.ceil(2.0 * t * c / (2 * math.pi)) + 1 for t, c in zip(lim.theta_max, d.counts_per_rev))
    vel = max(math.ceil(4.0 * v * c / (2 * math.pi)) + 1 for v, c in zip(lim.dtheta_max, d.counts_per_rev))
    return pos, vel, max(d.max_torque_counts)


def layout_of(cfg, reuse: bool = False) -> Layout:
    """The layout of `cfg` (`bus.layout` with widths for its resolutions). reuse: see `Layout.build`."""
    widths = pick_widths(*max_counts(cfg), layout=cfg.bus.layout)
    return Layout.build(cfg.n, cfg.bus.layout, reuse=reuse, **widths)
