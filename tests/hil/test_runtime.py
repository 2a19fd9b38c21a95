"""Two-process runs: lockstep over a bus must reproduce `hil simulate` bit for bit; a short real-time
run must complete and record its timing statistics (no timing thresholds: shared, noisy machines)."""

from __future__ import annotations

import copy
import os
from pathlib import Path

import pytest
import yaml

from hil import config
from hil.runtime import launcher
from hil.simulate import simulate
from hil.transports.socketcan import vcan_available

EXAMPLES = Path(__file__).resolve().parents[2] / "hil" / "examples"


@pytest.fixture(autouse=True)
def _private_bus_dir(bus_dir):
    # hubs of these tests live in the session's own socket directory (tests/conftest.py)
    return bus_dir


def short_config(tmp_path: Path, name: str, duration: float, **changes) -> config.RunConfig:
    doc = yaml.safe_load((EXAMPLES / f"{name}.yaml").read_text())
    doc = copy.deepcopy(doc)
    doc["duration_s"] = duration
    for key, value in changes.items():
        section, field = key.split("__")
        doc.setdefault(section, {})[field] = value
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc))
    return config.load(p)


def lockstep_equals_simulate(cfg: config.RunConfig, transport: str, out: Path) -> dict:
    sim, _ = simulate(cfg, None)
    run = launcher.run(cfg, "lockstep", transport, out)
    assert run["samples"] == sim["samples"]
    assert run["torque_sequence_sha256"] == sim["torque_sequence_sha256"]
    assert run["max_error_norm"] == sim["max_error_norm"]
    assert run["chattering"] == sim["chattering"]
    return run


def test_lockstep_local_bus_reproduces_simulate_ch5(tmp_path):
    cfg = short_config(tmp_path, "ch5_fig5_4", 0.3, bus__channel="t5")
    run = lockstep_equals_simulate(cfg, "local", tmp_path / "out")
    frames = run["bus"]["frames_per_id"]
    # exactly what the run sends: TIME twice and SYNC once per tick, one TPDO and one RPDO per joint
    assert frames["0x080"] == 300 and frames["0x100"] == 600
    assert frames["0x181"] == frames["0x182"] == frames["0x201"] == frames["0x202"] == 300
    assert (tmp_path / "out" / "summary.json").exists()


def test_lockstep_local_bus_reproduces_simulate_ch6_fd_delay_next_sync(tmp_path):
    cfg = short_config(tmp_path, "ch6_case_ii", 0.1, bus__channel="t6", bus__actuation="next_sync",
                       firmware__computation_delay_s=1.5e-4)  # fmt: skip
    lockstep_equals_simulate(cfg, "local", tmp_path / "out")


def test_lockstep_on_receipt_with_delay(tmp_path):
    cfg = short_config(tmp_path, "ch6_case_i", 0.2, bus__channel="t7", firmware__computation_delay_s=1.0e-3)
    lockstep_equals_simulate(cfg, "local", tmp_path / "out")


def test_lockstep_python_can_virtual_in_one_process_reproduces_simulate(tmp_path):
    cfg = short_config(tmp_path, "ch6_case_ii", 0.05, bus__channel="tvirt")
    run = lockstep_equals_simulate(cfg, "virtual", tmp_path / "out")
    assert run["run"]["transport"] == "virtual" and (tmp_path / "out" / "trace.mcap").exists()


@pytest.mark.vcan
@pytest.mark.skipif(not vcan_available("vcan0"), reason="no SocketCAN vcan0 here: run inside ../shared/tools/vcan-vm (see README)")
def test_lockstep_socketcan_reproduces_simulate(tmp_path):
    cfg = short_config(tmp_path, "ch5_fig5_4", 0.05, bus__channel="vcan0")
    lockstep_equals_simulate(cfg, "socketcan", tmp_path / "out")


@pytest.mark.vcan
@pytest.mark.skipif(not vcan_available("vcan0"), reason="no SocketCAN vcan0 here: run inside ../shared/tools/vcan-vm (see README)")
def test_lockstep_socketcan_fd_reproduces_simulate(tmp_path):
    cfg = short_config(tmp_path, "ch6_case_ii", 0.02, bus__channel="vcan0")
    lockstep_equals_simulate(cfg, "socketcan", tmp_path / "out")


