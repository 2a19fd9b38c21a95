"""A starved recorder never grows the hub or itself without bound, and what it lost is counted exactly:
frames sent = frames recorded + frames the hub dropped for it (shown in the trace as a warning event)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from hil.recording import read_trace
from hil.recording import recorder as recorder_mod
from hil.recording import schemas as sc
from hil.recording.recorder import Recorder
from hil.transports.localbus import HubProcess, LocalBus, channel_nodes, unique_channel

ROOT = Path(__file__).resolve().parents[2]
_MSG = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)


@pytest.fixture(autouse=True)
def _private_bus_dir(bus_dir):
    return bus_dir


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def _nodes(channel: str) -> dict:
    return {n.name: n for n in channel_nodes(channel)}


def _until(cond, what: str, timeout: float = 120.0) -> None:
    """Poll a condition the system under test reaches by itself (a bounded wait, not a sleep as sync)."""
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


_LISTENER = """
import sys
from hil.transports.localbus import LocalBus
bus = LocalBus(sys.argv[1], name="recorder", rx_queue=int(sys.argv[2]))
print("ready", flush=True)
sys.stdin.readline()
got = 0
while bus.recv(2.0) is not None:
    got += 1
print(got, flush=True)
bus.shutdown()
"""


def test_hub_memory_stays_bounded_for_a_stopped_listener_and_counts_every_drop():
    cap, n = 2000, 200_000  # unbounded, the hub would hold ~17 MB of packets for the stopped node
    channel = unique_channel("starve")
    with HubProcess(channel) as hub:
        lis = subprocess.Popen([sys.executable, "-c", _LISTENER, channel, str(cap)], cwd=ROOT, stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True)  # fmt: skip
        try:
            assert lis.stdout.readline().strip() == "ready"
            tx = LocalBus(channel, name="tx", rx_queue=0)
            os.kill(lis.pid, signal.SIGSTOP)
            before = _rss_kb(hub.pid)
            for _ in range(n):
                tx.send(_MSG)  # never waits for the stopped node
            _until(lambda: _nodes(channel)["tx"].sent == n, "the hub to read every frame")
            grown = _rss_kb(hub.pid) - before
            rec = _nodes(channel)["recorder"]
            assert rec.delivered == cap and rec.dropped == n - cap  # the queue is full, the rest dropped and counted
            assert grown < 4096, f"hub RSS grew by {grown} kB for a stopped listener"
            os.kill(lis.pid, signal.SIGCONT)
            lis.stdin.write("\n")
            lis.stdin.flush()
            got = int(lis.stdout.readline())
            assert got + rec.dropped == n and got == cap
            tx.shutdown()
        finally:
            os.kill(lis.pid, signal.SIGCONT)
            lis.kill()
            lis.wait()


def test_a_recorder_whose_writer_starves_holds_a_bounded_queue_and_records_or_counts_every_frame(tmp_path):
    n, rx_queue, items = 20000, 300, 2  # (items + 1) x _BURST + rx_queue < n: the hub must drop some
    channel = unique_channel("starve")
    with HubProcess(channel):
        rec = Recorder(tmp_path / "t.mcap", transport="local", channel=channel, rx_queue=rx_queue, queue_items=items)
        rec.start()  # the reader threads run; the writer (rec.run) does not: a recorder starved of CPU
        try:
            tx = LocalBus(channel, name="tx", rx_queue=0)
            for _ in range(n):
                tx.send(_MSG)
            _until(lambda: _nodes(channel)["tx"].sent == n, "the hub to read every frame")
            _until(lambda: rec.q.full(), "the recorder's queue to fill")
            hub_side = _nodes(channel)["recorder"]
            # bounded: the recorder took `items` queue items of at most _BURST frames (+ the burst its reader
            # holds), the hub holds at most rx_queue
            assert (items + 1) * recorder_mod._BURST + rx_queue < n
            assert rec.q.qsize() == items and hub_side.dropped > 0
            assert hub_side.delivered + hub_side.dropped == n
            assert hub_side.delivered <= (items + 1) * recorder_mod._BURST + rx_queue
            # each queue item at most _BURST frames, though the hub's packets (up to wire.MAX_BURST frames)
            # are taken whole: the reader asks for no more than fits
            assert all(len(item[1]) <= recorder_mod._BURST for item in list(rec.q.queue))
            tx.shutdown()
        finally:
            stats = rec.close()
        dropped = stats["bus_frames_dropped"]
    assert stats["frames"] + dropped == n and dropped == hub_side.dropped  # nothing lost after the queue filled
    tr = read_trace(tmp_path / "t.mcap")
    assert len(tr.topic(sc.FRAMES)) == stats["frames"]
    assert tr.metadata["recorder"]["bus_frames_dropped"] == str(dropped)
    events = [p["text"] for _, p in tr.topic(sc.EVENT)]
    assert any(f"lost {dropped} bus frames" in e for e in events), events


def test_a_run_whose_recorder_is_stopped_reports_the_lost_frames_in_summary_and_trace(tmp_path):
    """`hil run` with the recorder SIGSTOPped while the nodes run: the run is not held up, the hub keeps at
    most bus.recorder_rx_queue frames for it, and the loss is exact and visible (summary, trace)."""
    import json

    import yaml

    from tools.bench.bench_rss import children

    doc = yaml.safe_load((ROOT / "tests" / "trace" / "data" / "golden.yaml").read_text())
    doc.setdefault("bus", {})["recorder_rx_queue"] = 50
    cfg = tmp_path / "starved.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    out = tmp_path / "run"
    err = (tmp_path / "stderr").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "hil", "run", str(cfg), "--mode", "lockstep", "--transport", "local",
                             "--out", str(out), "--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=err)  # fmt: skip
    rec = None
    try:
        roles: dict[int, str] = {}

        def seen(role: str) -> bool:
            roles.clear()
            roles.update(children(proc.pid))
            return role in roles.values() or proc.poll() is not None

        _until(lambda: seen("firmware"), "the firmware to start")  # the recorder is ready before the nodes
        rec = next(pid for pid, r in roles.items() if r == "recorder")
        os.kill(rec, signal.SIGSTOP)
        _until(lambda: not seen("firmware") or proc.poll() is not None, "the firmware to finish")
        os.kill(rec, signal.SIGCONT)
        stdout, _ = proc.communicate(timeout=300)
    finally:
        if rec is not None and proc.poll() is None:
            os.kill(rec, signal.SIGCONT)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err.close()
    assert proc.returncode == 0, (tmp_path / "stderr").read_text()
    summary = json.loads(stdout)
    dropped = summary["bus"]["dropped_frames"]
    lost = dropped.pop("recorder")
    assert lost > 0 and not any(dropped.values())  # only the stopped recorder lost frames
    tr = read_trace(out / "trace.mcap")
    assert tr.complete and tr.metadata["recorder"]["bus_frames_dropped"] == str(lost)
    assert len(tr.topic(sc.FRAMES)) + lost == sum(summary["bus"]["frames_per_id"].values())
    events = [p["text"] for _, p in tr.topic(sc.EVENT)]
    assert any(f"lost {lost} bus frames" in e for e in events), events
