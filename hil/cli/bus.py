"""hil bus CHANNEL: run the embedded local bus hub in the foreground (Ctrl-C stops it)."""

from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser("bus", help="run the embedded local CAN bus hub", description=__doc__)
    p.add_argument("channel", nargs="?", default="hil0")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..transports.hub import main

    return main([args.channel])