@pytest.mark.realtime
def test_realtime_smoke(tmp_path):
    cfg = short_config(tmp_path, "ch5_fig5_4", 1.0, bus__channel="tr")
    s = launcher.run(cfg, "realtime", "local", tmp_path / "out")
    assert s["run"]["mode"] == "realtime" and not s["run"]["interrupted"]
    assert s["run"]["ticks_executed"] > 0
    lo = s["timing"]["lower"]
    assert lo["lateness"]["count"] == s["run"]["ticks_executed"]
    assert lo["computation"]["count"] > 0 and lo["computation"]["p99_us"] is not None
    assert s["timing"]["sensor_to_actuation"]["count"] > 0
    assert s["bus"]["frames_per_id"]["0x080"] == s["run"]["ticks_executed"]
    assert s["max_error_norm"] is not None
    # the master's heartbeat (0x77F, every 100 ms) goes in the slack after its tick's command, not just
    # before its tick's SYNC (where it delayed every 100th SYNC): it reaches the bus most of a period before
    # the next SYNC (the tick's command came first), not microseconds before it
    from hil.recording.reader import read_trace

    frames = [(p["id"], p["header"]["stamp"]["sec"] * 10**9 + p["header"]["stamp"]["nsec"])
              for _t, p in read_trace(tmp_path / "out" / "trace.mcap").topic("/can/frames")]  # fmt: skip
    gaps = []
    for i, (cid, st) in enumerate(frames):
        if cid == 0x77F:
            nxt = next((s2 for c2, s2 in frames[i + 1 :] if c2 == 0x080), None)
            if nxt is not None:
                gaps.append(nxt - st)
    assert len(gaps) >= 5, gaps
    assert sorted(gaps)[len(gaps) // 2] > cfg.lower_period_ns // 4, gaps


def test_unknown_transport_is_one_line(tmp_path, capsys):
    from hil.cli import main

    rc = main(["run", str(EXAMPLES / "ch5_fig5_4.yaml"), "--transport", "nosuchbus", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc != 0 and err.count("\n") == 1 and "nosuchbus" in err


def test_no_vcan_message_gives_the_commands(capsys):
    if vcan_available("vcan0"):
        pytest.skip("this machine has vcan0")
    from hil.cli import main

    rc = main(["run", str(EXAMPLES / "ch5_fig5_4.yaml"), "--transport", "socketcan"])
    err = capsys.readouterr().err
    assert rc != 0 and err.count("\n") == 1
    assert "modprobe vcan" in err and "ip link add dev vcan0 type vcan" in err and "ip link set up vcan0" in err
    assert os.environ.get("HIL_BUS_DIR")


def test_sigint_stops_everything_and_keeps_what_ran(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from hil.recording.reader import read_trace

    cfg = short_config(tmp_path, "ch5_fig5_4", 60.0, bus__channel="tint")
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "hil", "run", cfg.path, "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    trace = out / "trace.mcap"
    deadline = time.monotonic() + 180
    while not (trace.exists() and trace.stat().st_size > 200_000):  # frames are flowing
        assert p.poll() is None and time.monotonic() < deadline, p.communicate()
        time.sleep(0.2)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 130, stderr
    assert "Traceback" not in stderr
    s = yaml.safe_load((out / "summary.json").read_text())
    assert s["run"]["interrupted"] is True
    assert 0 < s["run"]["ticks_executed"] < s["run"]["ticks_planned"]
    assert s["duration_s"] < 60.0 and s["bound_holds"] is True
    t = read_trace(trace)
    assert t.complete  # finalized with its index
    # the last SYNC may have gone out without its sample being computed
    assert s["samples"] in (s["run"]["ticks_executed"], s["run"]["ticks_executed"] - 1)
    assert len(t.topic("/plant/truth")) > 0 and len(t.topic("/firmware/internals")) == s["samples"]
    # nothing stamped after the run ended (the last SYNC may be one period past the plant's end)
    assert t.last_ns <= round(s["duration_s"] * 1e9) + cfg.lower_period_ns
    assert s["bus"]["frames_per_id"]["0x080"] == s["run"]["ticks_executed"]
