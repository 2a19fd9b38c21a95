"""The schedule with the timing models (hil.schedule.Timeline) in virtual time: the identity model makes
exactly the calls of the plain tick; the modelled instants obey the model's own identities (fixed delay,
wire durations, ID-order serialization, overrun policies, frame loss by index, clocks); `timing:` in the
config reaches summary.json."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil import compose, config
from hil.errors import ConfigError
from hil.nodes import GroundTruth
from hil.protocol.from_config import layout_of
from hil.results import torque_digest
from hil.schedule import ABORTED, AFTER_END, APPLIED, DROPPED, LOST, MISSED, Schedule, Timeline
from hil.simulate import simulate
from hil.timing.canbus import frame_duration_ns

GOLDEN = Path(__file__).resolve().parents[1] / "trace" / "data" / "golden.yaml"  # ch5, 20 ms, 0.2 ms delay


@pytest.fixture(scope="module")
def base():
    return config.load(GOLDEN)


def _cores(cfg):
    design = compose.design_of(cfg)
    return compose.plant_of(cfg, GroundTruth(1)), compose.firmware_of(cfg, design)


def _legacy_calls(cfg):
    """The plain tick (hil simulate without timing): on_sync(t_k), step, on_command(t_k + d)."""
    plant, fw = _cores(cfg)
    calls = []
    for k in range(cfg.ticks):
        t = k * cfg.lower_period_ns
        pos, vel = plant.on_sync(t)
        calls.append(("sample", k, t))
        cmd, _ = fw.step(k, t, pos, vel)
        plant.on_command(t + cfg.computation_delay_ns, cmd)
        calls.append(("command", k, t + cfg.computation_delay_ns))
    return calls, torque_digest(fw.log_cmd)


def _timeline_calls(cfg, seed=None):
    plant, fw = _cores(cfg)
    calls = []

    def sample(k, t):
        calls.append(("sample", k, t))
        return plant.on_sync(t)

    def command(k, t, counts):
        calls.append(("command", k, t))
        plant.on_command(t, counts)

    tl = Timeline(Schedule.of(cfg, seed), layout_of(cfg))
    tl.run(sample, lambda k, t, p, v: fw.step(k, t, p, v)[0], command)
    return calls, torque_digest(fw.log_cmd), tl


@pytest.mark.parametrize("actuation", ["on_receipt", "next_sync"])
def test_identity_timeline_makes_the_calls_of_the_plain_tick(base, actuation):
    cfg = base.with_overrides({"bus.actuation": actuation})
    assert Schedule.of(cfg).is_identity
    legacy, d0 = _legacy_calls(cfg)
    calls, d1, tl = _timeline_calls(cfg)
    assert calls == legacy and d1 == d0
    assert tl.summary()["lower"]["overruns"] == 0 and tl.missed_feedback == 0


def test_fixed_delay_and_jitter_latency_is_the_delay(base):
    cfg = base.with_overrides({"timing": {"seed": 5, "sync_jitter": {"kind": "uniform", "low_s": -1e-4, "high_s": 1e-4}}})
    _calls, _d, tl = _timeline_calls(cfg)
    r = tl.records.arrays()
    sched = Schedule.of(cfg)
    assert r["sync_ns"].tolist() == [sched.model.sample_instant(k) for k in range(cfg.ticks)]
    assert len(set(np.diff(r["sync_ns"]).tolist())) > 1  # jittered
    assert np.array_equal(r["applied_ns"] - r["sample_ns"], np.full(cfg.ticks, cfg.computation_delay_ns))


def test_wire_timing_serializes_in_id_order_with_exact_frame_durations(base):
    cfg = base.with_overrides({"timing": {"wire": True}})
    calls, _d, tl = _timeline_calls(cfg)
    lay = layout_of(cfg)
    r = tl.records.arrays()
    br = cfg.bus.bitrate
    for k in range(cfg.ticks):
        sync = lay.encode_sync(k % 256)
        # the bus is idle at every SYNC here: delivered one SYNC frame after t_k; the drives sample then
        assert r["sync_wire_ns"][k] - r["sync_ns"][k] == frame_duration_ns(sync, br) - 3 * 1000
        assert r["sample_ns"][k] == r["sync_wire_ns"][k]
    txs = list(tl.bus.transmissions())
    per_tick = [tx for tx in txs if tx.msg.arbitration_id in (0x181, 0x182)]
    # the two drives answer at the same instant: 0x181 wins, 0x182 starts at the end of its intermission
    for a, b in zip(per_tick[::2], per_tick[1::2]):
        assert (a.msg.arbitration_id, b.msg.arbitration_id) == (0x181, 0x182)
        assert b.start_ns == a.end_ns
    # feedback complete = the last TPDO's end of frame; the RPDOs queue after the computation
    last_fb = [b.delivery_ns for b in per_tick[1::2]]
    assert r["tpdo_ns"].tolist() == last_fb
    assert np.array_equal(r["ready_ns"], r["tpdo_ns"] + cfg.computation_delay_ns)
    assert np.all(r["applied_ns"] > r["ready_ns"])
    assert [c[0] for c in calls] == ["sample", "command"] * cfg.ticks


def test_overrun_policies(base):
    comp = {"lower": {"kind": "uniform", "low_s": 5e-4, "high_s": 1.5e-3}}
    out = {}
    for policy in ("late", "skip", "abort_hold"):
        cfg = base.with_overrides({"firmware.computation_delay_s": 0.0,
                                   "timing": {"seed": 2, "computation": comp, "overrun": policy}})
        calls, digest, tl = _timeline_calls(cfg)
        r = tl.records.arrays()
        over = r["ready_ns"][:-1] > r["sync_ns"][1:]
        assert np.array_equal(r["overrun"][:-1].astype(bool), over)  # overrun <=> not ready by the next SYNC
        act = r["action"]
        if policy == "late":
            assert set(act.tolist()) <= {APPLIED, AFTER_END}
            done = act == APPLIED
            assert np.array_equal(r["applied_ns"][done], r["ready_ns"][done])
            assert np.all(r["ready_ns"][~done] > cfg.duration_ns)
        elif policy == "skip":
            assert np.all((act == DROPPED) == r["overrun"].astype(bool))
        else:
            assert np.all((act == ABORTED) == r["overrun"].astype(bool))
            # an aborted computation frees the processor at the next SYNC
            ab = np.flatnonzero(act[:-1] == ABORTED)
            assert np.all(r["start_ns"][ab + 1] >= r["sync_ns"][ab + 1])
        assert tl.summary()["lower"]["overruns"] == int(r["overrun"].sum()) > 0
        commands = sum(1 for c in calls if c[0] == "command")
        assert commands == int((act == APPLIED).sum())
        out[policy] = digest
    assert len(set(out.values())) == 3


def test_frame_loss_by_index_misses_exactly_those_ticks(base):
    cfg = base.with_overrides({"timing": {"frame_loss": {"0x182": {"indices": [3, 7]}, "0x202": {"indices": [10]}}}})
    calls, _d, tl = _timeline_calls(cfg)
    act = tl.records.arrays()["action"].tolist()
    assert [k for k, a in enumerate(act) if a == MISSED] == [3, 7]
    # RPDO 0x202 number 10 (0-based, counted per ID) is the 11th command sent: ticks 3 and 7 sent none
    sent = [k for k in range(cfg.ticks) if k not in (3, 7)]
    assert [k for k, a in enumerate(act) if a == LOST] == [sent[10]] == [12]
    assert tl.missed_feedback == 2 and tl.commands_lost == 1
    commanded = [c[1] for c in calls if c[0] == "command"]
    assert commanded == [k for k in sent if k != 12]


def test_drive_clock_shifts_the_sample_not_the_sync(base):
    cfg = base.with_overrides({"timing": {"clocks": {"plant": {"offset_s": -2e-5, "drift_ppm": 100}}}})
    _c, _d, tl = _timeline_calls(cfg)
    r = tl.records.arrays()
    m = Schedule.of(cfg).model
    assert r["sync_ns"].tolist() == [k * cfg.lower_period_ns for k in range(cfg.ticks)]
    assert r["sample_ns"].tolist() == [max(0, m.drive_sample_instant("plant", k)) for k in range(cfg.ticks)]
    assert r["sample_ns"][1] != r["sync_ns"][1]


def test_wire_with_a_drive_clock_far_ahead_is_refused(base):
    cfg = base.with_overrides({"timing": {"wire": True, "clocks": {"plant": {"offset_s": 2e-4}}}})
    with pytest.raises(ConfigError, match=r"timing.clocks.plant: .*lead"):
        _timeline_calls(cfg)


def test_summary_has_the_model_and_the_same_seed_gives_the_same_run(base):
    t = {"seed": 11, "wire": True, "sync_jitter": {"kind": "normal", "std_s": 3e-5, "clip_s": 1e-4},
         "frame_loss": {"default": {"probability": 0.05}}}
    cfg = base.with_overrides({"timing": t})
    a, _ = simulate(cfg, None)
    b, _ = simulate(cfg, None)
    c, _ = simulate(cfg.with_overrides({"timing.seed": 12}), None)
    assert a["torque_sequence_sha256"] == b["torque_sequence_sha256"] != c["torque_sequence_sha256"]
    tm = a["timing_model"]
    assert tm["seed"] == 11 and tm["sync_jitter"] == {"kind": "normal", "std_ns": 30000, "clip_ns": 100000}
    assert tm["wire"]["bitrate"] == cfg.bus.bitrate and 0 < tm["bus_load"] < 1
    assert set(a["timing"]["lower"]) >= {"overruns", "missed_feedback"}
    plain, _ = simulate(base, None)
    assert "timing_model" not in plain and "timing" not in plain


def test_timing_section_errors_name_the_key(tmp_path):
    doc = GOLDEN.read_text() + "timing:\n  sync_jitter: {kind: normal, std_s: 1.0e-5}\n"
    p = tmp_path / "bad.yaml"
    p.write_text(doc)
    with pytest.raises(ConfigError, match=r"bad.yaml: timing.sync_jitter.clip_s: missing required field"):
        config.load(p)
    p.write_text(GOLDEN.read_text() + "timing:\n  wire: 3\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: timing.wire: expected true"):
        config.load(p)


def test_empirical_file_is_relative_to_the_config(tmp_path):
    (tmp_path / "sub").mkdir()
    np.save(tmp_path / "sub" / "jit.npy", np.array([0, 10_000, -10_000, 5_000], dtype=np.int64))
    p = tmp_path / "sub" / "c.yaml"
    p.write_text(GOLDEN.read_text() + "timing:\n  sync_jitter: {kind: empirical, file: jit.npy, unit: ns}\n")
    cfg = config.load(p)
    assert cfg.timing.sync_jitter.samples_ns == (0, 10_000, -10_000, 5_000)
    again = cfg.with_overrides({"timing.seed": 4})  # overrides keep resolving relative to the file
    assert again.timing.seed == 4 and again.timing.sync_jitter.samples_ns == cfg.timing.sync_jitter.samples_ns


@pytest.mark.parametrize("actuation", ["on_receipt", "next_sync"])
def test_hil_simulate_identity_loop_is_the_plain_tick(base, actuation):
    """run_virtual's identity loop (ticker without a policy, release at t + release_delay_ns) makes the
    calls of the plain tick: sample_instant(k) = k T, release_instant(k, t) = t + the delay."""
    from hil.simulate import run_virtual

    cfg = base.with_overrides({"bus.actuation": actuation})
    sched = Schedule.of(cfg)
    assert sched.is_identity and sched.release_delay_ns == cfg.computation_delay_ns > 0
    for k in range(0, cfg.ticks, 7):
        t = sched.sample_instant(k)
        assert t == k * sched.period_ns and sched.release_instant(k, t) == t + sched.release_delay_ns
    jitter = {"timing": {"seed": 5, "sync_jitter": {"kind": "uniform", "low_s": -1e-4, "high_s": 1e-4}}}
    assert Schedule.of(cfg.with_overrides(jitter)).release_delay_ns is None
    legacy, digest = _legacy_calls(cfg)
    plant, fw, _ = run_virtual(cfg)
    assert torque_digest(fw.log_cmd) == digest and fw.log_t == [t for kind, _k, t in legacy if kind == "sample"]
    want_applied = [t for kind, _k, t in legacy if kind == "command"]
    if actuation == "on_receipt":
        assert plant.applied_t == want_applied
