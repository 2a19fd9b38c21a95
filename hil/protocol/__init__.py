"""The frame protocol, defined once: layouts (frame lists), codec, DBC export, bus-load calculator.

    from hil.protocol import Layout
    lo = Layout.build(3, "cia402")            # or Layout.from_config({"layout": "packed", ...}, n_joints=3)
    msgs = lo.encode_feedback(pos_counts, vel_counts)
    rec = lo.decode(msg)                      # Record(kind, node, values, spec)

See `hil.protocol.layout` for the frame lists and byte layouts, `hil.protocol.busload` for bus load,
`hil.protocol.dbc` for the DBC file (the default layout's is shipped as hil/protocol/hil.dbc).
"""

from .codec import (
    COMMAND,
    EMCY,
    FEEDBACK,
    HEARTBEAT,
    NMT_OPERATIONAL,
    SYNC,
    TIME,
    CodecError,
    FieldSpec,
    FrameSpec,
    Record,
    Scaling,
    UnknownFrameError,
)
from .layout import LAYOUTS, Collector, Layout, pick_widths, signed_bits

__all__ = [
    "COMMAND",
    "EMCY",
    "FEEDBACK",
    "HEARTBEAT",
    "LAYOUTS",
    "NMT_OPERATIONAL",
    "SYNC",
    "TIME",
    "CodecError",
    "Collector",
    "FieldSpec",
    "FrameSpec",
    "Layout",
    "Record",
    "Scaling",
    "UnknownFrameError",
    "pick_widths",
    "signed_bits",
]
