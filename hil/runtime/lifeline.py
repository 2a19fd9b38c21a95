"""Children that die with their launcher.

`hil run` starts the hub, the recorder and the two nodes with HIL_PARENT_PID=<its pid> in their
environment; each calls `hold()` first thing (`python -m hil`, the hub's and the recorder's mains), which asks the kernel to SIGTERM it when its parent
dies (prctl PR_SET_PDEATHSIG) and then checks, race-free, that the parent it was started by is still
its parent (if the launcher died between fork and prctl, the child is already orphaned: it exits).
SIGTERM, not SIGKILL: the nodes then save their logs and the recorder finalizes its trace.
"""

from __future__ import annotations

import os
import signal
import sys

ENV = "HIL_PARENT_PID"
PR_SET_PDEATHSIG = 1


def hold() -> None:
    expected = os.environ.pop(ENV, None)  # popped: a grandchild must not check against our parent
    if not expected or not sys.platform.startswith("linux"):
        return
    import ctypes  # noqa: PLC0415  (here: every `python -m hil` runs hold(), few of them under `hil run`)
    import ctypes.util  # noqa: PLC0415

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return  # best effort: the launcher still stops its children on every path it survives
    if os.getppid() != int(expected):
        os._exit(143)  # the launcher died before we could attach: nobody would ever stop us
