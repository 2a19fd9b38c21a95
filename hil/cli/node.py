"""hil plant / hil firmware: one node of a bus run (normally started by `hil run`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import config as cfgmod


def _add(sub, role: str, helptext: str) -> None:
    p = sub.add_parser(role, help=helptext, description=helptext)
    p.add_argument("config")
    p.add_argument("--transport", default="config", help="auto | socketcan | local | virtual | NAME")
    p.add_argument("--channel", default=None)
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None)
    p.add_argument("--out", type=Path, default=Path("."), help="where the node saves its log (plant.log.npz / firmware.log.npz)")
    p.add_argument("--ready-fd", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--cpu", type=int, default=None, help="pin to this CPU (real time)")
    p.add_argument("--fifo", type=int, default=None, help="SCHED_FIFO priority (real time)")
    if role == "firmware":
        p.add_argument("--design", type=Path, default=None, help="design.json written by `hil run` (default: compute or use the cache)")
    p.set_defaults(func=lambda a: run(role, a))


def add_parser(sub) -> None:
    _add(sub, "plant", "plant node: all joints' drives (TPDO at SYNC, torque from RPDO)")
    _add(sub, "firmware", "firmware node: SYNC producer and the sampled controller")


def run(role: str, args) -> int:
    import can

    from ..errors import HilError
    from ..runtime import launcher

    cfg = cfgmod.load(args.config)
    if args.channel:
        t = cfg.bus.transport if args.transport == "config" else args.transport
        if t.lower() in cfgmod.PLAIN_CHANNEL_TRANSPORTS:  # other interfaces name channels their own way
            from ..errors import ConfigError
            from ..transports import TransportError, check_channel

            try:
                check_channel(args.channel)
            except TransportError as e:
                raise ConfigError(f"--channel: {e}") from None
        cfg = cfg.with_overrides({"bus.channel": args.channel})
    transport, channel, _ = launcher.resolve_transport(args.transport, cfg)
    mode = args.mode or cfg.run.mode
    try:
        if role == "plant":
            from ..runtime.plant_node import main

            return main(cfg, transport, channel, mode, args.out, args.ready_fd, args.cpu, args.fifo)
        from .. import compose
        from ..runtime.firmware_node import main

        design = compose.load_design(cfg, args.design) if args.design else None
        return main(cfg, transport, channel, mode, args.out, args.ready_fd, args.cpu, args.fifo, design)
    except can.CanError as e:
        raise HilError(f"bus failure on {channel}: {e}") from None
