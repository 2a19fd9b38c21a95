"""Fixtures: one short simulated run (the golden config of tests/trace), its trace, a private bus directory."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

GOLDEN_CONFIG = Path(__file__).resolve().parents[1] / "trace" / "data" / "golden.yaml"


@pytest.fixture(scope="session")
def sim():
    """cfg, ts, summary of the golden config (20 ms, 2 joints, computation delay 0.2 ms)."""
    from hil import config
    from hil.results import finalize, summary_of, timeseries
    from hil.simulate import logs_of, run_virtual

    cfg = config.load(GOLDEN_CONFIG)
    plant, fw, design = run_virtual(cfg)
    P, F = logs_of(plant, fw, cfg.ticks)
    ts = timeseries(cfg, P, F)
    return SimpleNamespace(cfg=cfg, ts=ts, summary=finalize(summary_of(cfg, ts, design, F), cfg), design=design)


@pytest.fixture(scope="session")
def sim_trace(sim, tmp_path_factory) -> Path:
    from hil.recording import record_simulation

    # small chunks: truncated copies then still hold complete chunks
    return record_simulation(tmp_path_factory.mktemp("sim"), sim.cfg, sim.ts, sim.summary, chunk_size=2048)


