"""A bus node run as a separate process by the transport tests (not a test module).

    python tests/transports/busnode.py --transport local --channel CH --id 0x101 --count N --expect M
        [--mode interleave|send-first] [--slow-every K] [--fd] [--ext] [--rx-queue N] [--abrupt]

Protocol on stdin/stdout: opens the bus, prints READY, waits for a GO line, then sends `count` frames
(id, data = u32 counter + u32 id) and receives until `expect` frames came in (`interleave`: polls for
frames between sends; `send-first`: sends everything before reading anything). Then prints one JSON
line: {"got": [[seq, id, counter], ...], "blocked": n, "rx_dropped": n} and exits. `--slow-every K` makes
the receiver slow (a short pause every K frames); nothing is asserted on time. `--abrupt` exits without
closing the bus (no BYE: the kernel closes the socket, with the frames it did not read still queued).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import can  # noqa: E402

from hil.transports.select import open_bus  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--transport", default="local")
    p.add_argument("--channel", required=True)
    p.add_argument("--id", type=lambda s: int(s, 0), default=0x100)
    p.add_argument("--count", type=int, default=0)
    p.add_argument("--expect", type=int, default=0)
    p.add_argument("--mode", choices=("interleave", "send-first"), default="interleave")
    p.add_argument("--slow-every", type=int, default=0)
    p.add_argument("--fd", action="store_true")
    p.add_argument("--ext", action="store_true")
    p.add_argument("--rx-queue", type=int, default=None)
    p.add_argument("--abrupt", action="store_true")
    a = p.parse_args()
    kw = {"fd": True} if a.transport in ("socketcan", "local") else {}
    if a.rx_queue is not None:
        kw["rx_queue"] = a.rx_queue
    bus = open_bus(a.transport, a.channel, **kw)
    print("READY", flush=True)
    if sys.stdin.readline().strip() != "GO":
        return 3
    got: list[list[int]] = []

    def take(msg: can.Message) -> None:
        counter = int.from_bytes(msg.data[:4], "little")
        got.append([getattr(msg, "seq", 0), msg.arbitration_id, counter])
        if a.slow_every and len(got) % a.slow_every == 0:
            time.sleep(0.002)

    for i in range(a.count):
        data = i.to_bytes(4, "little") + a.id.to_bytes(4, "little")
        if a.fd:
            data = data + bytes(56)
        bus.send(can.Message(arbitration_id=a.id, is_extended_id=a.ext, is_fd=a.fd, bitrate_switch=a.fd, data=data))
        if a.mode == "interleave":
            while (m := bus.recv(0)) is not None:
                take(m)
    while len(got) < a.expect:
        m = bus.recv(60.0)
        if m is None:
            break
        take(m)
    print(json.dumps({"got": got, "blocked": getattr(bus, "blocked_sends", -1),
                      "rx_dropped": getattr(bus, "rx_dropped", -1)}), flush=True)
    if a.abrupt:
        os._exit(0)
    bus.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
