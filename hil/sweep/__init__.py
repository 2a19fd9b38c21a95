"""`hil sweep SPEC`: many runs of one base config (virtual or real time), on local processes or a
Dask cluster, resumable, tabulated in results.csv with margin-to-bound plots; `find_margin` bisects
one key for the largest value at which the bound holds for every seed.

API:
    spec = hil.sweep.load("sweep.yaml")                 # strict validation, one-line errors
    res = hil.sweep.run_sweep(spec, "runs/x")           # -> SweepResult (runs, results_csv, plots, ...)
    res = hil.sweep.run_sweep(spec, "runs/x", find_margin_key="firmware.computation_delay_s")
    summary = hil.sweep.run_point(base, {"firmware.computation_delay_s": 2e-4}, seed=1, out_dir="runs/p")
"""

from .engine import Run, SweepResult, find_margin, plan, run_sweep
from .point import check_key, default_seed_key, host_fingerprint, run_key, run_point
from .spec import SweepSpec, TMultiple, from_mapping, load

__all__ = ["Run", "SweepResult", "SweepSpec", "TMultiple", "check_key", "default_seed_key", "find_margin",
           "from_mapping", "host_fingerprint", "load", "plan", "run_key", "run_point", "run_sweep"]
