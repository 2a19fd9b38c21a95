"""The `timing:` parser: a full section, one-line errors naming the key path, empirical files."""

import json

import numpy as np
import pytest
import yaml

from hil.errors import ConfigError
from hil.timing import (
    BernoulliLoss,
    ClockSpec,
    Empirical,
    Fixed,
    GilbertElliottLoss,
    IndexLoss,
    NoJitter,
    NormalDelay,
    NormalJitter,
    OpCountDelay,
    Periodic,
    TimingModel,
    Uniform,
    parse_timing,
)

FULL = {
    "seed": 7,
    "sync_jitter": {"kind": "normal", "std_s": 5.0e-5, "clip_s": 2.0e-4},
    "sync_periodic": {"amplitude_s": 1.0e-5, "period_s": 0.1, "phase_rad": 0.5},
    "sync_drift_ppm": 20.5,
    "clocks": {"plant": {"offset_s": 2.0e-6, "drift_ppm": -30.0}, "firmware": {"drift_ppm": 1.0}},
    "computation": {
        "upper": {"kind": "opcount", "time_per_mul_s": 3.0e-6, "time_per_add_s": 2.0e-6},
        "lower": {"kind": "opcount", "time_per_op_s": 3.0e-7, "p": 1},
    },
    "overrun": {"upper": "abort_hold", "lower": "skip"},
    "frame_loss": {
        0x181: {"probability": 0.01},
        "0x182": {"burst": {"p_enter": 0.01, "p_exit": 0.5}},
        0x183: {"indices": [12, 10, 11]},
        "default": {"probability": 0.001},
    },
}


def test_full_section():
    s = parse_timing(FULL, "cfg.yaml")
    assert s.seed == 7
    assert s.sync_jitter == NormalJitter(50_000, 200_000)
    assert s.sync_periodic == Periodic(10_000, 100_000_000, 0.5)
    assert s.sync_drift_ppb == 20_500
    assert s.clocks == {"plant": ClockSpec(2_000, -30_000), "firmware": ClockSpec(0, 1_000)}
    assert s.computation == {"upper": OpCountDelay(3_000, 2_000), "lower": OpCountDelay(300, 300, p=1)}
    assert s.overrun == {"upper": "abort_hold", "lower": "skip"}
    assert s.frame_loss == {
        0x181: BernoulliLoss(0.01),
        0x182: GilbertElliottLoss(0.01, 0.5, 0.0, 1.0),
        0x183: IndexLoss((10, 11, 12)),
    }
    assert s.frame_loss_default == BernoulliLoss(0.001)
    d = s.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert d["frame_loss_default"] == {"kind": "probability", "probability": 0.001}
    assert d["seed"] == 7 and d["sync_drift_ppm"] == 20.5 and d["clocks"]["plant"] == {"offset_ns": 2000,
                                                                                       "drift_ppm": -30.0}
    assert set(d["frame_loss"]) == {"0x181", "0x182", "0x183"}
    m = TimingModel.build(s, period_ns=500_000, upper_ratio=16, n_ticks=6000, n_joints=3, scheme="ch6_hierarchical")
    md = m.to_dict()
    assert json.loads(json.dumps(md)) == md
    assert md["seed"] == 7 and md["opcount"]["upper"]["delay_ns"] == 607 * 3000 + 488 * 2000
    assert m.overrun_policy("upper").kind == "abort_hold"


def test_defaults_and_other_kinds():
    s = parse_timing({}, "cfg.yaml")
    assert s.seed == 0 and s.sync_jitter == NoJitter() and s.overrun == {"upper": "late", "lower": "late"}
    assert parse_timing(None, "cfg.yaml") == s
    s = parse_timing({"sync_jitter": {"kind": "uniform", "low_s": -1e-5, "high_s": 2e-5}, "overrun": "skip",
                      "computation": {"lower": {"kind": "normal", "mean_s": 1e-4, "std_s": 1e-5, "max_s": 3e-4},
                                      "upper": {"kind": "fixed", "delay_s": 0.001}}}, "cfg.yaml")
    assert s.sync_jitter == Uniform(-10_000, 20_000)
    assert s.overrun == {"upper": "skip", "lower": "skip"}
    assert s.computation == {"lower": NormalDelay(100_000, 10_000, 300_000), "upper": Fixed(1_000_000)}
    assert parse_timing({"sync_jitter": {"kind": "none"}}, "cfg.yaml").sync_jitter == NoJitter()
    ge = parse_timing({"frame_loss": {1: {"burst": {"p_enter": 0.1, "p_exit": 0.2, "loss_good": 0.01,
                                                    "loss_bad": 0.9}}}}, "c.yaml").frame_loss[1]
    assert ge == GilbertElliottLoss(0.1, 0.2, 0.01, 0.9)


