"""hil bus [CHANNEL] [-v]: run the embedded local bus hub in the foreground (Ctrl-C stops it).

With -v the hub logs every node joining (name, pid, run id, queue size) and leaving, with its frame
counts: sent, delivered, dropped (its queue was full), unread.
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of `hil bus`, also used by ``python -m hil.transports.localbus`` (how HubProcess starts it)."""
    p.add_argument("channel", nargs="?", default="hil0", help="channel name (default hil0)")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="log nodes joining and leaving, with per-node frame counts (sent, delivered, dropped)")
    p.add_argument("--wire-accurate", action="store_true",
                   help="deliver each frame at its modelled end of frame: the CAN wire model (exact bit lengths, "
                        "arbitration by identifier, one transmit queue per node) run online on the wall clock")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="with --wire-accurate: nominal bit rate (default 1000000)")
    p.add_argument("--data-bitrate", type=int, default=None, help="with --wire-accurate: CAN FD data-phase bit rate")
    p.add_argument("--ready-fd", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--stats-fd", type=int, default=None, help=argparse.SUPPRESS)


def add_parser(sub) -> None:
    p = sub.add_parser("bus", help="run the embedded local CAN bus hub", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..transports.localbus.hub import run_cli

    return run_cli(args.channel, args.ready_fd, args.verbose, wire_of(args), args.stats_fd)


def wire_of(args) -> dict | None:
    """The wire-accurate bus's parameters from the arguments (None: the ideal bus)."""
    if not args.wire_accurate:
        return None
    return {"bitrate": args.bitrate, "data_bitrate": args.data_bitrate}
