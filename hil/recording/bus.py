"""Opening a bus for the recorder and `hil trace replay`: the project's transport selector if it is
installed (`hil.transports.select.open_bus`), else python-can directly (`can.Bus(interface=..., channel=...)`)."""

from __future__ import annotations

import importlib

import can

from ..errors import HilError


class BusOpenError(HilError):
    """The bus could not be opened (missing interface, no such channel, no permission...)."""


def open_bus(transport: str, channel: str | None, **kwargs) -> can.BusABC:
    try:
        select = importlib.import_module("hil.transports.select")
    except ModuleNotFoundError as e:
        if e.name not in ("hil.transports", "hil.transports.select"):
            raise
        select = None
    try:
        if select is not None and hasattr(select, "open_bus"):
            return select.open_bus(transport, channel, **kwargs)
        return can.Bus(interface=transport, channel=channel, **kwargs)
    except HilError:
        raise
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as e:
        raise BusOpenError(f"cannot open the bus (transport {transport!r}, channel {channel!r}): {e}") from None
