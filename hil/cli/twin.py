"""hil twin RUN_DIR_OR_TRACE: rerun a real-time run in virtual time with the timing it actually had."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..twin import twin


def add_parser(sub) -> None:
    p = sub.add_parser("twin", help="rerun a real-time run in virtual time with its measured timing",
                       description=__doc__)  # fmt: skip
    p.add_argument("source", help="a real-time run directory (with trace.mcap) or its trace file")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: runs/<config name>-twin)")
    p.add_argument("--format", choices=("npz", "csv"), default="npz", help="time-series format (default npz)")
    p.add_argument("--ideal", action="store_true", help="write the rerun without any timing effects instead")
    p.add_argument("--json", action="store_true", help="print summary.json instead of the text summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..twin import load_recorded

    name = load_recorded(args.source).cfg.name
    out = args.out if args.out is not None else Path("runs") / f"{name}-{'ideal' if args.ideal else 'twin'}"
    summary, written = twin(args.source, out, ideal=args.ideal, fmt=args.format)
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
        return 0
    print(format_twin(summary["twin"]))
    print(f"wrote {', '.join(str(p) for p in written)}", file=sys.stderr)
    return 0


def format_twin(t: dict) -> str:
    def f(v):
        return "-" if v is None else (f"{v:.5g}" if isinstance(v, float) else str(v))

    lines = [f"twin of {t['source']}", f"  {'':24s} {'real':>12s} {'twin':>12s} {'ideal':>12s}  explained by timing"]
    for key, label in (("max_error_norm", "max ||e||"), ("max_error_velocity_norm", "max ||e'||"),
                       ("total_variation_sum", "TV of u (sum, N m/s)")):  # fmt: skip
        lines.append(f"  {label:24s} {f(t['real'][key]):>12s} {f(t['twin'][key]):>12s} {f(t['ideal'][key]):>12s}  "
                     f"{f(t['explained_by_timing'][key])}")  # fmt: skip
    tv = t["twin_vs_real"]
    lines.append(f"  twin vs real: max ||e|| {f(tv['max_error_norm_rel_diff'])} relative, TV {f(tv['total_variation_sum_rel_diff'])}"
                 f" relative, same torque sequence: {tv['same_torque_sequence']}")  # fmt: skip
    return "\n".join(lines)
