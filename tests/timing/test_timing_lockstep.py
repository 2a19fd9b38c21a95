"""Same config + seed: `hil simulate` and the lockstep bus run give bit-identical torque sequences with
every timing model on (the lockstep firmware runs the same hil.schedule.Timeline and tells the plant, in
TIME frames, the instants it acts at), and the same modelled overrun / missed-feedback counts."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil import config
from hil.runtime import launcher
from hil.simulate import simulate
from hil.transports.socketcan import vcan_available

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "trace" / "data" / "golden.yaml"  # ch5, cia402, 2 joints, 0.2 ms delay
CH6 = ROOT / "hil" / "examples" / "ch6_case_ii.yaml"  # hierarchical, fd layout, 3 joints

JITTER = {"seed": 3, "sync_jitter": {"kind": "normal", "std_s": 5e-5, "clip_s": 2e-4},
          "sync_periodic": {"amplitude_s": 2e-5, "period_s": 0.01}, "sync_drift_ppm": 40.0}  # fmt: skip
CASES = {
    "jitter": (GOLDEN, {}, JITTER),
    "delay_skip": (GOLDEN, {"firmware.computation_delay_s": 0.0},
                   {"seed": 4, "computation": {"lower": {"kind": "uniform", "low_s": 4e-4, "high_s": 1.4e-3}},
                    "overrun": "skip"}),
    "delay_late_next_sync": (GOLDEN, {"firmware.computation_delay_s": 0.0, "bus.actuation": "next_sync"},
                             {"seed": 5, "computation": {"lower": {"kind": "normal", "mean_s": 8e-4, "std_s": 3e-4,
                                                                    "max_s": 2e-3}}, "overrun": "late"}),
    "delay_late_on_receipt": (GOLDEN, {"firmware.computation_delay_s": 0.0, "bus.actuation": "on_receipt"},
                              {"seed": 5, "computation": {"lower": {"kind": "normal", "mean_s": 8e-4, "std_s": 3e-4,
                                                                     "max_s": 2e-3}}, "overrun": "late"}),
    "abort_hold": (GOLDEN, {"firmware.computation_delay_s": 0.0},
                   {"seed": 6, "computation": {"lower": {"kind": "uniform", "low_s": 4e-4, "high_s": 1.4e-3}},
                    "overrun": "abort_hold"}),
    "clocks": (GOLDEN, {}, {"clocks": {"plant": {"offset_s": -3e-5, "drift_ppm": 80.0}}}),
    "wire_loss": (GOLDEN, {}, {"seed": 7, "wire": True, "frame_loss": {"0x181": {"probability": 0.1},
                                                                    "0x202": {"burst": {"p_enter": 0.1, "p_exit": 0.5}}}}),
    "ch6_opcount_wire": (CH6, {"firmware.computation_delay_s": 0.0},
                         {"seed": 8, "wire": {"queue": "priority"}, "overrun": {"upper": "late", "lower": "skip"},
                          "computation": {"upper": {"kind": "opcount", "time_per_op_s": 4.0e-7},
                                          "lower": {"kind": "opcount", "time_per_op_s": 1.0e-6, "p": 1}},
                          "clocks": {"plant": {"offset_s": 1.0e-5}}}),
    "ch6_upper_overrun": (CH6, {"firmware.computation_delay_s": 0.0},
                          {"overrun": {"upper": "late", "lower": "skip"},
                           "computation": {"upper": {"kind": "opcount", "time_per_op_s": 8.0e-6}}}),
}


def _cfg(path: Path, overrides: dict, timing: dict, channel: str, duration: float) -> config.RunConfig:
    cfg = config.load(path)
    return cfg.with_overrides({"duration_s": duration, "bus.channel": channel, **overrides, "timing": timing})


def _same(cfg: config.RunConfig, transport: str, out: Path) -> tuple[dict, dict]:
    sim, _ = simulate(cfg, None)
    run = launcher.run(cfg, "lockstep", transport, out)
    assert run["torque_sequence_sha256"] == sim["torque_sequence_sha256"]
    assert run["samples"] == sim["samples"]
    assert run["max_error_norm"] == sim["max_error_norm"]
    assert run["timing_model"] == sim["timing_model"]
    for key in ("overruns", "missed_feedback"):
        assert run["timing"]["lower"][key] == sim["timing"]["lower"][key]
    assert run["verdict"] == sim["verdict"]
    return sim, run


@pytest.fixture(autouse=True)
def _private_bus_dir(bus_dir):
    return bus_dir


# delay_late_*: with the `late` overrun policy the firmware can send two command sets in one SYNC period;
# the CiA 402 drives take both as CiA 301 defines (a synchronous RPDO's buffer keeps the last frame before
# the SYNC; on receipt each applies as it comes), each repeat counted as duplicate_pdo, as hil simulate's
# Timeline applies / holds the later command.
@pytest.mark.parametrize("case", sorted(CASES))
def test_lockstep_local_bus_equals_simulate_with_timing_models(case, tmp_path):
    path, overrides, timing = CASES[case]
    cfg = _cfg(path, overrides, timing, f"tm{sorted(CASES).index(case)}", 0.06)
    sim, _run = _same(cfg, "local", tmp_path / "out")
    t = sim["timing"]["lower"]
    # each case exercises what it names (a case that changed nothing would prove nothing)
    if case in ("delay_skip", "abort_hold", "ch6_opcount_wire"):
        assert t["overruns"] > 0
    if case == "wire_loss":
        assert t["missed_feedback"] > 0 and t["commands_lost"] > 0
    if case in ("delay_late_next_sync", "delay_late_on_receipt"):
        assert t["applied_late"] > 0
        # two sets in one period did happen, and the drives took the second (the digests above are equal)
        assert _run["bus"]["ignored_frames"]["plant"]["duplicate_pdo"] > 0
    if case == "ch6_upper_overrun":  # 1095 operations x 8 us > the 8 ms upper period: every upper tick
        assert sim["timing"]["upper"]["overruns"] == _run["timing"]["upper"]["overruns"] > 0


def test_lockstep_python_can_virtual_equals_simulate_with_timing_models(tmp_path):
    path, overrides, timing = CASES["ch6_opcount_wire"]
    _same(_cfg(path, overrides, {**timing, **JITTER, "wire": True}, "tmv", 0.03), "virtual", tmp_path / "out")


@pytest.mark.vcan
@pytest.mark.skipif(not vcan_available("vcan0"), reason="no SocketCAN vcan0 here: run inside ../shared/tools/vcan-vm (see README)")
@pytest.mark.parametrize("case", ["wire_loss", "ch6_opcount_wire", "delay_skip"])
def test_lockstep_socketcan_equals_simulate_with_timing_models(case, tmp_path):
    path, overrides, timing = CASES[case]
    _same(_cfg(path, overrides, timing, "vcan0", 0.03), "socketcan", tmp_path / "out")


def test_simulate_trace_equals_lockstep_trace_with_the_modelled_instants(tmp_path):
    from hil.recording import schemas as sc
    from hil.recording.reader import read_trace
    from hil.trace.compare import compare, format_compare

    path, overrides, timing = CASES["wire_loss"]
    cfg = _cfg(path, overrides, {**timing, "sync_jitter": {"kind": "uniform", "low_s": -1e-4, "high_s": 1e-4}},
               "tmtrace", 0.03)
    sim, _ = simulate(cfg, tmp_path / "sim")
    launcher.run(cfg, "lockstep", "local", tmp_path / "ls")
    a, b = read_trace(tmp_path / "sim" / "trace.mcap"), read_trace(tmp_path / "ls" / "trace.mcap")
    r = compare(a, b, include_timing=True)
    assert r["same"], format_compare(r)
    rows = [p for _t, p in a.topic(sc.timing_topic("firmware"))]
    assert len(rows) == cfg.ticks
    for p in rows:
        assert isinstance(p["overrun"], int) and isinstance(p["missed_feedback"], bool)
        assert p["sync_ns"] < p["sync_wire_ns"] <= p["sample_ns"]
        if p["action"] == "applied":
            assert p["sample_ns"] < p["tpdo_ns"] < p["ready_ns"] < p["rpdo_ns"] == p["applied_ns"]
            assert p["latency_ns"] == p["applied_ns"] - p["sync_ns"]
        assert set(p) <= set(sc.TIMING_SCHEMA["properties"])
    assert sum(p["missed_feedback"] for p in rows) == sim["timing"]["lower"]["missed_feedback"] > 0
    meta = a.metadata["timing_model"]
    assert meta["seed"] == "7" and '"wire": {"queue": "fifo"}' in meta["spec"]
