"""Fault reactions and seeded fault injection (hil.faults) in lockstep bus runs: exact, deterministic."""

from __future__ import annotations

import json
import math
import random
import signal
from pathlib import Path

import can
import numpy as np
import pytest
from realtime_testlib import run_realtime_and

from hil import config, results
from hil.errors import ConfigError
from hil.faults import FrameFaults, NodeFaultEvents
from hil.faults import parse as parse_faults
from hil.recording import schemas as sc
from hil.recording.reader import read_trace
from hil.runtime import launcher

T = 1_000_000  # the examples' period (ch5_fig5_4), ns


@pytest.fixture(autouse=True)
def _private_bus_dir(bus_dir):
    return bus_dir


def example(name: str, **overrides) -> config.RunConfig:
    return config.load(f"examples/faults/{name}.yaml").with_overrides(overrides)


def zero_torque_instant(out) -> tuple[int, np.ndarray]:
    """The instant from which the plant applies zero torque on every joint to the end (ground truth)."""
    ts = np.load(out / "timeseries.npz")
    t, u = ts["t_ns"], ts["u_applied"]
    nonzero = np.nonzero(np.any(u != 0.0, axis=1))[0]
    assert nonzero.size and nonzero[-1] + 1 < t.size
    # the truth at t[i] is the torque of the step that ends at t[i]: the change happened at t[last nonzero]
    return int(t[nonzero[-1]]), u


def injected_events(out) -> list[tuple[int, dict]]:
    """The trace's /run/event records of injected faults, as (log time, payload)."""
    return [(t, e) for t, e in read_trace(out / "trace.mcap").topic(sc.EVENT) if str(e.get("kind", "")).startswith("injected_")]


def test_killed_firmware_every_drive_torque_zero_within_two_sync_periods(tmp_path):
    cfg = example("firmware_dies", duration_s=0.3, **{"bus.channel": "f1",
                  "faults.inject": [{"kind": "kill", "node": "firmware", "at_s": 0.15}]})  # fmt: skip
    s = launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    assert s["run"]["ticks_executed"] == 150  # SYNCs at 0 .. 149 ms, none from 150 ms
    last_sync = 149 * T
    t_zero, u = zero_torque_instant(tmp_path / "out")
    assert np.any(u[:100] != 0.0)  # it was commanding before
    # RPDO timeout 0x1400:5 = 1 ms after the last RPDO (released at the SYNC, no computation delay),
    # detected at the first TIME frame after it (T/4 apart): exactly 1.25 periods after the last SYNC
    assert t_zero - last_sync <= 2 * T
    assert t_zero == last_sync + T + T // 4
    frames = s["bus"]["frames_per_id"]
    assert frames.get("0x081", 0) >= 1 and frames.get("0x082", 0) >= 1  # the drives' EMCYs are on the bus
    assert frames["0x080"] == 150
    # the kill is one event of the trace, at the first tick it silenced (150 ms), from the firmware
    (t, e), = injected_events(tmp_path / "out")
    assert (t, e["source"], e["kind"], e["fault"], e["level"]) == (150 * T, "firmware", "injected_kill", 0, "fault")


