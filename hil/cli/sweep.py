"""hil sweep SPEC: run a sweep file (base config x varied keys x seeds) on local processes or a
Dask cluster; resumable (completed runs are skipped); writes results.csv, failures.json and
margin-to-bound plots into --out. Exit status 1 if any run failed (the others are kept)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..sweep import engine
from ..sweep import spec as specmod


def add_parser(sub) -> None:
    p = sub.add_parser("sweep", help="run many configs (varied keys x seeds) and tabulate the margin to the bound",
                       description=__doc__)  # fmt: skip
    p.add_argument("spec", help="sweep file (YAML): base, vary, seeds, mode, executor")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: runs/sweeps/<sweep name>)")
    p.add_argument("--executor", choices=("local", "dask"), default=None,
                   help="local processes (default) or a Dask distributed cluster (needs the [dask] extra)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://127.0.0.1:8786")
    p.add_argument("--workers", type=int, default=None, help="local executor: processes (default: all allowed CPUs)")
    p.add_argument("--find-margin", metavar="KEY", default=None,
                   help="bisect KEY (one of the vary keys, range = min..max of its values) for the largest value at "
                        "which the bound holds for every seed; writes margin.json")  # fmt: skip
    p.add_argument("--tolerance", default=None,
                   help="find-margin: stop when the bracket is this narrow (in the key's unit, T for a key swept "
                        "in T; default range/32)")  # fmt: skip
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print one JSON document (paths, counts, margin) on stdout")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..errors import ConfigError

    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {args.workers}")
    spec = specmod.load(args.spec)
    out = args.out if args.out is not None else Path("runs") / "sweeps" / spec.name
    res = engine.run_sweep(spec, out, executor=args.executor, scheduler=args.scheduler, workers=args.workers,
                           find_margin_key=args.find_margin, tolerance=args.tolerance, plots=not args.no_plots,
                           progress=not args.quiet)  # fmt: skip
    c = res.counts()
    for r in res.failed:
        print(f"hil sweep: failed: {r.label}: {r.error}", file=sys.stderr)
    if args.json:
        print(json.dumps(res.to_json(), indent=2))
    else:
        print(f"{spec.name}: {c['runs']} runs: {c['executed']} executed, {c['skipped']} already done, {c['failed']} failed")
        print(f"wrote {res.results_csv}" + (f", {len(res.plots)} plots" if res.plots else "")
              + (f", {res.margin_json}" if res.margin_json else ""))  # fmt: skip
        if res.margin:
            print(format_margin(res.margin))
    return 1 if c["failed"] else 0


def format_margin(m: dict) -> str:
    unit = "T" if m["unit"].startswith("T") else ""
    lines = [f"margin of {m['key']} (range {m['range'][0]:g}..{m['range'][1]:g}{unit}, tolerance {m['tolerance']:g}{unit}, "
             f"{len(m['seeds'])} seeds):"]  # fmt: skip
    for r in m["results"]:
        fixed = ", ".join(f"{k}={v}" for k, v in r["fixed"].items())
        head = f"  {fixed + ': ' if fixed else ''}"
        st = r["status"]
        if st == "bracketed":
            lo, hi = r["bracket"]
            lines.append(f"{head}holds up to {lo:g}{unit}, fails at {hi:g}{unit}")
        elif st == "holds_at_high_end":
            lines.append(f"{head}holds over the whole range (>= {m['range'][1]:g}{unit})")
        elif st == "fails_at_low_end":
            lines.append(f"{head}fails already at {m['range'][0]:g}{unit}")
        else:
            lines.append(f"{head}error: {r['error']}")
    return "\n".join(lines)
