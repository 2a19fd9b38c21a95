"""`hil run` as a supervisor: what was dealt to it, tried as a new user would, each case reproduced.

Every case runs the real CLI in a subprocess on the local bus (private channel), kills or signals one
process, and checks: the run ends promptly (no hang), the exit status, one line naming the process
and its cause, no process left behind, and what was recorded is kept. No timing thresholds beyond
"does not hang" (generous timeouts: these machines are shared).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from hil.recording import read_trace

EXAMPLES = Path(__file__).resolve().parents[2] / "hil" / "examples"
REPO = Path(__file__).resolve().parents[2]
HANG_S = 90  # a case that takes longer than this hangs


@pytest.fixture(autouse=True)
def _private_bus_dir(bus_dir):
    return bus_dir


def long_config(tmp_path: Path, duration: float = 120.0, **changes) -> Path:
    doc = yaml.safe_load((EXAMPLES / "ch5_fig5_4.yaml").read_text())
    doc["duration_s"] = duration
    doc.setdefault("design", {})["samples"] = 500
    for key, value in changes.items():
        section, field = key.split("__")
        doc.setdefault(section, {})[field] = value
    p = tmp_path / "long.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def start_run(cfg: Path, out: Path, mode: str = "lockstep") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hil", "run", str(cfg), "--mode", mode, "--transport", "local",
                             "--out", str(out)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)  # fmt: skip


def processes_of(out: Path) -> dict[str, int]:
    """role -> pid of every live process whose command line names this run's output directory."""
    found = {}
    key = str(out)
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if stat.rsplit(")", 1)[1].split()[0] == "Z":
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        text = " ".join(args)
        if key not in text:
            continue
        # a recorder forked from the launcher has the launcher's command line and a name of its own
        if " recorder " in f" {text} " or stat.split("(", 1)[1].rsplit(")", 1)[0] == "hil-recorder":
            found["recorder"] = int(d.name)
        elif " plant " in f" {text} ":
            found["plant"] = int(d.name)
        elif " firmware " in f" {text} ":
            found["firmware"] = int(d.name)
    return found


def hub_pid() -> int | None:
    bus_dir = os.environ["HIL_BUS_DIR"]
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            text = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            env = (d / "environ").read_bytes()
        except OSError:
            continue
        if "hil.transports.localbus" in text and f"HIL_BUS_DIR={bus_dir}".encode() in env:
            return int(d.name)
    return None


def ticking(out: Path) -> bool:
    """The recorder has flushed SYNC frames: the nodes are past the handshake, exchanging frames."""
    try:
        return any(m.arbitration_id == 0x080 for m in read_trace(out / "trace.mcap").frames())
    except Exception:  # noqa: BLE001 - not written yet
        return False


def wait_running(p: subprocess.Popen, out: Path, roles=("plant", "firmware", "recorder")) -> dict[str, int]:
    """Until every role runs and the firmware is ticking (its SYNCs are in the trace)."""
    end = time.monotonic() + HANG_S
    while time.monotonic() < end:
        assert p.poll() is None, p.communicate()
        procs = processes_of(out)
        if all(r in procs for r in roles) and (out / "trace.mcap").exists() and ticking(out):
            return processes_of(out)
        time.sleep(0.2)
    raise AssertionError("the run did not start")


def finish(p: subprocess.Popen) -> tuple[int, str, str]:
    try:
        out, err = p.communicate(timeout=HANG_S)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        raise AssertionError("hil run hung") from None
    return p.returncode, out.decode(), err.decode()


def error_lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.startswith("hil: error:")]


def assert_gone(out: Path) -> None:
    end = time.monotonic() + 10
    while processes_of(out) and time.monotonic() < end:
        time.sleep(0.1)
    assert processes_of(out) == {}, f"left behind: {processes_of(out)}"


def trace_events(out: Path) -> list[dict]:
    tr = read_trace(out / "trace.mcap")
    return [payload for _t, payload in tr.topic("/run/event")]


@pytest.mark.slow
def test_sigkilled_plant_in_lockstep_ends_the_run_with_one_line(tmp_path):
    out = tmp_path / "run"
    p = start_run(long_config(tmp_path), out)
    procs = wait_running(p, out)
    os.kill(procs["plant"], signal.SIGKILL)
    t0 = time.monotonic()
    rc, _, err = finish(p)
    assert rc == 1
    lines = error_lines(err)
    assert len(lines) == 1 and "plant" in lines[0] and "SIGKILL" in lines[0], err
    assert time.monotonic() - t0 < HANG_S
    assert_gone(out)
    assert any("plant" in e["text"] and e["level"] == "error" for e in trace_events(out))


