"""hil opcount [--joints 3 6] [--p 1] [--time-per-op-us T] [--upper-ratio 16] [--json]: the loop periods one
processor affords for the Ch.6 schemes (Table 6.1's operation counts x a time per operation; default the
sec. 2.5 rig's, 1.36 ms per sample of the non-hierarchical law at n = 2)."""

from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--joints", type=int, nargs="+", default=[3, 6], metavar="N", help="numbers of joints (default: 3 6)")
    p.add_argument("--p", type=int, default=1, help="multiplications of the weighting function W (6.22) (default: 1)")
    p.add_argument("--time-per-op-us", type=float, default=None,
                   help="time per operation in us (default: the sec. 2.5 rig, rounded to whole ns)")
    p.add_argument("--upper-ratio", type=int, default=16,
                   help="upper period / lower period of the hierarchical scheme (default: 16, as case (ii))")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")


def add_parser(sub) -> None:
    p = sub.add_parser("opcount", help="loop periods a processor affords (Table 6.1 / 6.2)", description=__doc__)
    add_arguments(p)
    p.set_defaults(func=run)


def rows_of(a) -> list[dict]:
    from ..errors import ConfigError
    from ..timing import opcount

    t = None
    if a.time_per_op_us is not None:
        t = round(a.time_per_op_us * 1000)
        if t <= 0 or abs(t - a.time_per_op_us * 1000) > 1e-6:
            raise ConfigError(f"--time-per-op-us {a.time_per_op_us}: must be a positive whole number of ns")
    try:
        return opcount.affordable_table(tuple(a.joints), a.p, t, a.upper_ratio)
    except ValueError as e:
        raise ConfigError(f"hil opcount: {e}") from None


def table(rows: list[dict]) -> str:
    t = rows[0]["time_per_op_ns"] if rows else 0
    out = [f"one processor at {t} ns per operation (p = {rows[0]['p'] if rows else ''}); hierarchical: the lower loop "
           f"plus 1/{rows[0]['upper_ratio'] if rows else ''} of the upper loop per lower period (the upper loop in the "
           f"background)",
           "| n | non-hier. ops / period | non-hier. T | hier. lower + upper ops | hier. ops / lower period | "
           "hier. T_high / T_low | faster | Table 6.2 ratio (lower loop alone) |",
           "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        out.append(f"| {r['n']} | {r['nonhierarchical_ops']} | {r['nonhierarchical_period_ns'] / 1e6:.4f} ms | "
                   f"{r['hierarchical_lower_ops']} + {r['hierarchical_upper_ops']} | "
                   f"{r['hierarchical_ops_per_lower_period']} | {r['hierarchical_lower_period_ns'] / 1e6:.4f} ms / "
                   f"{r['hierarchical_upper_period_ns'] / 1e6:.3f} ms | {r['speedup']:.2f}x | "
                   f"{r['table_6_2_ratio']:.1f} |")  # fmt: skip
    return "\n".join(out)


def run(a) -> int:
    rows = rows_of(a)
    print(json.dumps({"rows": rows}, indent=2) if a.json else table(rows))
    return 0


def main(argv: list[str] | None = None) -> int:
    """`hil opcount ...` without the rest of the CLI (tests)."""
    p = argparse.ArgumentParser(prog="hil opcount", description=__doc__)
    add_arguments(p)
    return run(p.parse_args(argv))