BAD = [
    ({"sync_jitter": {"kind": "normal", "std_s": -1e-6, "clip_s": 1e-5}}, "timing.sync_jitter.std_s: must be >= 0"),
    ({"sync_jitter": {"kind": "normal", "std_s": 1e-6}}, "timing.sync_jitter.clip_s: missing required field"),
    ({"sync_jitter": {"kind": "normal", "std_s": 1e-6, "clip_s": -1e-6}}, "timing.sync_jitter.clip_s: must be >= 0"),
    ({"sync_jitter": {"kind": "normal", "std_s": 1.5e-10, "clip_s": 1e-6}},
     "timing.sync_jitter.std_s: 1.5e-10 s is not a whole number of nanoseconds"),
    ({"sync_jitter": {"kind": "gauss"}}, "timing.sync_jitter.kind: expected one of none, uniform, normal, empirical"),
    ({"sync_jitter": {"std_s": 1e-6}}, "timing.sync_jitter.kind: missing required field"),
    ({"sync_jitter": {"kind": "uniform", "low_s": 1e-5, "high_s": 0.0}}, "timing.sync_jitter.high_s: must be >= low_s"),
    ({"sync_jitter": {"kind": "uniform", "low_s": "a", "high_s": 0.0}}, "timing.sync_jitter.low_s: expected a number"),
    ({"sync_jitter": {"kind": "none", "std_s": 1.0}}, "timing.sync_jitter.std_s: unknown key"),
    ({"sync_jitter": 3}, "timing.sync_jitter: expected a mapping"),
    ({"jitter": {}}, "timing.jitter: unknown key (known here: seed, sync_jitter"),
    ({"seed": -1}, "timing.seed: must be >= 0"),
    ({"seed": 1.5}, "timing.seed: expected an integer"),
    ({"seed": True}, "timing.seed: expected an integer, got a boolean"),
    ({"sync_periodic": {"amplitude_s": 1e-6}}, "timing.sync_periodic.period_s: missing required field"),
    ({"sync_periodic": {"amplitude_s": 1e-6, "period_s": 0.0}}, "timing.sync_periodic.period_s: must be > 0"),
    ({"sync_drift_ppm": 5000.0}, "timing.sync_drift_ppm: |drift| must be <= 1000 ppm"),
    ({"sync_drift_ppm": 1.00001}, "timing.sync_drift_ppm: 1.00001 ppm is not a whole number of ppb"),
    ({"clocks": {"plant": {"offset": 1.0}}}, "timing.clocks.plant.offset: unknown key"),
    ({"clocks": {"pl-ant": {}}}, "timing.clocks.pl-ant: a node name is letters, digits and _"),
    ({"clocks": [1]}, "timing.clocks: expected a mapping of node name -> clock"),
    ({"computation": {"middle": {}}}, "timing.computation.middle: unknown key (known here: upper, lower)"),
    ({"computation": {"lower": {"kind": "fixed", "delay_s": -1e-6}}}, "timing.computation.lower.delay_s: must be >= 0"),
    ({"computation": {"lower": {"kind": "uniform", "low_s": -1e-6, "high_s": 1e-6}}},
     "timing.computation.lower.low_s: must be >= 0"),
    ({"computation": {"lower": {"kind": "normal", "mean_s": 1e-4, "std_s": -1e-6}}},
     "timing.computation.lower.std_s: must be >= 0"),
    ({"computation": {"lower": {"kind": "normal", "mean_s": 1e-4, "std_s": 1e-6, "max_s": 1e-5}}},
     "timing.computation.lower.max_s: must be >= mean_s"),
    ({"computation": {"lower": {"kind": "opcount", "time_per_mul_s": 1e-6}}},
     "timing.computation.lower.time_per_add_s: missing required field"),
    ({"computation": {"lower": {"kind": "opcount", "time_per_op_s": 1e-6, "time_per_add_s": 1e-6}}},
     "timing.computation.lower.time_per_add_s: give time_per_op_s, or time_per_mul_s and time_per_add_s"),
    ({"computation": {"lower": {"kind": "opcount", "time_per_op_s": 1e-6, "p": 1.5}}},
     "timing.computation.lower.p: expected an integer"),
    ({"computation": {"lower": {"kind": "opcount", "time_per_op_s": 1e-6, "mul": 4}}},
     "timing.computation.lower.add: explicit counts need both mul and add"),
    ({"overrun": "drop"}, "timing.overrun: expected one of skip, late, abort_hold"),
    ({"overrun": {"lower": "queue"}}, "timing.overrun.lower: expected one of skip, late, abort_hold"),
    ({"frame_loss": {0x181: {"probability": 1.5}}}, "timing.frame_loss.0x181.probability: must be a probability"),
    ({"frame_loss": {0x181: {}}}, "timing.frame_loss.0x181: give exactly one of probability, burst, indices"),
    ({"frame_loss": {0x181: {"probability": 0.1, "indices": [1]}}}, "timing.frame_loss.0x181: give exactly one"),
    ({"frame_loss": {"sync": {"probability": 0.1}}}, "timing.frame_loss.sync: expected a CAN ID"),
    ({"frame_loss": {"default": {"burst": {"p_enter": 2, "p_exit": 0.5}}}}, "timing.frame_loss.default.burst.p_enter: must be a"),
    ({"frame_loss": {0x181: {"probability": 0.1}, "0x181": {"probability": 0.2}}},
     "timing.frame_loss.0x181: CAN ID 0x181 is given twice"),
    ({"frame_loss": {0x181: {"burst": {"p_enter": 0.1}}}}, "timing.frame_loss.0x181.burst.p_exit: missing required"),
    ({"frame_loss": {0x181: {"burst": {"p_enter": 0.1, "p_exit": 0.0}}}}, "timing.frame_loss.0x181.burst.p_exit: must be > 0"),
    ({"frame_loss": {0x181: {"indices": [1, -2]}}}, "timing.frame_loss.0x181.indices[1]: must be >= 0"),
    ({"frame_loss": {0x181: {"indices": [1, 1]}}}, "timing.frame_loss.0x181.indices: a frame number is listed twice"),
    ({"frame_loss": {2**29: {"probability": 0.1}}}, "timing.frame_loss.0x20000000: a CAN ID is in [0, 0x1FFFFFFF]"),
    ({"sync_jitter": {"kind": "empirical", "file": "x.npy"}}, "timing.sync_jitter.unit: missing required field"),
    ({"sync_jitter": {"kind": "empirical", "file": "x.npy", "unit": "us"}}, "timing.sync_jitter.unit: expected s or ns"),
    ({"sync_jitter": {"kind": "empirical", "file": "x.npy", "unit": "s", "mode": "loop"}},
     "timing.sync_jitter.mode: expected resample or sequence"),
    ({"sync_jitter": {"kind": "empirical", "file": "missing.npy", "unit": "s"}},
     "timing.sync_jitter.file: cannot read"),
    ({"sync_jitter": {"kind": "empirical", "file": "x.json", "unit": "s"}},
     "timing.sync_jitter.file: x.json: expected a .npy, .csv or .txt file"),
    ("none", "timing: expected a mapping, got a string"),
]


