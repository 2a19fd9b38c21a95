"""hil dbc [-o FILE] [--config CONFIG | --layout L --joints N ...] [--write]: the DBC file of the frame
protocol, for any CAN tool.

Without --config or --layout: the default layout (the shipped hil/protocol/hil.dbc: 3 joints, CiA 402
sizes; `--write` regenerates that file). With --config: the layout a run of that config puts on the bus
(bus.layout, field widths picked from the config's resolutions), i.e. the DBC that decodes that run's
trace. With --layout/--joints/--*-bits: any layout.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import ConfigError, HilError


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..protocol.layout import LAYOUTS

    p.add_argument("-o", "--output", type=Path, default=None, help="file to write (default: stdout)")
    p.add_argument("--config", default=None, help="config YAML (or shipped example) whose layout to describe")
    p.add_argument("--layout", choices=LAYOUTS, default=None, help="a layout by name (default: the shipped one)")
    p.add_argument("--joints", type=int, default=None)
    p.add_argument("--pos-bits", type=int)
    p.add_argument("--vel-bits", type=int)
    p.add_argument("--torque-bits", type=int)
    p.add_argument("--write", action="store_true", help="regenerate the shipped hil/protocol/hil.dbc")


def add_parser(sub) -> None:
    p = sub.add_parser("dbc", help="write the protocol's DBC file", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    add_arguments(p)
    p.set_defaults(func=run)


def _layout(args):
    from ..protocol.codec import CodecError
    from ..protocol.dbc import DEFAULT_LAYOUT, default_layout
    from ..protocol.layout import Layout

    explicit = {k: getattr(args, k) for k in ("pos_bits", "vel_bits", "torque_bits") if getattr(args, k) is not None}
    if args.config is not None:
        if args.layout or args.joints or explicit or args.write:
            raise ConfigError("--config: give either a config or --layout/--joints/--*-bits/--write, not both")
        from .. import config as cfgmod
        from ..recording.layouts import layout_for_config

        return layout_for_config(cfgmod.load(args.config))
    if args.write and (args.layout or args.joints or explicit):
        raise ConfigError("--write regenerates the shipped default layout only; use -o for others")
    if args.layout is None and args.joints is None and not explicit:
        return default_layout()
    cfg = {"layout": args.layout or DEFAULT_LAYOUT["layout"], "n_joints": args.joints or DEFAULT_LAYOUT["n_joints"],
           **explicit}  # fmt: skip
    try:
        return Layout.from_config(cfg)
    except CodecError as e:
        raise ConfigError(f"--layout {cfg['layout']}: {e}") from None


def run(args) -> int:
    from ..protocol.dbc import DBC_PATH, dbc_text

    layout = _layout(args)
    text = dbc_text(layout)
    path = DBC_PATH if args.write else args.output
    if path is None:
        sys.stdout.write(text)
        return 0
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as e:
        raise HilError(f"{path}: cannot write: {e.strerror}") from None
    print(f"wrote {path} ({layout!r})", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`hil dbc ...` alone (tests, and `python -m hil.cli.dbc --write` to regenerate the shipped file)."""
    p = argparse.ArgumentParser(prog="hil dbc", description=__doc__)
    add_arguments(p)
    try:
        return run(p.parse_args(argv))
    except HilError as e:
        print(f"hil: error: {e}", file=sys.stderr)
        return e.exit_status


if __name__ == "__main__":
    raise SystemExit(main())
