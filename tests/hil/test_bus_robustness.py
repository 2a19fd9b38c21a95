"""Issue 8, run level: foreign, malformed and duplicated frames dealt to running `hil run`s on a shared
local-bus channel, concurrent runs, a listener that never reads.

Each case: a hub the test starts (`hil bus CH` in a subprocess), an injector (a python-can node of this
process) that reacts to a chosen SYNC, and `launcher.run(..., channel_given=True)` on that channel.
Lockstep cases are deterministic in what they assert: every assertion holds in every interleaving of
the injected frame with the run's own (the hub's total order decides only where it lands); where the
injected frame cannot change the control (ignored in any order) the torque sequence must be
bit-identical to `hil simulate`'s. Real-time cases are smoke tests (no timing thresholds).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import can
import numpy as np
import pytest
import yaml

from hil import config, results
from hil.errors import HilError
from hil.recording import read_trace
from hil.recording import schemas as sc
from hil.runtime import launcher
from hil.simulate import simulate
from hil.transports.localbus import HubProcess, LocalBus

EXAMPLES = Path(__file__).resolve().parents[2] / "hil" / "examples"
REPO = Path(__file__).resolve().parents[2]
AT_SYNC = 100  # the injector acts on this SYNC (of 300)
SYNC_ID, TPDO1, TPDO2, RPDO1, RPDO2, NMT_ID = 0x080, 0x181, 0x182, 0x201, 0x202, 0x000


@pytest.fixture(autouse=True)
def _private_bus_dir(bus_dir):
    return bus_dir


_channels = iter(range(1000))


@pytest.fixture
def channel():
    """A shared channel with a hub of its own (as `hil bus CH`), stopped after the test."""
    name = f"rob{next(_channels)}"
    hub = HubProcess(name)
    hub.start()
    try:
        yield name
    finally:
        hub.stop()


def cfg_of(tmp_path: Path, channel: str | None, duration: float = 0.3, name: str = "ch5_fig5_4", **run) -> config.RunConfig:
    doc = yaml.safe_load((EXAMPLES / f"{name}.yaml").read_text())
    doc["duration_s"] = duration
    doc["bus"] = {"transport": "local", **({"channel": channel} if channel else {})}
    doc["run"] = {"lockstep_timeout_s": 5.0, **run}
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc))
    return config.load(p)


class Injector(threading.Thread):
    """A node on the channel: counts SYNCs; on SYNC number `at_sync` (1-based) sends `frames`, or, with
    `copy_of`, waits for the next frame of that id and sends it again (a true duplicate)."""

    def __init__(self, channel: str, frames=(), copy_of: int | None = None, at_sync: int = AT_SYNC) -> None:
        super().__init__(daemon=True, name="injector")
        self.bus = LocalBus(channel)
        self.frames, self.copy_of, self.at_sync = list(frames), copy_of, at_sync
        self.stop_flag = False
        self.sent: list[can.Message] = []
        self.syncs = 0

    def run(self) -> None:
        armed = False
        while not self.stop_flag:
            msg = self.bus.recv(0.1)
            if msg is None:
                continue
            if msg.arbitration_id == SYNC_ID and not msg.is_extended_id:
                self.syncs += 1
                if self.syncs == self.at_sync:
                    for f in self.frames:
                        self.bus.send(f)
                        self.sent.append(f)
                    armed = self.copy_of is not None
            elif armed and msg.arbitration_id == self.copy_of and not msg.is_extended_id:
                dup = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=False)
                self.bus.send(dup)
                self.sent.append(dup)
                armed = False

    def __enter__(self) -> Injector:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop_flag = True
        self.join(timeout=5)
        self.bus.shutdown()


def frame(cid: int, data: bytes, ext: bool = False) -> can.Message:
    return can.Message(arbitration_id=cid, data=data, is_extended_id=ext)


def run_with(tmp_path: Path, channel: str, *frames, copy_of: int | None = None, mode: str = "lockstep",
             cfg: config.RunConfig | None = None) -> tuple[dict, Injector]:  # fmt: skip
    cfg = cfg or cfg_of(tmp_path, channel)
    with Injector(channel, frames, copy_of) as inj:
        s = launcher.run(cfg, mode, "local", tmp_path / "out", channel_given=True)
    assert inj.sent, "the injector never acted (fewer SYNCs than AT_SYNC?)"
    return s, inj


def ignored(s: dict, node: str) -> dict[str, int]:
    return s["bus"]["ignored_frames"][node]


def sim_digest(cfg: config.RunConfig) -> str:
    return simulate(cfg, None)[0]["torque_sequence_sha256"]


def events_of(out: Path) -> list[dict]:
    return [p for _t, p in read_trace(out / "trace.mcap").topic(sc.EVENT)]


# --- malformed and foreign frames: ignored, counted, reported, never a crash ----------------------------------


def test_wrong_length_tpdo_is_ignored_counted_and_changes_nothing(tmp_path, channel):
    cfg = cfg_of(tmp_path, channel)
    s, _ = run_with(tmp_path, channel, frame(TPDO1, b"\x01\x02\x03"), cfg=cfg)
    assert s["torque_sequence_sha256"] == sim_digest(cfg)  # ignored in whatever order it arrived
    assert ignored(s, "firmware") == {"wrong_length": 1}
    assert ignored(s, "plant") == {"unknown_id": 1}  # the plant does not take TPDOs
    assert s["bus"]["frames_per_id"]["0x181"] == 301
    assert s["verdict"] == "timing_degraded" and "frames ignored: firmware 1, plant 1" in s["verdict_reason"]
    ev = [e for e in events_of(tmp_path / "out") if e.get("kind") == "wrong_length"]
    assert len(ev) == 1 and ev[0]["source"] == "firmware" and ev[0]["cob_id"] == TPDO1


def test_wrong_length_rpdo_is_ignored_counted_and_changes_nothing(tmp_path, channel):
    cfg = cfg_of(tmp_path, channel)
    s, _ = run_with(tmp_path, channel, frame(RPDO1, b"\x07"), cfg=cfg)
    assert s["torque_sequence_sha256"] == sim_digest(cfg)
    assert ignored(s, "plant") == {"wrong_length": 1}
    # the firmware sees the stray RPDO, and the drive's EMCY 0x8210 (PDO not processed: length error)
    assert ignored(s, "firmware") == {"unknown_id": 1, "emcy_0x8210": 1}
    assert s["verdict"] == "timing_degraded"


def test_duplicated_tpdo_in_one_period_is_counted_once(tmp_path, channel):
    # where the copy lands decides which of two equal-looking frames is the duplicate (CAN has no sender
    # address and TPDOs no SYNC counter): in every order exactly one is counted and the run goes on
    s, inj = run_with(tmp_path, channel, copy_of=TPDO1)
    assert len(inj.sent) == 1
    assert ignored(s, "firmware") == {"duplicate_pdo": 1}
    assert s["samples"] == 300 and s["run"]["ticks_executed"] == 300
    assert s["verdict"] != "ok"


def test_duplicated_rpdo_in_one_period_is_counted_once(tmp_path, channel):
    s, inj = run_with(tmp_path, channel, copy_of=RPDO1)
    assert len(inj.sent) == 1
    plant = ignored(s, "plant")
    # before the set is complete: a duplicate; after it: the start of a set the next SYNC drops
    assert plant.get("duplicate_pdo", 0) + plant.get("incomplete_command", 0) == 1, plant
    assert set(plant) <= {"duplicate_pdo", "incomplete_command"}
    assert s["samples"] == 300 and s["verdict"] != "ok"


def test_extended_id_0x181_is_its_own_row_in_frames_per_id(tmp_path, channel):
    cfg = cfg_of(tmp_path, channel)
    s, _ = run_with(tmp_path, channel, frame(TPDO1, bytes(8), ext=True), cfg=cfg)
    per_id = s["bus"]["frames_per_id"]
    assert per_id["0x181"] == 300 and per_id["0x00000181x"] == 1
    assert s["torque_sequence_sha256"] == sim_digest(cfg)
    assert ignored(s, "firmware") == {"extended_id": 1} and ignored(s, "plant") == {"extended_id": 1}


def test_foreign_frames_are_reported_in_the_summary_and_as_trace_events(tmp_path, channel):
    cfg = cfg_of(tmp_path, channel)
    s, _ = run_with(tmp_path, channel, frame(0x321, b"\xaa"), frame(0x5FF, b""), cfg=cfg)
    assert s["torque_sequence_sha256"] == sim_digest(cfg)
    assert ignored(s, "firmware") == {"unknown_id": 2} and ignored(s, "plant") == {"unknown_id": 2}
    assert s["verdict"] == "timing_degraded" and "frames ignored" in s["verdict_reason"]
    on_disk = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert on_disk["bus"]["ignored_frames"] == s["bus"]["ignored_frames"]
    timed = [(t, e) for t, e in read_trace(tmp_path / "out" / "trace.mcap").topic(sc.EVENT) if e.get("kind") == "unknown_id"]
    assert sorted((e["source"], e["cob_id"]) for _t, e in timed) == [("firmware", 0x321), ("firmware", 0x5FF),
                                                                     ("plant", 0x321), ("plant", 0x5FF)]  # fmt: skip
    # logged at the schedule time of the tick they arrived in: not before SYNC 100 (t = 99 ms) was sent, within
    # the run, and the time the text gives
    for t, e in timed:
        assert 99_000_000 <= t < 300_000_000 and f"at t = {t * 1e-9:.6f} s" in e["text"], (t, e)


def test_foreign_nmt_stop_fails_the_run_with_one_line(tmp_path, channel):
    # obeyed (CAN has no sender address: a drive cannot tell who sent it), but never a silent success:
    # the plant records it, its heartbeat goes to stopped, the firmware ends the run naming it
    cfg = cfg_of(tmp_path, channel)
    with pytest.raises(HilError) as e:
        run_with(tmp_path, channel, frame(NMT_ID, bytes([0x02, 0x00])), cfg=cfg)
    msg = str(e.value)
    assert "\n" not in msg and "reported NMT state stopped" in msg and "firmware" in msg, msg
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["run"]["failure"].startswith("the firmware process failed")
    assert ignored(s, "plant")["nmt_stop_early"] == 1
    assert ignored(s, "firmware").get("foreign_nmt", 0) + ignored(s, "firmware")["drive_stopped"] >= 1
    assert s["verdict"] != "ok"
    texts = [ev["text"] for ev in events_of(tmp_path / "out")]
    assert any("NMT stop before the run's last sample" in t for t in texts), texts


def test_realtime_foreign_nmt_stop_fails_the_run_smoke(tmp_path, channel):
    # real time used to go on with missed feedback to the end and exit 0
    cfg = cfg_of(tmp_path, channel, duration=1.0)
    with pytest.raises(HilError, match="reported NMT state stopped"):
        run_with(tmp_path, channel, frame(NMT_ID, bytes([0x02, 0x00])), mode="realtime", cfg=cfg)


def test_nmt_stop_for_another_node_is_not_obeyed(tmp_path, channel):
    cfg = cfg_of(tmp_path, channel)
    s, _ = run_with(tmp_path, channel, frame(NMT_ID, bytes([0x02, 0x7F])), cfg=cfg)  # node 127: not ours
    assert s["torque_sequence_sha256"] == sim_digest(cfg)
    assert s["samples"] == 300 and "nmt_stop_early" not in ignored(s, "plant")


def test_realtime_wrong_length_frames_smoke(tmp_path, channel):
    # 1 s: the injector (a thread of this process, reading every frame) acts on SYNC 100 and its frames must
    # reach both nodes before they stop; at 0.3 s a loaded machine made it too late in 2 of 3 runs
    cfg = cfg_of(tmp_path, channel, duration=1.0)
    s, _ = run_with(tmp_path, channel, frame(TPDO1, b"\x01"), frame(RPDO1, b"\x02"), mode="realtime", cfg=cfg)
    assert s["run"]["mode"] == "realtime" and s["run"]["ticks_executed"] > 0
    assert ignored(s, "firmware").get("wrong_length") == 1 and ignored(s, "plant").get("wrong_length") == 1


# --- runs side by side ----------------------------------------------------------------------------------------


def test_two_concurrent_runs_on_private_channels_both_succeed(tmp_path):
    cfgp = tmp_path / "short.yaml"
    doc = yaml.safe_load((EXAMPLES / "ch5_fig5_4.yaml").read_text())
    doc["duration_s"] = 0.3
    cfgp.write_text(yaml.safe_dump(doc))
    procs = [subprocess.Popen([sys.executable, "-m", "hil", "run", str(cfgp), "--transport", "local", "--json",
                               "--out", str(tmp_path / f"out{i}")], cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]  # fmt: skip
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (_out, err) in zip(procs, outs):
        assert p.returncode == 0, err
    a, b = (json.loads(out) for out, _ in outs)
    assert a["run"]["channel"] != b["run"]["channel"]
    assert a["torque_sequence_sha256"] == b["torque_sequence_sha256"]
    assert a["verdict"] == b["verdict"] == "ok"


def test_joining_a_channel_in_use_is_refused_with_one_line(tmp_path, channel):
    # another run's SYNCs on the channel (here: an injector posing as one)
    stop = threading.Event()
    bus = LocalBus(channel)

    def syncs():
        while not stop.is_set():
            bus.send(frame(SYNC_ID, b""))
            stop.wait(0.01)

    t = threading.Thread(target=syncs, daemon=True)
    t.start()
    try:
        with pytest.raises(HilError, match=rf"channel '{channel}' is in use by another run \(frame 0x080"):
            launcher.run(cfg_of(tmp_path, channel), "lockstep", "local", tmp_path / "out", channel_given=True)
    finally:
        stop.set()
        t.join(timeout=5)
        bus.shutdown()


def test_a_listener_that_never_reads_changes_nothing_but_its_own_drops(tmp_path, channel):
    from hil.transports.localbus import channel_nodes

    cfg = cfg_of(tmp_path, channel, duration=3.0, lockstep_timeout_s=3.0)
    sim = simulate(cfg, None)[0]
    deaf = LocalBus(channel, rx_queue=100, name="deaf listener")  # opened, never read: as a paused can.logger
    try:
        s = launcher.run(cfg, "lockstep", "local", tmp_path / "out", channel_given=True)
        mine = [n for n in channel_nodes(channel) if n.name == "deaf listener"]
    finally:
        deaf.shutdown()
    assert len(mine) == 1 and mine[0].dropped > 0  # it lost its own frames, counted by the hub
    assert not any(s["bus"]["dropped_frames"].values())  # nobody of the run lost any
    for key in ("torque_sequence_sha256", "max_error_norm", "samples", "chattering"):
        assert s[key] == sim[key], key
    assert s["bus"]["ignored_frames"] == {"plant": {}, "firmware": {}}
    assert s["verdict"] == "ok"


# --- the logs carry the events across the process boundary ----------------------------------------------------


def test_anomaly_events_survive_the_npz_round_trip(tmp_path):
    from hil.runtime.common import MAX_ANOMALY_EVENTS, Anomalies

    a = Anomalies()
    for i in range(MAX_ANOMALY_EVENTS + 5):
        a.add("wrong_length" if i % 2 else "unknown_id", 0x181 + (i % 3), 1000 * i)
    P = results.PlantLog(t_ns=np.zeros(1, np.int64), q=np.zeros((1, 2)), dq=np.zeros((1, 2)), u=np.zeros((1, 2)),
                         anomalies=a.counts(), **a.arrays())  # fmt: skip
    results.save(tmp_path / "p.npz", P)
    with np.load(tmp_path / "p.npz", allow_pickle=False) as z:  # no object arrays in the file
        assert all(z[k].dtype.kind != "O" for k in z.files)
    Q = results.load(tmp_path / "p.npz", results.PlantLog)
    assert Q.anomalies == {"unknown_id": 103, "wrong_length": 102}
    assert Q.event_t_ns.tolist() == [1000 * i for i in range(MAX_ANOMALY_EVENTS)]
    assert Q.event_kind.tolist()[:3] == ["unknown_id", "wrong_length", "unknown_id"]
    assert Q.event_cob_id.tolist()[:4] == [0x181, 0x182, 0x183, 0x181]
    F = results.FirmwareLog(k=np.zeros(0, np.int64), t_ns=np.zeros(0, np.int64), pos=np.zeros((0, 2), np.int64),
                            vel=np.zeros((0, 2), np.int64), cmd=np.zeros((0, 2), np.int64), telemetry={})  # fmt: skip
    ev = results.anomaly_events(Q, F)
    assert len(ev) == MAX_ANOMALY_EVENTS + 1  # the kept ones, and one saying how many more there were
    assert ev[-1]["text"] == ("plant: 205 frames ignored (unknown_id 103, wrong_length 102); only the first 200 "
                              "are events")  # fmt: skip
    assert [e["t_ns"] for e in ev] == sorted(e["t_ns"] for e in ev)
