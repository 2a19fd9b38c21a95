"""hil recorder: the recorder process of bus runs (started by `hil run`; see hil.recording.recorder)."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    from ..recording import recorder

    p = sub.add_parser("recorder", help=argparse.SUPPRESS, description=recorder.__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="trace file to write (.mcap)")
    p.add_argument("--transport", help="python-can interface / hil transport to listen on (none: side channel only)")
    p.add_argument("--channel", help="bus channel")
    p.add_argument("--side", help="AF_UNIX datagram socket path for node telemetry")
    p.add_argument("--config", help="run config (for the frame layout, units and run facts)")
    p.add_argument("--clock", choices=("virtual", "monotonic", "time_origin"), default="monotonic",
                   help="time_origin: monotonic, t = 0 at the first TIME frame (real-time hil run)")
    p.add_argument("--t0-ns", type=int, default=None, help="CLOCK_MONOTONIC ns of the run start")
    p.add_argument("--mode", default=None, help="run mode for the metadata (lockstep, realtime)")
    p.add_argument("--ready-fd", type=int, default=None, help="write b'R\\n' here when ready, then close it")
    p.add_argument("--flush-interval", type=float, default=0.5, help="max seconds between flushes to the file")
    p.set_defaults(func=run)


def run(a) -> int:
    from ..recording.recorder import inherited_config, run_recorder

    cfg = text = None
    if a.config:
        inherited = inherited_config(a.config)  # a forked recorder: the parent's, already loaded
        if inherited is not None:
            cfg, text = inherited
        else:
            from ..config import load

            cfg = load(a.config)
    run_recorder(a.out, ready_fd=a.ready_fd, transport=a.transport, channel=a.channel, side_path=a.side,
                 cfg=cfg, clock=a.clock, t0_ns=a.t0_ns, mode=a.mode, flush_interval_s=a.flush_interval,
                 config_text=text)
    return 0
