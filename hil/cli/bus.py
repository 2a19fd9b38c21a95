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
    p.add_argument("--ready-fd", type=int, default=None, help=argparse.SUPPRESS)


def add_parser(sub) -> None:
    p = sub.add_parser("bus", help="run the embedded local CAN bus hub", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..transports.localbus.hub import run_cli

    return run_cli(args.channel, args.ready_fd, args.verbose)
