"""Sweep files: expansion of vary (list, grid, random), T-suffixed times, seeds, keys, and one-line
errors naming the sweep file and the field. No runs here."""

from __future__ import annotations

import hashlib
import itertools

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import config
from hil.errors import ConfigError
from hil.sweep import engine, point, spec


def write_sweep(dir_, text: str, name: str = "sweep.yaml"):
    p = dir_ / name
    p.write_text(text)
    return p


def test_grid_list_random_expand_to_the_cartesian_product_last_key_fastest(tiny):
    p = write_sweep(tiny.parent, """
base: tiny.yaml
seeds: 2
vary:
  firmware.computation_delay_s: [0, 0.25T, 0.5T]
  firmware.w: {grid: [0.9, 1.1, 5]}
  plant.viscous_friction: {random: uniform, range: [0.0, 2.0], count: 3, seed: 7}
""")
    s = spec.load(p)
    w = list(np.linspace(0.9, 1.1, 5))
    fr = list(np.random.default_rng(7).uniform(0.0, 2.0, 3))
    delays = [spec.TMultiple(0.0), spec.TMultiple(0.25), spec.TMultiple(0.5)]
    assert s.axis("firmware.w").values == w
    assert s.axis("plant.viscous_friction").values == fr
    assert s.axis("firmware.computation_delay_s").values == delays
    pts = s.points()
    expected = [dict(zip(("firmware.computation_delay_s", "firmware.w", "plant.viscous_friction"), c))
                for c in itertools.product(delays, w, fr)]
    assert pts == expected
    assert s.seeds == [1, 2]
    runs = engine.plan(s, pts)
    assert len(runs) == 3 * 5 * 3 * 2
    assert all(r.status == "pending" for r in runs)
    # every (point, seed) is a different resolved config: all keys distinct
    assert len({r.key for r in runs}) == len(runs)


def test_an_integer_field_gets_integer_values_and_a_list_of_seeds_is_kept(tiny):
    s = spec.from_mapping({"base": str(tiny), "seeds": [5, 9], "vary": {"design.samples": {"grid": [200, 300, 3]}}},
                          str(tiny.parent / "s.yaml"))
    assert s.axis("design.samples").values == [200, 250, 300]
    assert all(type(v) is int for v in s.axis("design.samples").values)
    assert s.seeds == [5, 9]


def test_T_values_resolve_against_each_points_own_period(tiny):
    s = spec.from_mapping({"base": str(tiny), "vary": {"firmware.period_s": [0.001, 0.002],
                                                        "firmware.computation_delay_s": ["0.5T", "T"]}},
                          str(tiny.parent / "s.yaml"))
    runs = engine.plan(s, s.points())
    got = [(r.resolved["firmware.period_s"], r.resolved["firmware.computation_delay_s"], r.status) for r in runs]
    # 1T is not shorter than the period: those points fail at validation, named, without a key
    assert got[0] == (0.001, 0.0005, "pending") and got[2] == (0.002, 0.001, "pending")
    assert got[1][2] == "failed" and got[3][2] == "failed"
    assert "firmware.computation_delay_s: must be shorter than firmware.period_s" in runs[1].error
    assert runs[1].key is None
    assert [r.in_T["firmware.computation_delay_s"] for r in runs if r.status == "pending"] == [0.5, 0.5]


@settings(max_examples=40, deadline=None)
@given(factor=st.floats(0.0, 0.999), period_us=st.integers(100, 20000))
def test_T_multiple_is_the_factor_times_the_period_to_the_nanosecond(factor, period_us):
    doc = {"firmware": {"period_s": period_us * 1e-6}}
    v = point.resolve_value(spec.parse_time_value(f"{factor!r}T", "firmware.computation_delay_s", "x"), doc)
    assert abs(v * 1e9 - factor * period_us * 1e3) <= 0.5 + 1e-6 * period_us
    assert abs(v * 1e9 - round(v * 1e9)) < 1e-6  # a whole number of ns: config.seconds_to_ns accepts it
    config.seconds_to_ns(v, "x")


def test_run_key_is_sha256_of_the_resolved_yaml_with_seed_and_mode(tiny):
    s = spec.from_mapping({"base": str(tiny), "seeds": [3], "vary": {"firmware.w": [1.1]}}, str(tiny.parent / "s.yaml"))
    (r,) = engine.plan(s, s.points())
    doc = yaml.safe_load(tiny.read_text())
    doc["firmware"]["w"] = 1.1
    doc["timing"] = {"seed": 3}  # the seed key (point.default_seed_key): timing.seed
    cfg = config.from_mapping(doc, str(tiny))
    text = f"{point.KEY_VERSION}\nmode: virtual\nseed: 3\n" + config.dump(cfg)
    assert r.key == hashlib.sha256(text.encode()).hexdigest()
    # the same resolved config reached two ways has one key; another mode is another run
    s2 = spec.from_mapping({"base": str(tiny), "seeds": [3], "vary": {"firmware.w": [1.1],
                                                                     "firmware.kappa": [0.0]}}, str(tiny.parent / "s.yaml"))
    assert engine.plan(s2, s2.points())[0].key == r.key
    assert point.run_key(cfg, 3, "realtime") != r.key


