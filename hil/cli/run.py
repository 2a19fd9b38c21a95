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
    p.add_argument("--channel", default=None,
                   help="join this shared channel (default: a private channel per run on the local bus, vcan0 on SocketCAN)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: runs/<config name>-<mode>)")
    p.add_argument("--no-trace", action="store_true", help="do not record trace.mcap (no recorder node on the bus)")
    p.add_argument("--no-cache", action="store_true", help="compute the design even if an identical one is cached")
    p.add_argument("--json", action="store_true", help="print summary.json (only it) on stdout")
    p.add_argument("--check", action="store_true", help="exit status 3 unless the verdict is ok (for scripts)")
    p.set_defaults(func=run)


def run(args) -> int:
    from .. import compose
    from ..runtime import launcher
    from .simulate import check_status, format_summary, verdict_line

    cfg = cfgmod.load(args.config)
    overrides = {}
    if args.channel:
        from ..transports import TransportError, check_channel

        try:
            check_channel(args.channel)
        except TransportError as e:
            from ..errors import ConfigError

            raise ConfigError(f"--channel: {e}") from None
        overrides["bus.channel"] = args.channel
    if args.no_trace:
        overrides["run.trace"] = False
    if args.mode:
        overrides["run.mode"] = args.mode
    cfg = cfg.with_overrides(overrides) if overrides else cfg
    mode = cfg.run.mode
    from . import writable_dir

    out = writable_dir(args.out if args.out is not None else Path("runs") / f"{cfg.name}-{mode}")
    design = compose.design_of(cfg, cache=not args.no_cache)
    summary = launcher.run(cfg, mode, args.transport, out, design=design, channel_given=bool(args.channel))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
        from ..runtime.report import timing_text

        print(timing_text(summary))
        trace = f", {out}/trace.mcap" if cfg.run.trace else ""
        print(f"wrote {out}/summary.json, {out}/timeseries.npz{trace}")
        print(verdict_line(summary))
    return check_status(summary, args.check, summary["run"].get("exit_status", 0))
