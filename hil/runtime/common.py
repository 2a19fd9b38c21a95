"""What both bus nodes derive from the config: the frame layout, the bus, and run-file locations."""

from __future__ import annotations

import math
import os
import pickle
from pathlib import Path
from typing import Any

from ..config import RunConfig
from ..errors import HilError
from ..protocol.layout import Layout, pick_widths

NMT_COB = 0x000
NMT_START = 0x01
NMT_STOP = 0x02
NMT_STATE_OPERATIONAL = 0x05
NMT_STATE_STOPPED = 0x04


def max_counts(cfg: RunConfig) -> tuple[int, int, int]:
    """Largest |counts| a run can put on the bus: position over twice the joint range (a tracking error
    beyond the limits still has to be representable), velocity with a 4x margin over dtheta_max."""
    th = cfg.per_joint("arm.limits.theta_max")
    dth = cfg.per_joint("arm.limits.dtheta_max")
    pos = max(math.ceil(2.0 * t * c / (2 * math.pi)) + 1 for t, c in zip(th, cfg.counts_per_rev))
    vel = max(math.ceil(4.0 * v * c / (2 * math.pi)) + 1 for v, c in zip(dth, cfg.counts_per_rev))
    return pos, vel, max(cfg.max_torque_counts)


def layout_of(cfg: RunConfig, reuse: bool = False) -> Layout:
    name = cfg.bus["layout"]
    widths = pick_widths(*max_counts(cfg), layout=name)
    return Layout.build(cfg.n, name, reuse=reuse, **widths)


def channel_of(cfg: RunConfig, transport: str) -> str:
    if cfg.bus["channel"]:
        return cfg.bus["channel"]
    from ..transports import DEFAULT_LOCAL_CHANNEL, DEFAULT_VCAN_CHANNEL

    return DEFAULT_VCAN_CHANNEL if transport == "socketcan" else DEFAULT_LOCAL_CHANNEL


def open_bus(transport: str, channel: str, cfg: RunConfig, fd: bool):
    from ..transports import TransportError
    from ..transports.select import open_bus as _open

    try:
        return _open(transport, channel, fd=fd, **cfg.bus["options"])
    except TransportError as e:
        raise HilError(str(e)) from None


def save(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with tmp.open("wb") as f:
        pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)


def load(path: Path) -> Any:
    with path.open("rb") as f:
        return pickle.load(f)