@pytest.mark.slow
@pytest.mark.parametrize("sig,status", [(signal.SIGTERM, 143), (signal.SIGHUP, 129), (signal.SIGINT, 130)])
def test_signals_to_the_launcher_stop_everything_and_keep_what_ran(tmp_path, sig, status):
    out = tmp_path / "run"
    p = start_run(long_config(tmp_path), out)
    wait_running(p, out)
    hub = hub_pid()
    assert hub is not None
    os.kill(p.pid, sig)
    rc, stdout, err = finish(p)
    assert rc == status, err
    assert_gone(out)
    end = time.monotonic() + 10
    while hub_pid() is not None and time.monotonic() < end:
        time.sleep(0.1)
    assert hub_pid() is None, "the run's hub is still running"
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["interrupted"] and s["run"]["interrupted_by"] == signal.Signals(sig).name
    assert 0 < s["run"]["ticks_executed"] < s["run"]["ticks_planned"]
    assert read_trace(out / "trace.mcap").summary() is not None


@pytest.mark.slow
def test_children_die_with_a_sigkilled_launcher(tmp_path):
    out = tmp_path / "run"
    p = start_run(long_config(tmp_path), out)
    wait_running(p, out)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    assert_gone(out)
    end = time.monotonic() + 10
    while hub_pid() is not None and time.monotonic() < end:
        time.sleep(0.1)
    assert hub_pid() is None


@pytest.mark.slow
@pytest.mark.realtime
def test_sigkilled_plant_in_real_time_is_reported_at_once(tmp_path):
    out = tmp_path / "run"
    p = start_run(long_config(tmp_path, duration=60.0), out, mode="realtime")
    procs = wait_running(p, out)
    os.kill(procs["plant"], signal.SIGKILL)
    t0 = time.monotonic()
    rc, _, err = finish(p)
    assert time.monotonic() - t0 < 30, "reported only after the run's duration"
    lines = error_lines(err)
    assert rc == 1 and len(lines) == 1 and "plant" in lines[0] and "SIGKILL" in lines[0], err
    assert "see its message above" not in err
    assert_gone(out)


@pytest.mark.slow
def test_killed_hub_is_one_line_naming_the_hub(tmp_path):
    out = tmp_path / "run"
    p = start_run(long_config(tmp_path), out)
    wait_running(p, out)
    hub = hub_pid()
    os.kill(hub, signal.SIGKILL)
    rc, _, err = finish(p)
    assert rc == 1
    lines = error_lines(err)
    assert lines and "hub" in lines[-1] and "SIGKILL" in lines[-1], err
    assert "Traceback" not in err
    assert_gone(out)


@pytest.mark.slow
def test_killed_recorder_keeps_the_results_and_the_partial_trace(tmp_path):
    out = tmp_path / "run"
    p = start_run(long_config(tmp_path), out)
    procs = wait_running(p, out)
    os.kill(procs["recorder"], signal.SIGKILL)
    rc, _, err = finish(p)
    assert rc == 1
    lines = error_lines(err)
    assert len(lines) == 1 and "recorder" in lines[0] and "SIGKILL" in lines[0], err
    s = json.loads((out / "summary.json").read_text())
    assert "recorder" in s["run"]["failure"] and s["run"]["ticks_executed"] > 0
    tr = read_trace(out / "trace.mcap")  # truncated, readable up to its last flush
    assert len(tr.frames()) > 0
    assert_gone(out)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to move a process off one")
def test_a_helper_process_is_moved_off_the_control_cpus_with_every_thread():
    """The hub and the recorder start their threads before they report ready: placing them must move every
    thread, not only the main one (sched_setaffinity of a pid is its main thread's)."""
    from hil.runtime import launcher

    code = ("import threading, sys, time\n"
            "ts = [threading.Thread(target=time.sleep, args=(30,), daemon=True) for _ in range(2)]\n"
            "[t.start() for t in ts]\nprint('R', flush=True)\nsys.stdin.read()\n")  # fmt: skip
    cpus = sorted(os.sched_getaffinity(0))
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "R"
        tids = sorted(int(t) for t in os.listdir(f"/proc/{proc.pid}/task"))
        assert len(tids) == 3
        launcher._away_from(proc.pid, [cpus[0]], "test helper")
        assert all(os.sched_getaffinity(t) == set(cpus[1:]) for t in tids)
    finally:
        proc.kill()
        proc.wait()
