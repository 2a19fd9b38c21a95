"""The design is computed once per distinct input: cached as JSON, handed to hil run's children, equal on reload."""

from __future__ import annotations

import dataclasses

import pytest

from hil import compose, config
from hil.schemes import REGISTRY, Design, table_from_json, table_to_json


@pytest.mark.parametrize("name", ["ch5_fig5_4", "ch6_case_ii", "ch6_case_i", "ch2_adaptive_robust"])
def test_cached_design_is_the_computed_one(name, tmp_path):
    cfg = config.load(name).with_overrides({"design.samples": 300})
    fresh = compose.compute_design(cfg)
    back = Design.from_json(fresh.to_json(), REGISTRY[cfg.scheme])
    assert back.table == fresh.table  # every field: entries, checks, readings, theorem, scope
    assert back.table.verdict() == fresh.table.verdict()
    assert back.table.format_text() == fresh.table.format_text()
    assert back.bound == fresh.bound and back.controller_params == fresh.controller_params
    assert table_from_json(table_to_json(fresh.table)) == fresh.table
    p = tmp_path / "design.json"
    compose.save_design(fresh, p)
    assert compose.load_design(cfg, p).controller_params == fresh.controller_params


def test_cache_key_ignores_timing_inputs_and_follows_design_inputs():
    cfg = config.load("ch5_fig5_4")
    key = compose.design_key(cfg)
    assert compose.design_key(cfg.with_overrides({"firmware.computation_delay_s": 0.0002})) == key
    assert compose.design_key(cfg.with_overrides({"bus.layout": "packed", "run.mode": "realtime"})) == key
    assert compose.design_key(cfg.with_overrides({"design.samples": 1234})) != key
    assert compose.design_key(cfg.with_overrides({"firmware.w": 1.1})) != key


def test_second_design_comes_from_the_cache(monkeypatch):
    cfg = config.load("ch6_case_i").with_overrides({"design.samples": 200})
    first = compose.design_of(cfg)
    calls = []
    monkeypatch.setattr(compose, "compute_design", lambda c: calls.append(c))
    again = compose.design_of(cfg)
    assert calls == [] and again.controller_params == first.controller_params
    assert dataclasses.asdict(again.bound) == dataclasses.asdict(first.bound)
    compose.design_of(cfg, cache=False)
    assert len(calls) == 1  # --no-cache computes
