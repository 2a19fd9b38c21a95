"""Regenerate the golden trace tests/trace/data/golden.mcap from tests/trace/data/golden.yaml.

    .venv/bin/python tests/trace/make_golden.py

(the same as `hil simulate tests/trace/data/golden.yaml --out DIR` and copying DIR/trace.mcap, once
simulate writes traces). The tests check that a fresh run still gives this trace (`hil trace compare`
finds no divergence); regenerate it when the simulation's numbers change on purpose.
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
CONFIG = HERE / "data" / "golden.yaml"
GOLDEN = HERE / "data" / "golden.mcap"
CHUNK_SIZE = 8192


def simulate_trace(out_dir: Path, config: Path = CONFIG) -> Path:
    """Run the golden config in process and write out_dir/trace.mcap (config path stored relative to the repo)."""
    from hil import config as cfgmod
    from hil.recording import record_simulation
    from hil.results import finalize, summary_of, timeseries
    from hil.simulate import logs_of, run_virtual

    root = HERE.parents[1]
    cfg = cfgmod.load(config)
    try:
        cfg = dataclasses.replace(cfg, path=str(Path(cfg.path).resolve().relative_to(root)))
    except ValueError:
        pass
    plant, fw, design = run_virtual(cfg)
    P, F = logs_of(plant, fw, cfg.ticks)
    ts = timeseries(cfg, P, F)
    # small chunks, so that a truncated copy of the file still holds some of them
    return record_simulation(out_dir, cfg, ts, finalize(summary_of(cfg, ts, design, F), cfg), chunk_size=CHUNK_SIZE)


def main() -> int:
    sys.path.insert(0, str(HERE.parents[1]))
    with tempfile.TemporaryDirectory() as d:
        p = simulate_trace(Path(d))
        shutil.copyfile(p, GOLDEN)
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
