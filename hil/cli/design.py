"""hil design CONFIG: the scheme's design procedure (Ch.5 Theorems 5.1-5.2, Ch.6 Theorem 6.1, Ch.2 gains)."""

from __future__ import annotations

import dataclasses
import json

from .. import compose
from .. import config as cfgmod


def add_parser(sub) -> None:
    p = sub.add_parser("design", help="run the design procedure and print the design table", description=__doc__)
    p.add_argument("config", help="config YAML (or the name of a shipped example)")
    p.add_argument("--json", action="store_true", help="print the table as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    cfg = cfgmod.load(args.config)
    d = compose.design_of(cfg)
    if args.json:
        print(json.dumps({"config": cfg.name, "scheme": cfg.scheme, "bound": dataclasses.asdict(d.bound), **d.table.to_dict()}, indent=2))
    else:
        print(d.table.format_text())
        print()
        print(f"bound for runs: {d.bound.error_bound}  ({d.bound.basis})")
    return 0 if d.table.ok else 1
