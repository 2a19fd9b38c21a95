"""Memory of a long real-time run: the RSS of every process of `hil run`, sampled from /proc (not a test).

    python -m tools.bench.bench_rss                          # ch5_fig5_4, 600 s real time, local bus
    python -m tools.bench.bench_rss --duration 120 --every 5 --json
    python -m tools.bench.bench_rss --config examples/ch6_case_ii.yaml --duration 60
    python -m tools.bench.bench_rss --duration 120 --root /tmp/base   # a baseline: another checkout's `hil`

Runs `hil run CONFIG --mode realtime --transport local` (the config's duration replaced by --duration,
everything else as shipped) and samples VmRSS of the launcher and of each of its children (bus hub,
recorder, plant, firmware) every --every seconds from /proc/PID/status, and their private memory
(smaps_rollup: the recorder is forked from the launcher, its VmRSS includes pages they still share). Sampling starts once both nodes exist;
per process it reports the first sample, the RSS at "start" (the first sample --warmup seconds later:
start-up, the design and the first trace chunks are behind it), at "end" (the last sample while the firmware
ran), the growth end - start (also per minute), the peak and the last sample (the launcher's last one is
its end-of-run summary: it reads the whole logs back, which takes memory in proportion to the run). With live streaming (hil.recording.live) the nodes keep no per-sample history in memory, so their
growth should be about zero; before, the nodes' in-memory logs grew with the run (about 0.5 KB per
ground-truth sample). It also prints the run's verdict, the trace size and the side-channel drops.

--stop-recorder AT,FOR starves the recorder: SIGSTOP it AT s after both nodes appeared, SIGCONT it FOR s
later (the hub's queue for it and the nodes' side-channel backlogs must stay bounded, the loss counted:
the report adds the summary's bus.dropped_frames and the trace's recorder metadata).

--json prints one JSON document on stdout; the table and progress go to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
ROLES = {b"plant": "plant", b"firmware": "firmware", b"recorder": "recorder", b"hil.transports.localbus": "bus hub"}


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _private_kb(pid: int) -> int | None:
    """Private_Clean + Private_Dirty (/proc/PID/smaps_rollup): the pages only this process maps. A forked
    process's VmRSS also counts the pages it still shares with its parent (copy on write)."""
    try:
        kb = 0
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith(("Private_Clean:", "Private_Dirty:")):
                kb += int(line.split()[1])
        return kb
    except (OSError, ValueError):
        return None