def test_lossy_feedback_counts_are_the_seeded_draws(tmp_path):
    cfg = example("lossy_feedback", duration_s=0.4, **{"bus.channel": "f2"})
    s = launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    ticks = cfg.ticks
    assert s["run"]["ticks_executed"] == ticks and not s["run"]["interrupted"]  # the run completes
    # the documented rule, written out: one draw per received frame of the id from Random("<seed>/<index>")
    r181 = random.Random("7/0")
    d181 = [r181.random() < 0.01 for _ in range(ticks)]
    r182 = random.Random("7/1")
    d182 = [r182.random() < 0.10 for _ in range(ticks)]
    got = s["bus"]["ignored_frames"]["firmware"]
    assert got.get("injected_drop_0x181", 0) == sum(d181)
    assert got["injected_drop_0x182"] == sum(d182) > 0
    assert s["timing"]["lower"]["missed_feedback"] == sum(a or b for a, b in zip(d181, d182))
    assert s["bus"]["frames_per_id"]["0x182"] == ticks  # every TPDO was on the bus: lost at the receiver
    # every injected drop is an event of the trace: its id, the index of the draw that fired it, and the
    # bus time of that draw (the k-th TPDO of an id answers the SYNC at k T), exactly the seeded sequence
    events = injected_events(tmp_path / "out")
    assert len(events) == got.get("injected_drop_0x181", 0) + got["injected_drop_0x182"]
    for cid, fault, draws in ((0x181, 0, d181), (0x182, 1, d182)):
        mine = [(t, e) for t, e in events if e["cob_id"] == cid]
        assert [e["draw"] for _t, e in mine] == [k for k, hit in enumerate(draws) if hit]
        assert all(t == e["draw"] * T and e["fault"] == fault for t, e in mine)
        assert {(e["source"], e["kind"], e["level"]) for _t, e in mine} <= {("firmware", "injected_drop", "fault")}


def test_drive_emcy_stops_the_firmware_with_one_line(tmp_path):
    cfg = example("lossy_feedback", duration_s=0.3, **{"bus.channel": "f3", "faults.watchdogs.sync_watchdog_periods": 2,
                  "faults.inject": [{"kind": "sync_loss", "at_s": 0.1, "for_s": 0.005}]})  # fmt: skip
    with pytest.raises(launcher.ChildFailed) as e:
        launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    msg = str(e.value)
    assert "\n" not in msg and "drive 1: EMCY 0x8100 (SYNC watchdog)" in msg and "NMT stop" in msg
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())  # the reason is in the summary too
    # read at the first tick after the 5 ms window: t = 105 ms, exactly
    assert "drive 1: EMCY 0x8100 (SYNC watchdog) at t = 0.105000 s" in summary["run"]["failure"]
    # the drives stopped the torque on their own, 2 periods + the TIME grid after the last SYNC (99 ms)
    t_zero, _u = zero_torque_instant(tmp_path / "out")
    assert t_zero == 99 * T + 2 * T + T // 4


def test_no_faults_configured_is_no_injection():
    cfg = config.load("ch5_fig5_4")
    assert cfg.faults.inject == () and not FrameFaults(cfg.faults, "firmware")