@pytest.mark.parametrize("mapping, message", BAD)
def test_config_errors_are_one_line_with_the_key_path(mapping, message, tmp_path):
    with pytest.raises(ConfigError) as e:
        parse_timing(mapping, str(tmp_path / "cfg.yaml"))
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"{tmp_path / 'cfg.yaml'}: timing")
    assert message in msg, msg


def test_empirical_from_files(tmp_path):
    ns = np.array([0, 1500, -2500, 700], dtype=np.int64)
    np.save(tmp_path / "j.npy", ns)
    (tmp_path / "d.csv").write_text("# delay in seconds\n1.0e-5\n2.5e-5\n\n3e-6  # third\n")
    (tmp_path / "two.txt").write_text("1 100\n2 200\n3 300\n")
    np.save(tmp_path / "f.npy", np.array([1.0e-6, 2.0e-6]))
    cfg = str(tmp_path / "cfg.yaml")
    s = parse_timing({
        "sync_jitter": {"kind": "empirical", "file": "j.npy", "unit": "ns", "mode": "sequence"},
        "computation": {"lower": {"kind": "empirical", "file": "d.csv", "unit": "s"},
                        "upper": {"kind": "empirical", "file": str(tmp_path / "two.txt"), "unit": "ns", "column": 1}},
    }, cfg)
    assert s.sync_jitter == Empirical((0, 1500, -2500, 700), mode="sequence", source="j.npy", unit="ns")
    assert s.computation["lower"].samples_ns == (10_000, 25_000, 3_000)
    assert s.computation["upper"].samples_ns == (100, 200, 300)
    d = s.to_dict()["sync_jitter"]
    assert (d["count"], d["min_ns"], d["max_ns"], d["mode"]) == (4, -2500, 1500, "sequence")
    assert len(d["samples_sha256"]) == 64
    # a float .npy in seconds; an explicit base_dir resolves relative paths
    f = parse_timing({"sync_jitter": {"kind": "empirical", "file": "f.npy", "unit": "s"}}, "elsewhere.yaml",
                     base_dir=tmp_path)
    assert f.sync_jitter.samples_ns == (1_000, 2_000)
    # the replay is what the model returns
    m = TimingModel.build(s, period_ns=1_000_000, upper_ratio=2, n_ticks=4, n_joints=3, scheme="ch6_hierarchical")
    assert [m.sample_instant(k) for k in range(4)] == [0, 1_001_500, 1_997_500, 3_000_700]


