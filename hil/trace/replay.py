"""`hil trace replay`: put a trace's frames back on a bus at their recorded timing (python-can MessageSync).

The frames go out in recorded order, each at (its log_time - the first frame's) / speed after the start
(`time="stamp"` uses the bus receive stamps instead). Gaps longer than `skip` seconds are shortened to
`skip`. Frames of one instant (a lockstep trace has several per log_time) are sent back to back. Use
it to drive a third-party tool (a CAN analyser, a DBC decoder, a real drive) with a recorded run.
"""

from __future__ import annotations

from collections.abc import Callable

import can

from ..recording.reader import Trace


def replay(trace: Trace, bus: can.BusABC, *, speed: float = 1.0, skip: float = 60.0, time: str = "log",
           on_sent: Callable[[can.Message], None] | None = None) -> int:  # fmt: skip
    """Send every frame of `trace` on `bus` at its recorded timing; returns the number of frames sent."""
    if not speed > 0:
        raise ValueError(f"speed must be positive, got {speed}")
    msgs = trace.frames(time=time)
    for m in msgs:
        m.timestamp = m.timestamp / speed
        m.channel = None
        m.is_rx = False
    n = 0
    for m in can.MessageSync(msgs, timestamps=True, skip=skip):
        bus.send(m)
        n += 1
        if on_sent is not None:
            on_sent(m)
    return n
