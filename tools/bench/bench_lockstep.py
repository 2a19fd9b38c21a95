"""Cross-process lockstep speed (issue 10, target 4): the firmware node's lockstep loop against real time
and against the in-process loop of `hil simulate`.

    python -m tools.bench.bench_lockstep [--example ch5_fig5_4] [--reps 3] [--variant hub ...] [--json]

Each repetition runs `python -m hil run CONFIG --mode lockstep --out DIR --json` in a child process and
reads the firmware's log (hil.results.load of firmware.log.npz): the loop is from its first SYNC to its
last, scaled by ticks / (ticks - 1) (start-up, the design and the bring-up are not in it). The row's
value is simulated s / loop wall s (target >= 2x for ch5_fig5_4); `vs_in_process` is that loop's wall
time over `hil.simulate.run_virtual`'s for the same config in this process (design excluded); both runs
must give the same torque digest (bit identity), and the row says so. `whole_command_cpu_s` is the CPU
time (user + system) of the command's whole process tree, start-up included: on a loaded machine the loop's
wall time mostly measures waiting for a CPU, the CPU time what each tick costs.

Variants (the local bus):
  default  as `hil run` opens it: in lockstep every frame goes through the hub process (its total order
           is what the recorder and any listener read), a tick's frames as two bursts (one packet each:
           the firmware's previous TIME + RPDOs with this TIME + SYNC, the plant's TPDOs)
  notrace  the same without the recorder (`--no-trace`): what recording costs the loop
  direct   bus.options.direct = true: sender -> receiver without the hub hop, as real-time runs deliver
           (the torque digest is still the simulate one, tested; but the recorder reads the two senders'
           frames through the hub with no order across them, so the trace may differ from simulate's; and
           on 2 CPUs it is not faster: the hub still wakes for every packet, for the recorder and the
           launcher's frame counter, and every burst goes to two sockets)
  thintruth run.trace_truth_decimation = 10: the plant streams one truth sample per 1 ms tick to the
           recorder instead of every 0.1 ms sub-step
Medians of the repetitions (min and max beside them): the machine may be shared.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
VARIANTS = {"default": ({}, []), "notrace": ({}, ["--no-trace"]), "direct": ({"bus.options.direct": True}, []),
            "thintruth": ({"run.trace_truth_decimation": 10}, [])}  # fmt: skip
TARGET = 2.0


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


def _spread(xs: list[float]) -> dict[str, float]:
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "n": len(xs)}


def _config_file(example: str, options: dict[str, Any], tmp: Path) -> Path:
    import yaml  # noqa: PLC0415

    from hil import config as cfgmod  # noqa: PLC0415

    path = cfgmod.resolve_path(example)
    if not options:
        return path
    doc = yaml.safe_load(path.read_text())
    for key, value in options.items():  # dotted keys
        *parents, leaf = key.split(".")
        d = doc
        for name in parents:
            if not isinstance(d.get(name), dict):
                d[name] = {}
            d = d[name]
        d[leaf] = value
    out = tmp / f"{path.stem}.yaml"
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def lockstep_once(cfg_path: Path, out: Path, extra: list[str]) -> dict[str, Any]:
    """One `hil run --mode lockstep`: its loop wall time (s, from the firmware log), ticks, digest, whole wall."""
    from hil.results import FirmwareLog, load  # noqa: PLC0415

    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "hil", "run", str(cfg_path), "--mode", "lockstep", "--out", str(out),
                        "--json", *extra], cwd=ROOT, capture_output=True, text=True)  # fmt: skip
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the whole process tree: hub, recorder, nodes, start-up
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if p.returncode != 0:
        raise SystemExit(f"bench_lockstep: hil run failed ({p.returncode}): {p.stderr.strip().splitlines()[-1:]}")
    summary = json.loads(p.stdout)
    fw = load(out / "firmware.log.npz", FirmwareLog)
    s = fw.sync_tx_mono
    n = len(s)
    loop = (int(s[-1]) - int(s[0])) * 1e-9 * n / (n - 1) if n > 1 else float("nan")
    return {"loop_s": loop, "ticks": n, "wall_s": wall, "cpu_s": cpu, "digest": summary["torque_sequence_sha256"],
            "sensor_to_actuation_p50_us": summary.get("timing", {}).get("sensor_to_actuation", {}).get("p50_us")}  # fmt: skip


def in_process(example: str, reps: int) -> tuple[float, str, float]:
    """(median loop wall s of hil.simulate.run_virtual, its torque digest, simulated s)."""
    import gc  # noqa: PLC0415

    from hil import compose  # noqa: PLC0415
    from hil import config as cfgmod  # noqa: PLC0415
    from hil import simulate as sim  # noqa: PLC0415
    from hil.results import torque_digest  # noqa: PLC0415

    cfg = cfgmod.load(cfgmod.resolve_path(example))
    design = compose.design_of(cfg)
    loops, digest = [], None
    for _ in range(reps):
        gc.collect()
        gc.disable()  # as hil simulate runs it
        try:
            t0 = time.perf_counter()
            _plant, fw, _ = sim.run_virtual(cfg, design)
            loops.append(time.perf_counter() - t0)
        finally:
            gc.enable()
        digest = torque_digest(fw.log_cmd)
    return statistics.median(loops), digest, cfg.duration_ns * 1e-9


def bench(example: str, reps: int, variants: list[str]) -> list[dict[str, Any]]:
    log(f"bench_lockstep: in-process loop of {example}")
    t_in, digest_in, dur = in_process(example, reps)
    rows = []
    with tempfile.TemporaryDirectory(prefix="hil-bench-lockstep-") as tmp:
        for v in variants:
            options, extra = VARIANTS[v]
            cfg_path = _config_file(example, options, Path(tmp))
            runs = []
            for r in range(reps):
                log(f"  {example} lockstep ({v}): repetition {r + 1}/{reps}")
                runs.append(lockstep_once(cfg_path, Path(tmp) / f"{v}-{r}", extra))
            loops = [x["loop_s"] for x in runs]
            speeds = [dur / x for x in loops]
            speed = statistics.median(speeds)
            rows.append({
                "name": f"lockstep_{example}_{v}", "unit": "simulated s / loop wall s", "value": speed,
                "baseline": 1.0, "baseline_is": "real time", "ratio": speed, "target": f">= {TARGET:g}x",
                "met": speed >= TARGET,
                "vs_in_process": statistics.median(loops) / t_in,
                "bit_identical": all(x["digest"] == digest_in for x in runs),
                "detail": {"speed": _spread(speeds), "loop_s": _spread(loops), "in_process_loop_s": t_in,
                           "whole_command_wall_s": _spread([x["wall_s"] for x in runs]),
                           "whole_command_cpu_s": _spread([x["cpu_s"] for x in runs]),
                           "ticks": runs[0]["ticks"], "duration_s": dur,
                           "sensor_to_actuation_p50_us": _spread([x["sensor_to_actuation_p50_us"] for x in runs])},
            })  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.bench_lockstep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--example", default="ch5_fig5_4")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--variant", action="append", choices=sorted(VARIANTS), help="default: default")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    args = p.parse_args(argv)
    rows = bench(args.example, max(1, args.reps), args.variant or ["default"])
    if args.json:
        print(json.dumps({"rows": rows}, indent=2))
    else:
        for r in rows:
            d = r["detail"]
            print(f"{r['name']:32s} {r['value']:6.2f}x real time (target {r['target']}: {'met' if r['met'] else 'not met'}); "
                  f"loop {d['loop_s']['median']:.2f} s [{d['loop_s']['min']:.2f}, {d['loop_s']['max']:.2f}] = "
                  f"{r['vs_in_process']:.1f}x the in-process loop ({d['in_process_loop_s']:.2f} s); "
                  f"bit-identical {r['bit_identical']}; whole command {d['whole_command_wall_s']['median']:.1f} s wall, "
                  f"{d['whole_command_cpu_s']['median']:.1f} s CPU (all its processes)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
