"""Helpers shared by the review tools: percentiles, frame classification, frame names."""

from __future__ import annotations

import base64
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import HilError
from ..protocol.codec import COB_RPDO_BASE, COB_SYNC, COB_TIME, COB_TPDO_BASE, COMMAND, FEEDBACK, SYNC, TIME
from ..recording.reader import Trace

#: frame kinds that make up the per-tick timeline (heartbeats, EMCY, NMT are not part of it)
TIMELINE_KINDS = (SYNC, TIME, FEEDBACK, COMMAND)


class OutputError(HilError):
    """An output file or directory that cannot be written (one line naming it; exit status 2)."""

    exit_status = 2


def cannot_write(path, e: OSError) -> OutputError:
    what = e.strerror or str(e)
    where = e.filename if e.filename is not None else path
    return OutputError(f"{where}: cannot write: {what}" + (f" (output {path})" if str(where) != str(path) else ""))


def percentiles(values: Sequence[float] | np.ndarray, scale: float = 1.0) -> dict[str, Any]:
    """{"n", "p50", "p99", "max", "min", "mean"} of values * scale (None entries when there are none)."""
    a = np.asarray(values, dtype=float) * scale
    if a.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None, "min": None, "mean": None}
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "min": float(a.min()), "mean": float(a.mean())}


class FrameClassifier:
    """Kind and name of a frame id from the trace's layout (or the CANopen default ids without one)."""

    def __init__(self, trace: Trace) -> None:
        self.layout = trace.layout()
        self.by_id = dict(self.layout.by_id) if self.layout is not None else {}

    def kind(self, cob_id: int, extended: bool = False) -> str:
        if extended:
            return "other"
        spec = self.by_id.get(cob_id)
        if spec is not None:
            return spec.kind
        if self.layout is not None:
            return "other"
        if cob_id == COB_SYNC:
            return SYNC
        if cob_id == COB_TIME:
            return TIME
        base, node = cob_id & ~0x7F, cob_id & 0x7F
        if node and base in COB_TPDO_BASE:
            return FEEDBACK
        if node and base in COB_RPDO_BASE:
            return COMMAND
        return "other"

    def name(self, cob_id: int, extended: bool = False) -> str:
        if extended:
            return ""
        spec = self.by_id.get(cob_id)
        if spec is not None:
            return spec.name
        if cob_id == 0x000:
            return "NMT"
        if 0x701 <= cob_id <= 0x77F:
            return f"HB_{cob_id - 0x700}"
        return ""


def flag_count(v: Any) -> int:
    """A /timing flag as a count: True -> 1, an integer -> itself (a real-time run's `overrun` is the number
    of cycles skipped before this one), missing / False -> 0."""
    if v is None or v is False:
        return 0
    if v is True:
        return 1
    return max(0, int(v))


def missed_feedback(trace: Trace, topic: str) -> tuple[list[int], str] | None:
    """Per message of /timing/<loop> `topic`: 1 where the cycle's feedback was missed, and how that is known.

    "field": the channel's `missed_feedback` field (a flag or count); "inferred": a real-time trace's
    firmware cycle without a computation time (the firmware computes every cycle whose feedback set
    is complete and skips the others, so these are its feedback timeouts); None where neither applies
    (lockstep and simulate traces never miss feedback)."""
    msgs = trace.topic(topic)
    if any("missed_feedback" in p for _t, p in msgs):
        return [flag_count(p.get("missed_feedback")) for _t, p in msgs], "field"
    if topic.endswith("/firmware") and trace.metadata.get("run", {}).get("mode") == "realtime":
        return [0 if p.get("compute_ns") is not None else 1 for _t, p in msgs], "inferred"
    return None


def id_text(cob_id: int, extended: bool = False) -> str:
    return f"0x{cob_id:08X}" if extended else f"0x{cob_id:03X}"


def frame_data(payload: dict[str, Any]) -> bytes:
    return base64.b64decode(payload["data"])


def fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.{digits}g}"
    return str(v)


def fmt_stats(d: dict[str, Any], unit: str = "us", digits: int = 4) -> str:
    if not d or not d.get("n"):
        return "-"
    return f"p50 {fmt(d['p50'], digits)} / p99 {fmt(d['p99'], digits)} / max {fmt(d['max'], digits)} {unit}"
