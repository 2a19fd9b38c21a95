"""hil-emulator runtime: protocol, transports, clocks, scheduling, launching, recording, CLI."""

__version__ = "0.1.0"
