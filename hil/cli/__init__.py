"""`hil` command line: one module per subcommand (cantools style), each with add_parser(sub) and run(args).

Errors a user can act on (bad config, missing vcan, ...) are one line on stderr with exit status 2
(input) or 1 (environment/runtime); no traceback reaches the user for them.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import HilError

SUBCOMMANDS = ("simulate", "design", "examples", "run", "node", "bus", "trace", "dbc", "busload", "opcount", "recorder", "sweep",
               "twin")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The `hil` parser; `only`: just that subcommand's (its module alone is imported: `hil simulate` then
    skips the imports of sweep, twin, the runtime, ...)."""
    from .. import __version__

    p = argparse.ArgumentParser(prog="hil", description="Hardware-in-the-loop emulator for digital robot-arm controllers.")
    p.add_argument("--version", action="version", version=f"hil-emulator {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in SUBCOMMANDS if only is None else (only,):
        mod = importlib.import_module(f".{name}", __name__)
        mod.add_parser(sub)
    return p


def writable_dir(path, option: str = "--out"):
    """Create the output directory and check that files can be written there, before any work is done
    (a run must not end in a traceback, or a lost result, because its output directory is unusable)."""
    import os
    import tempfile
    from pathlib import Path

    from ..errors import ConfigError

    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".hil-write-test-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ConfigError(f"{option} {path}: cannot write there: {e.strerror or e}") from None
    return path


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # a subcommand first: only its parser (the same parse; `hil`, `hil --help`, `hil -x`: all of them)
    parser = build_parser(argv[0] if argv and argv[0] in SUBCOMMANDS else None)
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
