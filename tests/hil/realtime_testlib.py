"""`hil run CFG --mode realtime` as a child process, with a signal sent to one of its nodes at a given plant time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from hil import config, results
from hil.recording.live import PLANT_SPOOL
from tools.bench.bench_rss import children

ROOT = Path(__file__).resolve().parents[2]


def _spooled_ns(out: Path) -> int:
    """How far the plant's live spool got (plant time, ns), 0 before its first chunk."""
    try:
        t = results.read_spool(out / PLANT_SPOOL)["t_ns"]
    except (OSError, ValueError, KeyError):
        return 0
    return int(t[-1]) if t.size else 0


def run_realtime_and(cfg: config.RunConfig, tmp_path: Path, victim: str | None = None, sig=None, at_ns: int = 0,
                     stop_for_s: float = 0.0) -> tuple[int, str, Path]:  # fmt: skip
    """`hil run CFG --mode realtime` as a process; once the plant has run `at_ns` of plant time, send the
    launcher's `victim` child `sig` (SIGSTOP: SIGCONT after stop_for_s). Returns (exit status, stderr, out)."""
    path = tmp_path / "cfg.yaml"
    path.write_text(config.dump(cfg))
    out = tmp_path / "out"
    err = (tmp_path / "stderr").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "hil", "run", str(path), "--mode", "realtime", "--transport", "local",
                             "--out", str(out)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)  # fmt: skip
    try:
        if victim is not None:
            deadline = time.monotonic() + 120
            while _spooled_ns(out) < at_ns and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)  # polling the spool (a condition), not a delay
            pid = next((p for p, r in children(proc.pid).items() if r == victim), None)
            assert pid is not None and proc.poll() is None, (tmp_path / "stderr").read_text()
            os.kill(pid, sig)
            if sig == signal.SIGSTOP:
                threading.Event().wait(stop_for_s)  # the fault itself: the node stays stopped this long
                os.kill(pid, signal.SIGCONT)
        proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err.close()
    return proc.returncode, (tmp_path / "stderr").read_text(), out
