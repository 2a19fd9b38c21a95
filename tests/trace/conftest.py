"""Fixtures of the review-tool tests: the committed golden trace and a fresh run of its config."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import pytest

DATA = Path(__file__).resolve().parent / "data"
GOLDEN = DATA / "golden.mcap"
GOLDEN_CONFIG = DATA / "golden.yaml"


def _make_golden():
    spec = importlib.util.spec_from_file_location("make_golden", Path(__file__).with_name("make_golden.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def golden() -> Path:
    return GOLDEN


@pytest.fixture(scope="session")
def fresh_trace(tmp_path_factory) -> Path:
    """The golden config simulated now, written the way make_golden.py writes the golden trace."""
    return _make_golden().simulate_trace(tmp_path_factory.mktemp("fresh"))


@pytest.fixture(scope="session")
def sim():
    from hil import config
    from hil.results import finalize, summary_of, timeseries
    from hil.simulate import logs_of, run_virtual

    cfg = config.load(GOLDEN_CONFIG)
    plant, fw, design = run_virtual(cfg)
    P, F = logs_of(plant, fw, cfg.ticks)
    ts = timeseries(cfg, P, F)
    return SimpleNamespace(cfg=cfg, ts=ts, summary=finalize(summary_of(cfg, ts, design, F), cfg))


@pytest.fixture(scope="session")
def fd_trace(tmp_path_factory) -> Path:
    """examples/ch6_case_ii.yaml (layout fd: one CAN FD frame per direction, BRS) cut to 50 ms, simulated."""
    d = tmp_path_factory.mktemp("fd")
    text = (DATA.parents[2] / "examples" / "ch6_case_ii.yaml").read_text()
    assert "\nduration_s: 3.0\n" in text
    cfg = d / "ch6_case_ii_short.yaml"
    cfg.write_text(text.replace("\nduration_s: 3.0\n", "\nduration_s: 0.05\n"))
    return _make_golden().simulate_trace(d, cfg)