def msg(cid: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(arbitration_id=cid, data=data, is_extended_id=False)


def test_frame_faults_schedule_duplicate_and_corrupt():
    sec = parse_faults({"seed": 3, "inject": [
        {"kind": "drop", "id": 0x181, "at_s": [0.002, 0.0025, 0.010]},
        {"kind": "duplicate", "id": 0x201, "probability": 1.0, "to": "plant"},
        {"kind": "corrupt", "id": 0x182, "probability": 1.0},
    ]}, "faults")  # fmt: skip
    fw = FrameFaults(sec, "firmware")
    kept = [len(fw.on_receive(k * T, msg(0x181))) for k in range(12)]
    # the instants 2 and 2.5 ms fire once at the first frame at/after them (t = 2 ms, 3 ms), 10 ms at 10 ms
    assert kept == [1, 1, 0, 0, 1, 1, 1, 1, 1, 1, 0, 1]
    assert fw.counts[("drop", 0x181)] == 3
    out = fw.on_receive(0, msg(0x182, bytes(range(8))))
    diff = int.from_bytes(bytes(out[0].data), "big") ^ int.from_bytes(bytes(range(8)), "big")
    assert len(out) == 1 and bin(diff).count("1") == 1  # exactly one bit flipped
    m = msg(0x201)
    assert [x is m for x in fw.on_receive(0, m)] == [True]  # a plant-side fault: the firmware reads it as sent
    plant = FrameFaults(sec, "plant")
    assert len(plant.on_receive(0, msg(0x201))) == 2 and len(plant.on_receive(0, msg(0x181))) == 1


def test_fault_events_name_time_node_id_kind_and_draw():
    sec = parse_faults({"seed": 3, "inject": [
        {"kind": "drop", "id": 0x181, "at_s": [0.002, 0.0025, 0.010]},
        {"kind": "delay", "id": 0x182, "probability": 0.5, "by_s": 0.001},
        {"kind": "stall", "node": "firmware", "at_s": 0.004, "for_s": 0.002},
        {"kind": "sync_loss", "at_s": 0.0035, "for_s": 0.001},
        {"kind": "bus_off", "node": "plant", "at_s": 0.001},
    ]}, "faults")  # fmt: skip
    fw = FrameFaults(sec, "firmware")
    for k in range(12):
        fw.on_receive(k * T, msg(0x181))
    ev = fw.take_events()
    # schedule: the draw is the instant's position in at_s (2 and 2.5 ms both fire at 3 ms: one frame, one event)
    assert [(e["t_ns"], e["cob_id"], e["kind"], e["fault"], e["draw"]) for e in ev] == [
        (2 * T, 0x181, "injected_drop", 0, 0), (3 * T, 0x181, "injected_drop", 0, 1), (10 * T, 0x181, "injected_drop", 0, 2)]
    assert fw.take_events() == []  # taken once
    r = random.Random("3/1")
    hits = [k for k in range(40) if r.random() < 0.5]
    for k in range(40):
        fw.on_receive(k * T, msg(0x182))
    ev = [e for e in fw.take_events() if e["cob_id"] == 0x182]
    assert [e["draw"] for e in ev] == hits and all(e["by_ns"] == T and e["source"] == "firmware" for e in ev)
    # node faults: one event each, at the first instant the node reached at or after its start
    nf = NodeFaultEvents(sec, "firmware")
    assert nf.due(3 * T) == []
    assert [(e["t_ns"], e["kind"], e["fault"], e["for_ns"]) for e in nf.due(4 * T)] == [
        (4 * T, "injected_sync_loss", 3, T), (4 * T, "injected_stall", 2, 2 * T)]
    assert nf.due(100 * T) == []
    (e,) = NodeFaultEvents(sec, "plant").due(T)
    assert (e["source"], e["kind"], e["cob_id"], e["fault"]) == ("plant", "injected_bus_off", 0, 4)


def test_frame_fault_draws_are_seeded_and_independent_per_spec():
    def drops(seed, extra):
        inject = [{"kind": "drop", "id": 0x181, "probability": 0.3}] + extra
        f = FrameFaults(parse_faults({"seed": seed, "inject": inject}, "faults"), "firmware")
        return [not f.on_receive(k, msg(0x181)) for k in range(200)]

    a = drops(5, [])
    assert a == drops(5, []) and a != drops(6, [])
    # a fault on another id draws from its own generator: the 0x181 draws do not change
    assert a == drops(5, [{"kind": "drop", "id": 0x182, "probability": 0.5}])
    assert 30 < sum(a) < 90


@pytest.mark.parametrize("doc, where", [
    ({"inject": [{"kind": "explode"}]}, "faults.inject[0].kind"),
    ({"inject": [{"kind": "drop", "id": 0x181}]}, "faults.inject[0]: give either probability or at_s"),
    ({"inject": [{"kind": "drop", "id": 0x181, "probability": 2}]}, "faults.inject[0].probability"),
    ({"inject": [{"kind": "drop", "id": 0x181, "probability": 0.1, "node": "plant"}]}, "faults.inject[0].node"),
    ({"inject": [{"kind": "stall", "node": "plant", "at_s": 1}]}, "faults.inject[0].for_s"),
    ({"inject": [{"kind": "sync_loss", "at_s": 1}]}, "faults.inject[0].for_s"),
    ({"inject": [{"kind": "kill", "at_s": 1}, {"kind": "kill", "at_s": 2}]}, "faults.inject: kill of the firmware given twice"),
    ({"inject": {"kind": "kill"}}, "faults.inject: expected a list"),
    ({"watchdogs": {"heartbeat_ms": 100, "heartbeat_timeout_ms": 50}}, "faults.watchdogs.heartbeat_timeout_ms"),
])  # fmt: skip
def test_bad_faults_are_one_line_config_errors(doc, where):
    with pytest.raises(ConfigError) as e:
        parse_faults(doc, "faults")
    assert str(e.value).startswith(where) and "\n" not in str(e.value)


def test_unknown_watchdog_key_names_the_file():
    with pytest.raises(ConfigError, match=r"faults\.watchdogs\.bogus"):
        config.load("ch5_fig5_4").with_overrides({"faults.watchdogs.bogus": 1})


def test_duplicated_rpdos_at_the_plant_are_counted_and_harmless(tmp_path):
    """Every RPDO1_1 arrives twice at the plant: the drive takes the copy (the last frame wins, and it
    carries the same value), so the run equals `hil simulate` of the same config bit for bit, and each
    one is counted."""
    from hil.simulate import simulate

    cfg = example("lossy_feedback", duration_s=0.1, **{"bus.channel": "f4",
                  "faults.inject": [{"kind": "duplicate", "id": 0x201, "probability": 1.0, "to": "plant"}]})  # fmt: skip
    s = launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    sim, _ = simulate(cfg.with_overrides({"faults.inject": None}), None)  # hil simulate has no frames to inject into
    assert s["torque_sequence_sha256"] == sim["torque_sequence_sha256"]
    plant = s["bus"]["ignored_frames"]["plant"]
    assert plant["injected_duplicate_0x201"] == plant["duplicate_pdo"] == cfg.ticks


def test_firmware_counts_encoder_jumps_and_second_answers(tmp_path):
    """Plausibility at the master: a position step beyond what dtheta_max allows in the elapsed periods, and a
    second TPDO of one id in one SYNC period, are counted as bus anomalies (CAN has no sender address)."""
    from firmware_testlib import firmware_and_plant_bus

    cfg = config.load("ch5_fig5_4")
    with firmware_and_plant_bus(cfg, tmp_path, "lockstep") as (node, plant_bus, lay):
        cpr = cfg.drives.counts_per_rev[0]
        allowed = 4.0 * cfg.arm.limits.dtheta_max[0] * 1e-3 * cpr / (2 * math.pi)  # counts per 1 ms period
        for k, pos in enumerate([0, int(0.9 * allowed), int(0.9 * allowed) + int(1.2 * allowed) + 3]):
            node.t_bus = k * T
            node._owe()
            for m in lay.encode_feedback([pos, 0], [0, 0]):
                plant_bus.send(m)
            assert node._collect(None, 5.0) is True
        assert node.anomalies.counts() == {"encoder_jump": 1}
        node.t_bus = 10 * T  # 7 periods later a step of 5 periods' worth is plausible
        node._owe()
        for m in lay.encode_feedback([int(0.9 * allowed) + int(1.2 * allowed) + 3 + int(5 * allowed), 0], [0, 0]):
            plant_bus.send(m)
        plant_bus.send(lay.encode_feedback([0, 0], [0, 0])[0])  # a second answer with TPDO1_1's id
        assert node._collect(None, 5.0) is True
        node.t_bus = 11 * T
        node._owe()
        for m in lay.encode_feedback([int(0.9 * allowed) + int(1.2 * allowed) + 3 + int(5 * allowed), 0], [0, 0]):
            plant_bus.send(m)
        assert node._collect(None, 5.0) is True
        # the spoof came first in this period and was taken (CAN cannot tell who sent it): the jump it makes
        # is flagged, and the drive's real answer, now a second one with that id, is counted and dropped
        assert node.fb.pos[0] == 0
        assert node.anomalies.counts() == {"encoder_jump": 2, "duplicate_pdo": 1}


def test_missing_drive_heartbeat_stops_the_firmware_at_the_exact_bus_time(tmp_path):
    cfg = example("lossy_feedback", duration_s=0.3, **{"bus.channel": "f5",
                  "faults.watchdogs.heartbeat_ms": 50, "faults.watchdogs.heartbeat_timeout_ms": 150,
                  "faults.inject": [{"kind": "drop", "id": 0x702, "probability": 1.0}]})  # fmt: skip
    with pytest.raises(launcher.ChildFailed) as e:
        launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    # drive 2's heartbeats never reach the firmware; its last sign of life was the bring-up (t = 0)
    assert "drive 2: no heartbeat for more than 150 ms (last at t = 0.000000 s, now 0.151000 s)" in str(e.value)


def test_plant_bus_off_ends_the_lockstep_run_with_the_missing_tpdos(tmp_path):
    cfg = example("lossy_feedback", duration_s=0.3, **{"bus.channel": "f6", "run.lockstep_timeout_s": 2.0,
                  "faults.inject": [{"kind": "bus_off", "node": "plant", "at_s": 0.05}]})  # fmt: skip
    with pytest.raises(launcher.ChildFailed) as e:
        launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    assert "no complete TPDO set from the drives within 2 s (missing TPDO1_1, TPDO1_2)" in str(e.value)


@pytest.mark.realtime
def test_lossy_feedback_in_real_time_completes(tmp_path):
    cfg = example("lossy_feedback", duration_s=1.0, **{"bus.channel": "f7"})
    s = launcher.run(cfg, "realtime", "local", tmp_path / "out")
    assert not s["run"]["interrupted"] and s["run"]["ticks_executed"] > 0
    got = s["bus"]["ignored_frames"]["firmware"]
    assert got.get("injected_drop_0x182", 0) > 0
    # each lost TPDO costs its tick's sample (feedback timeouts of a loaded machine may add to it)
    assert s["timing"]["lower"]["missed_feedback"] >= got["injected_drop_0x182"]


def test_stalled_firmware_skips_exactly_its_ticks_and_the_run_completes(tmp_path):
    cfg = example("lossy_feedback", duration_s=0.2, **{"bus.channel": "f8",
                  "faults.inject": [{"kind": "stall", "node": "firmware", "at_s": 0.1, "for_s": 0.02}]})  # fmt: skip
    s = launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    assert s["bus"]["ignored_frames"]["firmware"] == {"stall_ticks_skipped": 20}
    assert s["run"]["ticks_executed"] == cfg.ticks - 20 and s["bus"]["frames_per_id"]["0x080"] == cfg.ticks - 20
    # 20 ms without SYNC is below the default SYNC watchdog (250 periods): the drives held the torque
    assert s["bus"]["frames_per_id"].get("0x081", 0) == 0


def test_killed_plant_is_reported_by_the_launcher(tmp_path):
    cfg = example("lossy_feedback", duration_s=0.2, **{"bus.channel": "f9",
                  "faults.inject": [{"kind": "kill", "node": "plant", "at_s": 0.05}]})  # fmt: skip
    with pytest.raises(launcher.ChildFailed, match=r"the plant process (died|failed) \(killed by SIGKILL\)"):
        launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    # the plant sent its kill event to the recorder before it died (the trace has it, no log does)
    (t, e), = injected_events(tmp_path / "out")
    assert (e["source"], e["kind"]) == ("plant", "injected_kill") and 50 * T <= t <= 51 * T


def test_delayed_tpdos_miss_their_tick_and_are_discarded_as_stale(tmp_path):
    cfg = example("lossy_feedback", duration_s=0.3, **{"bus.channel": "f10",
                  "faults.inject": [{"kind": "delay", "id": 0x181, "probability": 0.05, "by_s": 0.0015}]})  # fmt: skip
    s = launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    r = random.Random("7/0")  # faults.seed 7, the first (only) fault
    delayed = sum(r.random() < 0.05 for _ in range(cfg.ticks))
    fw = s["bus"]["ignored_frames"]["firmware"]
    assert fw["injected_delay_0x181"] == delayed > 0 and "duplicate_pdo" not in fw
    lo = s["timing"]["lower"]
    assert lo["missed_feedback"] == delayed  # each delayed TPDO missed its own tick ...
    # ... and came 1.5 ms later, two ticks on (released at the first frame at/after its due time): stale
    assert delayed - 2 <= lo["stale_feedback_discarded"] <= delayed


def test_delayed_frame_is_released_before_the_first_frame_at_its_due_time():
    sec = parse_faults({"inject": [{"kind": "delay", "id": 0x181, "at_s": [0.001], "by_s": 0.0025}]}, "faults")
    f = FrameFaults(sec, "firmware")
    a, b, c, d = msg(0x181, b"a"), msg(0x182, b"b"), msg(0x182, b"c"), msg(0x182, b"d")
    assert [x.data for x in f.on_receive(1 * T, a)] == []  # held until 3.5 ms
    assert [x.data for x in f.on_receive(3 * T, b)] == [b"b"] and f.late == 0
    assert [x.data for x in f.on_receive(3 * T + T // 2, c)] == [b"a", b"c"] and f.late == 1
    assert [x.data for x in f.on_receive(4 * T, d)] == [b"d"] and f.counts == {("delay", 0x181): 1}


def test_simulate_refuses_injected_faults_with_one_line(capsys):
    from hil.cli import main

    assert main(["simulate", "examples/faults/lossy_feedback.yaml", "--out", "/nonexistent/never"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "faults.inject" in err and "hil run --mode lockstep" in err


# --- the rows "SIGSTOP the firmware / the plant for 0.5 s", in lockstep (the `stall` injection) ----


def test_firmware_stalled_half_a_second_faults_the_drives_and_fails_the_run(tmp_path):
    cfg = example("lossy_feedback", duration_s=0.7, **{"bus.channel": "f11",
                  "faults.inject": [{"kind": "stall", "node": "firmware", "at_s": 0.1, "for_s": 0.5}]})  # fmt: skip
    with pytest.raises(launcher.ChildFailed) as e:
        launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    # the drives' SYNC watchdog (250 periods by default) fired during the stall; the firmware reads their
    # EMCY at its first tick after it (t = 0.6 s) and stops: exit status 1, never a run that ends ok
    msg = str(e.value)
    assert "\n" not in msg and "drive 1: EMCY 0x8100 (SYNC watchdog) at t = 0.600000 s" in msg and "NMT stop" in msg
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert "EMCY 0x8100" in summary["run"]["failure"] and summary["verdict"] != "ok"
    # quick stop: torque zero from the first TIME frame after 250 periods without SYNC (last SYNC: 99 ms)
    t_zero, _u = zero_torque_instant(tmp_path / "out")
    assert t_zero == 99 * T + 250 * T + T // 4
    events = injected_events(tmp_path / "out")
    assert [(t, e["source"], e["kind"], e["for_ns"]) for t, e in events] == [(100 * T, "firmware", "injected_stall", 500 * T)]
    emcys = [(t, e) for t, e in read_trace(tmp_path / "out" / "trace.mcap").topic(sc.EVENT) if e.get("kind") == "drive_emcy"]
    # every drive's fault reaction is on record: EMCY 0x8100, statusword FAULT (0x6041 bits 0-6: 0x08)
    assert {e["node"] for _t, e in emcys} == {1, 2}
    assert all(e["error_code"] == 0x8100 and e["statusword"] & 0x4F == 0x08 and t == t_zero for t, e in emcys)


def test_plant_stalled_half_a_second_stops_the_lockstep_run_naming_the_missing_tpdos(tmp_path):
    cfg = example("lossy_feedback", duration_s=0.3, **{"bus.channel": "f12", "run.lockstep_timeout_s": 1.0,
                  "faults.inject": [{"kind": "stall", "node": "plant", "at_s": 0.05, "for_s": 0.5}]})  # fmt: skip
    with pytest.raises(launcher.ChildFailed) as e:
        launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    # the drives answer nothing from 50 ms on: the firmware's TPDO timeout (lockstep: run.lockstep_timeout_s)
    # stops it, naming the missing TPDOs; NMT stop, exit status 1
    assert "the firmware process failed (exit status 1: lockstep: no complete TPDO set from the drives within 1 s " \
           "(missing TPDO1_1, TPDO1_2): drives 1, 2 did not answer the SYNC at t = 0.050000 s" in str(e.value)
    assert "NMT stop" in str(e.value)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["run"]["ticks_executed"] == 51 and summary["verdict"] != "ok"
    # the stalled plant read the SYNC at 50 ms and the NMT stop without acting on them
    assert summary["bus"]["ignored_frames"]["plant"] == {"stall_frames_ignored": 2}
    (t, ev), = injected_events(tmp_path / "out")
    assert (t, ev["source"], ev["kind"], ev["for_ns"]) == (50 * T, "plant", "injected_stall", 500 * T)


# --- real time (smoke: no timing thresholds): a killed firmware, SIGSTOPped nodes -------------------------

def _trace_events(out: Path, kind: str) -> list[tuple[int, dict]]:
    return [(t, e) for t, e in read_trace(out / "trace.mcap").topic(sc.EVENT) if e.get("kind") == kind]


def _assert_drives_quick_stopped(out: Path, stderr: str) -> None:
    """Every drive stopped its torque (the plant's log ends with zero on every joint), sent a fault EMCY,
    and its statusword showed FAULT (the trace's drive_emcy events)."""
    P = results.load(out / "plant.log.npz", results.PlantLog)
    assert np.all(P.u[-1] == 0.0) and np.any(P.u != 0.0), stderr
    emcys = _trace_events(out, "drive_emcy")
    faulted = {e["node"] for _t, e in emcys if e["error_code"] in (0x8100, 0x8130, 0x8250) and e["statusword"] & 0x4F == 0x08}
    assert faulted == {1, 2}, (emcys, stderr)
    assert "drives 1, 2 sent EMCY" in stderr


@pytest.mark.realtime
def test_realtime_injected_kill_lets_the_drives_quick_stop_smoke(tmp_path):
    # real-time watchdogs a loaded VM survives (the example's 1 ms RPDO timeout trips on every real-time run;
    # a smoke test must not depend on the VM's stalls: 200 periods)
    cfg = example("firmware_dies", duration_s=0.8, **{"faults.watchdogs.rpdo_timeout_ms": 0,
                  "faults.watchdogs.sync_watchdog_periods": 200,
                  "faults.inject": [{"kind": "kill", "node": "firmware", "at_s": 0.3}]})  # fmt: skip
    rc, stderr, out = run_realtime_and(cfg, tmp_path)
    assert rc == 1 and "the firmware process failed (killed by SIGKILL)" in stderr, stderr
    assert "the plant ran on 0.65 s for the drives' fault reaction" in stderr  # 2 x 200 periods + 0.25 s
    _assert_drives_quick_stopped(out, stderr)
    (t, e), = [(t, e) for t, e in _trace_events(out, "injected_kill")]  # sent before the process killed itself
    assert e["source"] == "firmware" and t > 0


@pytest.mark.realtime
def test_realtime_sigkill_of_the_firmware_process_lets_the_drives_quick_stop_smoke(tmp_path):
    cfg = example("firmware_dies", duration_s=2.0, **{"faults.watchdogs.rpdo_timeout_ms": 0,
                  "faults.watchdogs.sync_watchdog_periods": 200, "faults.inject": []})  # fmt: skip
    rc, stderr, out = run_realtime_and(cfg, tmp_path, "firmware", signal.SIGKILL, at_ns=300 * T)
    assert rc == 1 and "the firmware process failed (killed by SIGKILL)" in stderr, stderr
    _assert_drives_quick_stopped(out, stderr)


@pytest.mark.realtime
def test_realtime_sigstop_of_the_firmware_faults_the_drives_and_fails_the_run_smoke(tmp_path):
    # the issue's row: 0.5 s of SIGSTOP gave a broken bound and exit status 0. Now the drives' SYNC watchdog
    # (default 250 periods) faults them during the stop; the firmware reads their EMCY when it runs again
    cfg = example("lossy_feedback", duration_s=1.5, **{"faults.inject": []})
    rc, stderr, out = run_realtime_and(cfg, tmp_path, "firmware", signal.SIGSTOP, at_ns=300 * T, stop_for_s=0.5)
    assert rc == 1 and "EMCY 0x81" in stderr and "the firmware stopped commanding and sent NMT stop" in stderr, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert "EMCY 0x81" in summary["run"]["failure"] and summary["verdict"] != "ok"


@pytest.mark.realtime
def test_realtime_sigstop_of_the_plant_never_ends_ok_smoke(tmp_path):
    # the other row: the plant stopped 0.5 s (the drives with it). The firmware gets no TPDOs (feedback
    # timeouts, no commands from stale samples) and the drives' heartbeats stop (1 s consumer time by default)
    cfg = example("lossy_feedback", duration_s=1.5, **{"faults.inject": []})
    rc, stderr, out = run_realtime_and(cfg, tmp_path, "plant", signal.SIGSTOP, at_ns=300 * T, stop_for_s=0.5)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["verdict"] != "ok", stderr
    if summary.get("bound_holds") is False:
        assert summary["verdict"] == "bound_violated"
    if rc == 0:  # the run completed: the summary says why it is not ok (the lost feedback of the stop)
        assert summary["timing"]["lower"]["missed_feedback"] >= 100
        assert "feedback timeouts" in summary["verdict_reason"], summary["verdict_reason"]
    else:  # or a watchdog stopped it: one line saying why, in the summary too
        assert summary["run"].get("failure"), stderr


@pytest.mark.parametrize("overrides, wait", [
    ({}, 0.75),  # defaults: SYNC watchdog 250 periods first (0.25 s; heartbeat 1 s): 2 x 0.25 + 0.25
    ({"faults.watchdogs.rpdo_timeout_ms": 1}, 0.252),  # the RPDO timeout fires first
    ({"faults.watchdogs.sync_watchdog_periods": 0, "faults.watchdogs.heartbeat_timeout_ms": 0}, 0.0),  # all off
    ({"faults.watchdogs.sync_watchdog_periods": 0, "faults.watchdogs.heartbeat_ms": 1000,
      "faults.watchdogs.heartbeat_timeout_ms": 60000}, launcher.QUICK_STOP_CAP_S),  # capped
    ({"bus.layout": "packed"}, 0.75),  # the multi-axis drive of the packed layout reacts the same way
])  # fmt: skip
def test_quick_stop_wait_follows_the_first_watchdog_to_fire(overrides, wait):
    cfg = config.load("ch5_fig5_4").with_overrides(overrides)
    assert launcher.quick_stop_wait_s(cfg) == pytest.approx(wait)


def test_quick_stop_wait_is_zero_without_emulated_drives(monkeypatch):
    # a layout no drive emulation carries (hil.drive.can_emulate false): nothing reacts, nothing to wait for
    cfg = config.load("ch5_fig5_4").with_overrides({"bus.layout": "packed"})
    monkeypatch.setattr(launcher.common, "has_drives", lambda c: False)
    assert launcher.quick_stop_wait_s(cfg) == 0.0


def test_in_process_virtual_run_records_the_injected_faults_too(tmp_path):
    # python-can `virtual`: the nodes are threads with no live side channel; their fault events are sent at the end
    cfg = example("lossy_feedback", duration_s=0.2, **{"bus.channel": "f13"})
    s = launcher.run(cfg, "lockstep", "virtual", tmp_path / "out")
    got = s["bus"]["ignored_frames"]["firmware"]
    events = injected_events(tmp_path / "out")
    assert len(events) == sum(got.values()) > 0
    r = random.Random("7/1")
    assert [e["draw"] for _t, e in events if e["cob_id"] == 0x182] == [k for k in range(cfg.ticks) if r.random() < 0.1]