def test_the_seed_goes_to_the_seed_key(tiny):
    assert point.default_seed_key() == ("timing.seed" if "timing" in config.SCHEMA.children else "design.seed")
    doc, cfg = point.resolve(yaml.safe_load(tiny.read_text()), str(tiny), {}, 42, "design.seed")
    assert cfg.raw["design"]["seed"] == 42


@pytest.mark.parametrize(
    "body, message",
    [
        ("vary: {firmware.computaton_delay_s: [0]}", "vary.firmware.computaton_delay_s: unknown config key 'firmware.computaton_delay_s'"),
        ("vary: {duration_s.x: [0]}", "vary.duration_s.x: duration_s is a value"),
        ("vary: {firmware.w: [0.5T]}", "vary.firmware.w[0]: '0.5T': the T suffix"),
        ("vary: {firmware.computation_delay_s: [0.0001, 0.5T]}", "give all values of an axis in T or all in seconds"),
        ("vary: {timing.seed: [1, 2]}", "vary.timing.seed: this is the seed key"),
        ("vary: {firmware.w: {grid: [1, 2]}}", "vary.firmware.w.grid: expected [start, stop, num]"),
        ("vary: {firmware.w: {random: gauss, range: [0, 1], count: 2}}", "vary.firmware.w.random: expected one of uniform, loguniform"),
        ("vary: {firmware.w: {linspace: [0, 1, 3]}}", "vary.firmware.w: expected a list of values"),
        ("seeds: 0", "seeds: must be >= 1"),
        ("mode: lockstep", "mode: expected one of virtual, realtime"),
        ("executor: {kind: local, scheduler: tcp://127.0.0.1:1}", "executor.scheduler: only for kind dask"),
        ("sweeps: 3", ".sweeps: unknown key"),
        ("set: {firmware.nope: 1}", "set.firmware.nope: unknown config key"),
    ],
)
def test_a_bad_sweep_file_is_one_line_naming_the_file_and_the_field(tiny, body, message):
    p = write_sweep(tiny.parent, f"base: tiny.yaml\n{body}\n")
    with pytest.raises(ConfigError) as ei:
        spec.load(p)
    text = str(ei.value)
    assert "\n" not in text
    assert text.startswith(str(p))
    assert message in text


def test_keys_under_an_open_map_are_accepted_and_a_missing_base_is_named(tiny):
    assert point.check_key("design.overrides.g_bar", "x") is None
    assert point.check_key("arm.parameters.m2.real", "x") is None
    assert point.check_key("firmware.w", "x").kind == "float"
    p = write_sweep(tiny.parent, "base: nowhere.yaml\n")
    with pytest.raises(ConfigError, match=r"sweep.yaml: base: nowhere.yaml: no such config"):
        spec.load(p)


def test_the_documented_example_is_a_valid_sweep_file(tmp_path):
    lines = spec.__doc__.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("    "))
    block = list(itertools.takewhile(lambda line: line.startswith("    ") or not line.strip(), lines[start:]))
    doc = yaml.safe_load("\n".join(line[4:] for line in block))
    s = spec.from_mapping(doc, str(tmp_path / "example.yaml"))
    assert [a.key for a in s.axes] == ["firmware.computation_delay_s", "firmware.w", "arm.initial_error"]
    assert len(s.points()) == 4 * 3 * 3 and s.seeds == [1, 2, 3]
    runs = engine.plan(s, s.points())
    assert all(r.status == "pending" for r in runs)
    assert {r.resolved["firmware.computation_delay_s"] for r in runs} == {0.0, 0.00025, 0.0005, 0.00075}


