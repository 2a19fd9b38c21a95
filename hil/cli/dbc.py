"""hil dbc [-o FILE] [--config CONFIG]: the DBC file of the frame protocol, for any CAN tool.

Without --config: the default layout (the shipped hil/protocol/hil.dbc: 3 joints, CiA 402 sizes).
With --config: the layout a run of that config puts on the bus (bus.layout, field widths picked from
the config's resolutions), i.e. the DBC that decodes that run's trace.
"""

from __future__ import annotations

import sys
from pathlib import Path

from ..errors import HilError


def add_parser(sub) -> None:
    p = sub.add_parser("dbc", help="write the protocol's DBC file", description=__doc__)
    p.add_argument("-o", "--output", type=Path, default=None, help="file to write (default: stdout)")
    p.add_argument("--config", default=None, help="config YAML (or shipped example) whose layout to describe")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..protocol.dbc import dbc_text, default_layout  # noqa: PLC0415

    if args.config is not None:
        from .. import config as cfgmod  # noqa: PLC0415
        from ..recording.layouts import layout_for_config  # noqa: PLC0415

        layout = layout_for_config(cfgmod.load(args.config))
    else:
        layout = default_layout()
    text = dbc_text(layout)
    if args.output is None:
        sys.stdout.write(text)
        return 0
    try:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text)
    except OSError as e:
        raise HilError(f"{args.output}: cannot write: {e.strerror}") from None
    print(f"wrote {args.output} ({layout!r})")
    return 0