@pytest.mark.parametrize(
    "write, entry, message",
    [
        (lambda p: np.save(p / "x.npy", np.array([1.5, 2.0])), {"file": "x.npy", "unit": "ns"},
         "x.npy[0] = 1.5 is not a whole number of ns"),
        (lambda p: (p / "x.csv").write_text("1e-10\n"), {"file": "x.csv", "unit": "s"},
         "x.csv[0]: 1e-10 s is not a whole number of nanoseconds"),
        (lambda p: (p / "x.txt").write_text("1 2\n3 4\n"), {"file": "x.txt", "unit": "ns"},
         "x.txt: expected one column of numbers (or set column)"),
        (lambda p: (p / "x.txt").write_text("1 2\n3 4\n"), {"file": "x.txt", "unit": "ns", "column": 2},
         "x.txt has 2 columns, column 2 asked"),
        (lambda p: (p / "x.txt").write_text("1\nabc\n"), {"file": "x.txt", "unit": "ns"}, "cannot read"),
        (lambda p: (p / "x.txt").write_text("# nothing\n"), {"file": "x.txt", "unit": "ns"}, "x.txt: no samples"),
        (lambda p: np.save(p / "x.npy", np.array([1.0, np.nan])), {"file": "x.npy", "unit": "s"}, "non-finite"),
        (lambda p: np.save(p / "x.npy", np.array([5, -3])), {"file": "x.npy", "unit": "ns", "delay": True},
         "x.npy[1]: a computation delay must be >= 0"),
    ],
)
def test_empirical_file_errors(write, entry, message, tmp_path):
    write(tmp_path)
    entry = dict(entry)
    delay = entry.pop("delay", False)
    e = {"kind": "empirical", **entry}
    mapping = {"computation": {"lower": e}} if delay else {"sync_jitter": e}
    key = "timing.computation.lower.file" if delay else "timing.sync_jitter.file"
    with pytest.raises(ConfigError) as err:
        parse_timing(mapping, str(tmp_path / "cfg.yaml"))
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{tmp_path / 'cfg.yaml'}: {key}: ") and message in msg, msg


def test_yaml_section_with_hex_ids_parses_like_the_mapping():
    text = """
timing:
  seed: 7
  sync_jitter: {kind: normal, std_s: 5.0e-5, clip_s: 2.0e-4}
  overrun: late
  frame_loss:
    0x181: {probability: 0.01}
    "0x182": {indices: [3]}
"""
    s = parse_timing(yaml.safe_load(text)["timing"], "cfg.yaml")
    assert s.frame_loss == {0x181: BernoulliLoss(0.01), 0x182: IndexLoss((3,))}
    assert s.sync_jitter == NormalJitter(50_000, 200_000) and s.seed == 7