def test_find_margin_tolerance_is_in_the_axis_unit(tiny):
    s = spec.from_mapping({"base": str(tiny), "vary": {"firmware.computation_delay_s": [0, "0.75T"],
                                                        "plant.viscous_friction": [0.0, 100.0],
                                                        "firmware.period_s": [0.001, 0.002]}}, "s.yaml")
    assert engine.parse_tolerance("0.05T", s.axis("firmware.computation_delay_s"), "--tolerance") == 0.05
    assert engine.parse_tolerance("0.05", s.axis("firmware.computation_delay_s"), "--tolerance") == 0.05
    assert engine.parse_tolerance("5", s.axis("plant.viscous_friction"), "--tolerance") == 5.0
    with pytest.raises(ConfigError, match="swept in seconds"):
        engine.parse_tolerance("0.1T", s.axis("firmware.period_s"), "--tolerance")
    with pytest.raises(ConfigError, match="positive"):
        engine.parse_tolerance("-1", s.axis("plant.viscous_friction"), "--tolerance")
    with pytest.raises(ConfigError, match="not one of the keys in vary"):
        s.axis("firmware.w")


def _second_base(tiny, **changes):
    doc = yaml.safe_load(tiny.read_text())
    doc.update(changes)
    p = tiny.parent / "other.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def test_the_base_can_be_an_axis_with_its_own_overrides(tiny):
    _second_base(tiny, duration_s=0.05)
    p = write_sweep(tiny.parent, """
seeds: 2
set: {design.samples: 150}
vary:
  base:
    tiny.yaml: {firmware.period_s: 0.002, firmware.computation_delay_s: 0.5T}
    other.yaml: null
  bus.actuation: [on_receipt, next_sync]
""")
    s = spec.load(p)
    assert [a.key for a in s.axes] == ["base", "bus.actuation"]
    assert s.axis("base").values == ["tiny.yaml", "other.yaml"]
    runs = engine.plan(s, s.points())
    assert len(runs) == 2 * 2 * 2 and all(r.status == "pending" for r in runs)
    by = {(r.resolved["base"], r.resolved["bus.actuation"], r.seed): r for r in runs}
    assert len({r.key for r in runs}) == 8
    # each run is exactly the point resolved by hand from its own base (the keys agree)
    for (base, act, seed), r in by.items():
        over = {"design.samples": 150, "bus.actuation": act}
        if base == "tiny.yaml":
            over |= {"firmware.period_s": 0.002, "firmware.computation_delay_s": spec.TMultiple(0.5)}
        doc0 = point.read_config_doc(tiny.parent / base)
        _doc, cfg = point.resolve(doc0, str(tiny.parent / base), over, seed)
        assert r.key == point.run_key(cfg, seed, "virtual")
        if base == "tiny.yaml":  # 0.5T of its own period
            assert cfg.lower_period_ns == 2_000_000 and _doc["firmware"]["computation_delay_s"] == 0.001
        else:
            assert cfg.duration_ns == 50_000_000 and cfg.lower_period_ns == 1_000_000
    # the list form: no overrides of its own
    s2 = spec.from_mapping({"vary": {"base": ["tiny.yaml", "other.yaml"]}}, str(tiny.parent / "s.yaml"))
    assert [b.fixed for b in s2.bases.values()] == [{}, {}]


@pytest.mark.parametrize("body, message", [
    ("seeds: 1\n", r"sweep.yaml: base: missing"),
    ("base: tiny.yaml\nvary: {base: [tiny.yaml]}\n", r"sweep.yaml: base: give the base config here or in vary.base, not both"),
    ("vary: {base: []}\n", r"sweep.yaml: vary.base: empty list of configs"),
    ("vary: {base: tiny.yaml}\n", r"sweep.yaml: vary.base: expected a list of configs"),
    ("vary: {base: [tiny.yaml, tiny.yaml]}\n", r"sweep.yaml: vary.base\[1\]: tiny.yaml is given twice"),
    ("vary: {base: [tiny.yaml, nowhere.yaml]}\n", r"sweep.yaml: vary.base\[1\]: nowhere.yaml: no such config"),
    ("vary: {base: {tiny.yaml: {firmware.bogus: 1}}}\n", r"sweep.yaml: vary.base.tiny.yaml.firmware.bogus: unknown config key"),
    ("vary: {base: {tiny.yaml: 3}}\n", r"sweep.yaml: vary.base.tiny.yaml: expected a mapping of dotted config keys"),
    ("set: {duration_s: 0.1}\nvary: {base: {tiny.yaml: {duration_s: 0.2}}}\n", r"vary.base.tiny.yaml.duration_s: also given in set"),
    ("vary: {base: {tiny.yaml: {duration_s: 0.2}}, duration_s: [0.1]}\n", r"vary.duration_s: also given in vary.base.tiny.yaml"),
    ("vary: {base: {tiny.yaml: {timing.seed: 2}}}\n", r"vary.base.tiny.yaml.timing.seed: this is the seed key"),
])  # fmt: skip
def test_a_bad_base_axis_is_one_line_naming_the_field(tiny, body, message):
    p = write_sweep(tiny.parent, body)
    with pytest.raises(ConfigError, match=message):
        spec.load(p)
