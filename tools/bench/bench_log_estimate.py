"""The run-size check's memory estimate (hil.config.log_bytes_estimate) against what runs hold, measured.

    python -m tools.bench.bench_log_estimate [--json]

For ch5_fig5_4 (2 joints) and ch6_case_ii (3 joints), 1 s and 2 s runs at plant.record_decimation 1 and
50, each after a warm-up run (its one-time allocations are not the logs'): tracemalloc's reading of the
logs held after `hil.simulate.run_virtual` + `logs_of` (a collection first), and its peak while the time
series and the summary are built from them (what `hil simulate` needs at once). The estimate is for
refusing runs that would not fit; it should sit at or a little above the peak.
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import tracemalloc

from hil import compose, config
from hil import simulate as sim

EXAMPLES = ("ch5_fig5_4", "ch6_case_ii")


def measure(example: str, duration_s: float, decimation: int, design=None) -> dict:
    base = config.load(example)
    design = design if design is not None else compose.design_of(base)
    cfg = base.with_overrides({"duration_s": duration_s, "plant.record_decimation": decimation})
    gc.collect()
    tracemalloc.start()
    try:
        plant, fw, _ = sim.run_virtual(cfg, design)
        P, F = sim.logs_of(plant, fw, cfg.ticks)
        gc.collect()
        held, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        ts = sim.timeseries(cfg, P, F)
        sim.summary_of(cfg, ts, design, F)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    rows = len(plant.truth.t_ns)
    est = config.log_bytes_estimate(cfg.n, cfg.ticks, rows)
    return {"example": example, "n": cfg.n, "duration_s": duration_s, "record_decimation": decimation,
            "ticks": cfg.ticks, "truth_rows": rows, "held_bytes": held, "peak_bytes": peak, "estimate_bytes": est,
            "estimate_over_peak": est / peak}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.bench_log_estimate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    args = p.parse_args(argv)
    rows = []
    for ex in EXAMPLES:
        design = compose.design_of(config.load(ex))
        measure(ex, 0.2, 1, design)  # warm-up
        for dur in (1.0, 2.0):
            for dec in (1, 50):
                print(f"  {ex} {dur:g} s, decimation {dec}", file=sys.stderr)
                rows.append(measure(ex, dur, dec, design))
    if args.json:
        print(json.dumps({"rows": rows}, indent=2))
        return 0
    print(f"{'example':<12} {'n':>2} {'s':>4} {'dec':>4} {'ticks':>6} {'rows':>6} {'held MB':>8} {'peak MB':>8} "
          f"{'est MB':>8} {'est/peak':>8}")  # fmt: skip
    for r in rows:
        print(f"{r['example']:<12} {r['n']:>2} {r['duration_s']:>4g} {r['record_decimation']:>4} {r['ticks']:>6} "
              f"{r['truth_rows']:>6} {r['held_bytes'] / 1e6:>8.2f} {r['peak_bytes'] / 1e6:>8.2f} "
              f"{r['estimate_bytes'] / 1e6:>8.2f} {r['estimate_over_peak']:>8.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
