"""hil simulate CONFIG: plant and firmware in one process on a virtual clock."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .. import config as cfgmod
from ..simulate import Progress, simulate


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="run plant and firmware in one process on a virtual clock",
                       description=__doc__)  # fmt: skip
    p.add_argument("config", help="config YAML (or the name of a shipped example, see `hil examples`)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: runs/<config name>)")
    p.add_argument("--format", choices=("npz", "csv"), default="npz", help="time-series format (default npz)")
    p.add_argument("--no-cache", action="store_true", help="compute the design even if an identical one is cached")
    p.add_argument("--no-trace", action="store_true", help="do not write trace.mcap (as run.trace: false)")
    p.add_argument("--json", action="store_true", help="print summary.json instead of the text summary")
    p.add_argument("--check", action="store_true", help="exit status 3 unless the verdict is ok (for scripts)")
    p.add_argument("--progress", action="store_true",
                   help="a progress line on stderr every few seconds (default: only when stderr is a terminal)")
    p.set_defaults(func=run)


def run(args) -> int:
    from .. import compose
    from . import writable_dir

    cfg = cfgmod.load(args.config)
    if args.no_trace:
        cfg = cfg.with_overrides({"run.trace": False})
    out = writable_dir(args.out if args.out is not None else Path("runs") / cfg.name)
    progress = args.progress or sys.stderr.isatty()
    summary, written = simulate(cfg, out, args.format, design=compose.design_of(cfg, cache=not args.no_cache),
                                progress=Progress(sys.stderr) if progress else None)  # fmt: skip
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
        print(f"wrote {', '.join(str(p) for p in written)}")
        print(verdict_line(summary))
    return check_status(summary, args.check)


def verdict_line(summary: dict) -> str:
    from ..verdict import line

    return line(summary)


def check_status(summary: dict, check: bool, default: int = 0) -> int:
    """--check: 3 unless the verdict is ok."""
    return 3 if check and summary.get("verdict") != "ok" else default


def format_summary(s: dict) -> str:
    def f(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.5g}"
        if isinstance(v, list):
            return "[" + ", ".join(f(x) for x in v) + "]"
        return str(v)

    holds = {True: "holds", False: "VIOLATED", None: "n/a"}
    lines = [
        f"{s['config']} ({s['scheme']}), {s['duration_s']:g} s, {s['samples']} samples",
        f"  max error norm        {f(s['max_error_norm'])}  (at {f(s['max_error_norm_at_s'])} s)   bound {f(s['error_bound'])}: {holds[s['bound_holds']]}",
        f"  max velocity error    {f(s['max_error_velocity_norm'])}   bound {f(s['velocity_bound'])}: {holds[s['velocity_bound_holds']]}",
        f"  error norm            {s['error_norm_definition']}",
        f"  bound basis           {s['bound_basis']}",
        f"  chattering TV/s       {f(s['chattering']['total_variation_per_s'])} N m/s",
        f"  ripple amplitude      {f(s['chattering']['ripple_amplitude'])} N m",
        f"  switching gain mean   {f(s['switching_gain_mean'])}",
    ]
    return "\n".join(lines)
