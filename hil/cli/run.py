"""hil run CONFIG: plant and firmware as two OS processes talking CAN (lockstep or real time)."""

from __future__ import annotations

import json
from pathlib import Path

from .. import config as cfgmod


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="run plant and firmware as two processes over CAN", description=__doc__)
    p.add_argument("config", help="config YAML (or the name of a shipped example)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), default=None, help="default: run.mode of the config (lockstep)")
    p.add_argument("--transport", default="config",
                   help="auto (socketcan if vcan0 exists, else local) | socketcan | local | virtual | NAME "
                        "(any python-can interface); default: bus.transport of the config (auto)")  # fmt: skip
    p.add_argument("--channel", default=None, help="bus channel (default vcan0 / hil0)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: runs/<config name>-<mode>)")
    p.add_argument("--no-trace", action="store_true", help="do not record trace.mcap (no recorder node on the bus)")
    p.add_argument("--json", action="store_true", help="print summary.json")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..runtime import launcher
    from .simulate import format_summary

    cfg = cfgmod.load(args.config)
    if args.channel:
        cfg.raw["bus"]["channel"] = args.channel
    mode = args.mode or cfg.raw["run"]["mode"]
    if args.no_trace:
        cfg.raw["run"]["trace"] = False
    out = args.out if args.out is not None else Path("runs") / f"{cfg.name}-{mode}"
    summary = launcher.run(cfg, mode, args.transport, out)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
        print(launcher.print_timing(summary))
        trace = f", {out}/trace.mcap" if cfg.raw["run"]["trace"] else ""
        print(f"wrote {out}/summary.json, {out}/timeseries.npz{trace}")
    return 130 if summary["run"]["interrupted"] else 0
