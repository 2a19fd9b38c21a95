"""hil busload --joints N --period-us T [...]: CAN bus load of the frame layouts (worst-case stuffing)."""

from __future__ import annotations

import argparse
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..protocol.busload import HEARTBEAT_PERIOD_NS, LAYOUTS
    from ..protocol.codec import DEFAULT_BITRATE

    p.add_argument("--joints", type=int, required=True)
    p.add_argument("--period-us", type=float, required=True, help="lower-loop period (one SYNC per period)")
    p.add_argument("--bitrate", type=int, default=DEFAULT_BITRATE)
    p.add_argument("--data-bitrate", type=int, default=None, help="CAN FD data-phase bit rate (default: --bitrate)")
    p.add_argument("--layout", choices=(*LAYOUTS, "all"), default="all")
    p.add_argument("--pos-bits", type=int)
    p.add_argument("--vel-bits", type=int)
    p.add_argument("--torque-bits", type=int)
    p.add_argument("--max-counts", type=int, nargs=3, metavar=("POS", "VEL", "TORQUE"),
                   help="largest |counts|: widths are picked per layout")
    p.add_argument("--time-frame", action="store_true", help="include the TIME frame (lockstep mode)")
    p.add_argument("--heartbeat-ms", type=float, default=HEARTBEAT_PERIOD_NS / 1e6, help="0: no heartbeats")
    p.add_argument("--detail", action="store_true", help="per-frame table")


def add_parser(sub) -> None:
    p = sub.add_parser("busload", help="CAN bus load of the frame layouts", description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run)


def run(a) -> int:
    from ..protocol.busload import LAYOUTS, advise, compare, pick_widths
    from ..protocol.codec import CodecError

    try:
        period_ns = round(a.period_us * 1000)
        kw = {"time_frame": a.time_frame, "heartbeat_period_ns": round(a.heartbeat_ms * 1e6) or None}
        explicit = {k: v for k, v in (("pos_bits", a.pos_bits), ("vel_bits", a.vel_bits),
                                      ("torque_bits", a.torque_bits)) if v is not None}
        widths = None
        if explicit:
            base = {"pos_bits": 32, "vel_bits": 32, "torque_bits": 16}
            widths = {name: {**(pick_widths(*a.max_counts, layout=name) if a.max_counts else base), **explicit}
                      for name in LAYOUTS}
        loads = compare(a.joints, period_ns, a.bitrate, a.data_bitrate, widths=widths,
                        max_counts=tuple(a.max_counts) if a.max_counts else None, **kw)
    except CodecError as e:
        print(f"hil: error: {e}", file=sys.stderr)
        return 2
    names = LAYOUTS if a.layout == "all" else (a.layout,)
    for name in names:
        print(loads[name].table() if a.detail else advise(loads[name], loads if a.layout != "all" else None))
    return 0 if a.layout == "all" or loads[a.layout].fits else 1


def main(argv: list[str] | None = None) -> int:
    """`hil busload ...` without the rest of the CLI (tests)."""
    p = argparse.ArgumentParser(prog="hil busload", description=__doc__)
    add_arguments(p)
    return run(p.parse_args(argv))
