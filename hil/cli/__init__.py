"""`hil` command line: one module per subcommand (cantools style), each with add_parser(sub) and run(args).

Errors a user can act on (bad config, missing vcan, ...) are one line on stderr with exit status 2
(input) or 1 (environment/runtime); no traceback reaches the user for them.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import HilError

SUBCOMMANDS = ("simulate", "design", "examples", "run", "node", "bus", "trace", "dbc", "sweep", "twin")


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    p = argparse.ArgumentParser(prog="hil", description="Hardware-in-the-loop emulator for digital robot-arm controllers.")
    p.add_argument("--version", action="version", version=f"hil-emulator {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in SUBCOMMANDS:
        mod = importlib.import_module(f".{name}", __name__)
        mod.add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except HilError as e:
        print(f"hil: error: {e}", file=sys.stderr)
        return e.exit_status
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