def children(ppid: int) -> dict[int, str]:
    """pid -> role of the launcher's direct children."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            argv = Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) != ppid:
            continue
        role = next((r for a in argv[1:4] for k, r in ROLES.items() if a == k), None)
        if role is None and stat.split("(", 1)[1].rsplit(")", 1)[0] == "hil-recorder":
            role = "recorder"  # forked from the launcher: its command line is the launcher's, its name is its own
        if role:
            out[int(d)] = role
    return out


def _config_path(name: str) -> Path:
    p = Path(name)
    if p.exists():
        return p
    shipped = ROOT / "hil" / "examples" / (name if name.endswith(".yaml") else name + ".yaml")
    if shipped.exists():
        return shipped
    raise SystemExit(f"bench_rss: no config {name!r} (a path or a shipped example name)")


def _fit_record_decimation(doc: dict, path: Path) -> None:
    """Raise doc's plant.record_decimation (1, 2, 5, 10, 20, ...) until the config loads: the run's logs must
    fit run.max_log_mb (the launcher reads them back at the end); the trace keeps one truth sample per
    lower-loop tick by default either way."""
    from hil import config as cfgmod  # noqa: PLC0415
    from hil.errors import ConfigError  # noqa: PLC0415

    plant = doc.setdefault("plant", {})
    base = int(plant.get("record_decimation", 1))
    for d in (base, *(x for x in (2, 5, 10, 20, 50, 100) if x > base)):
        plant["record_decimation"] = d
        try:
            cfgmod.from_mapping(doc, str(path))
            return
        except ConfigError as e:
            if "max_log_mb" not in str(e):
                raise SystemExit(f"bench_rss: {e}") from None
    raise SystemExit("bench_rss: no plant.record_decimation up to 100 fits run.max_log_mb: shorten --duration")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="ch5_fig5_4", help="a config path or a shipped example (default ch5_fig5_4)")
    ap.add_argument("--duration", type=float, default=600.0, help="run length, seconds of real time (default 600)")
    ap.add_argument("--every", type=float, default=5.0, help="sampling interval, seconds (default 5)")
    ap.add_argument("--warmup", type=float, default=10.0, help="start = the first sample this long after both nodes "
                    "appeared (their start-up, the recorder's first chunks; default 10 s)")
    ap.add_argument("--out", help="the run's output directory (default: a temporary one, removed)")
    ap.add_argument("--root", default=str(ROOT), help="the checkout whose `hil` runs (default this one; e.g. an "
                    "exported older commit, for a baseline)")
    ap.add_argument("--stop-recorder", default=None, metavar="AT,FOR",
                    help="SIGSTOP the recorder AT s after the nodes appeared, for FOR s (a starved recorder)")
    ap.add_argument("--record-decimation", type=int, default=None, metavar="N",
                    help="plant.record_decimation for the run (default: the config's, raised so that the run's "
                         "logs fit run.max_log_mb: ch5_fig5_4's 1 at 600 s would be ~5.9 GB and is refused)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    stop_at = stop_for = None
    if args.stop_recorder:
        try:
            stop_at, stop_for = (float(x) for x in args.stop_recorder.split(","))
        except ValueError:
            ap.error(f"--stop-recorder: AT,FOR in seconds, got {args.stop_recorder!r}")

    doc = yaml.safe_load(_config_path(args.config).read_text())
    doc["duration_s"] = float(args.duration)
    if args.record_decimation is not None:
        doc.setdefault("plant", {})["record_decimation"] = args.record_decimation
    else:
        _fit_record_decimation(doc, _config_path(args.config))
    tmp = tempfile.TemporaryDirectory(prefix="bench-rss-")
    cfg = Path(tmp.name) / "bench_rss.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    out = Path(args.out) if args.out else Path(tmp.name) / "run"
    cmd = [sys.executable, "-m", "hil", "run", str(cfg), "--mode", "realtime", "--transport", "local", "--out", str(out),
           "--json"]  # fmt: skip
    print(f"bench_rss: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    summary_file = (Path(tmp.name) / "summary.out").open("w+b")  # a file, not a pipe: --json may exceed a pipe buffer
    proc = subprocess.Popen(cmd, stdout=summary_file, stderr=subprocess.DEVNULL, cwd=args.root)
    samples: dict[str, list[tuple[float, int]]] = {}
    private: dict[str, list[tuple[float, int]]] = {}
    ticking_at = nodes_seen_at = None
    stopped_pid, stop_window = None, None
    try:
        while proc.poll() is None:
            now = time.monotonic() - t0
            pids = {proc.pid: "launcher", **children(proc.pid)}
            if ticking_at is None and {"plant", "firmware"} <= set(pids.values()):
                ticking_at = now
            if stop_at is not None and ticking_at is not None:
                rec = next((pid for pid, r in pids.items() if r == "recorder"), None)
                if stopped_pid is None and stop_window is None and rec and now >= ticking_at + stop_at:
                    os.kill(rec, signal.SIGSTOP)
                    stopped_pid, stop_window = rec, [round(now, 1), None]
                    print(f"  t={now:6.1f} s  recorder {rec} stopped", file=sys.stderr, flush=True)
                elif stopped_pid is not None and now >= ticking_at + stop_at + stop_for:
                    os.kill(stopped_pid, signal.SIGCONT)
                    stopped_pid, stop_window[1] = None, round(now, 1)
                    print(f"  t={now:6.1f} s  recorder continued", file=sys.stderr, flush=True)
            if ticking_at is not None:
                live = {}
                for pid, role in pids.items():
                    kb = _rss_kb(pid)  # None: gone (or a zombie, not reaped yet)
                    if kb is not None:
                        samples.setdefault(role, []).append((now, kb))
                        live[role] = kb
                        pk = _private_kb(pid)
                        if pk is not None:
                            private.setdefault(role, []).append((now, pk))
                if "firmware" in live:
                    nodes_seen_at = now
                line = ", ".join(f"{r} {kb / 1024:.1f}" for r, kb in live.items())
                print(f"  t={now:6.1f} s  RSS MiB: {line}", file=sys.stderr, flush=True)
            try:
                proc.wait(timeout=args.every)
            except subprocess.TimeoutExpired:
                pass
        summary_file.seek(0)
        stdout = summary_file.read()
    finally:
        if stopped_pid is not None:
            with contextlib.suppress(OSError):
                os.kill(stopped_pid, signal.SIGCONT)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    wall = time.monotonic() - t0
    try:
        summary = json.loads(stdout)
    except json.JSONDecodeError:
        summary = {}
    procs = {}
    for role, s in samples.items():
        first = s[0][1]
        warm = [x for x in s if x[0] >= ticking_at + args.warmup] or s[-1:]
        during = [x for x in s if x[0] <= nodes_seen_at] or s[-1:]  # while the firmware ran
        (ta, a), (tb, b) = warm[0], during[-1]
        minutes = (tb - ta) / 60.0
        procs[role] = {"samples": len(s), "first_mib": first / 1024, "start_mib": a / 1024, "end_mib": b / 1024, "peak_mib": max(v for _, v in s) / 1024,
                       "last_mib": s[-1][1] / 1024,
                       "growth_mib": (b - a) / 1024, "growth_mib_per_min": (b - a) / 1024 / minutes if minutes > 0 else None,
                       "sampled_s": [round(ta, 1), round(tb, 1)]}  # fmt: skip
        ps = {t: v for t, v in private.get(role, [])}
        if ta in ps and tb in ps:  # the same instants as the RSS figures
            procs[role].update(private_start_mib=ps[ta] / 1024, private_end_mib=ps[tb] / 1024,
                               private_growth_mib_per_min=(ps[tb] - ps[ta]) / 1024 / minutes if minutes > 0 else None)
    trace = out / "trace.mcap"
    res = {"config": args.config, "root": args.root, "duration_s": args.duration, "every_s": args.every, "wall_s": wall,
           "exit_status": proc.returncode, "verdict": summary.get("verdict"),
           "ticks_executed": (summary.get("run") or {}).get("ticks_executed"),
           "trace_mib": trace.stat().st_size / 2**20 if trace.exists() else None, "processes": procs,
           "machine": {"cpus": os.cpu_count(), "kernel": os.uname().release, "load_avg": os.getloadavg()},
           "recorder_stopped_s": stop_window, "dropped_frames": (summary.get("bus") or {}).get("dropped_frames")}  # fmt: skip
    try:
        from hil.recording import read_trace

        meta = read_trace(trace, topics=set()).metadata
        res["side_channel"] = {k: json.loads(v) for k, v in meta.get("side_channel", {}).items()}
        res["recorder"] = dict(meta.get("recorder", {}))
    except Exception as e:  # noqa: BLE001 - the report stays useful without it
        res["side_channel"] = f"unreadable: {e}"
    print(f"{'process':10s} {'start MiB':>10s} {'end MiB':>10s} {'growth MiB':>11s} {'MiB/min':>8s} {'peak MiB':>10s} "
          f"{'last MiB':>9s} {'private start -> end MiB':>25s}", file=sys.stderr)  # fmt: skip
    for role, p in procs.items():
        g = p["growth_mib_per_min"]
        print(f"{role:10s} {p['start_mib']:10.1f} {p['end_mib']:10.1f} {p['growth_mib']:11.2f} "
              f"{'-' if g is None else f'{g:8.3f}':>8s} {p['peak_mib']:10.1f} {p['last_mib']:9.1f} "
              f"{_private_cell(p):>25s}", file=sys.stderr)  # fmt: skip
    print(f"verdict {res['verdict']}, exit {proc.returncode}, wall {wall:.1f} s, trace {res['trace_mib']} MiB, "
          f"side channel {res['side_channel']}", file=sys.stderr)  # fmt: skip
    if stop_window is not None:
        print(f"recorder stopped over t = {stop_window} s; frames dropped per receiver {res['dropped_frames']}; "
              f"recorder metadata {res.get('recorder')}", file=sys.stderr)  # fmt: skip
    if args.json:
        print(json.dumps(res, indent=2, default=str))
    summary_file.close()
    tmp.cleanup()
    return 0 if proc.returncode == 0 else 1


def _private_cell(p: dict) -> str:
    if "private_start_mib" not in p:
        return "-"
    g = p["private_growth_mib_per_min"]
    return f"{p['private_start_mib']:.1f} -> {p['private_end_mib']:.1f} ({'-' if g is None else f'{g:+.3f}/min'})"


if __name__ == "__main__":
    sys.exit(main())
