"""Opening a bus for the recorder and `hil trace replay`, through the project's transport selector."""

from __future__ import annotations

import can

from ..errors import HilError
from ..transports.select import open_bus as _open_bus


class BusOpenError(HilError):
    """The bus could not be opened (missing interface, no such channel, no permission...)."""


def open_bus(transport: str, channel: str | None, **kwargs) -> can.BusABC:
    try:
        return _open_bus(transport, channel, **kwargs)
    except HilError:
        raise
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError) as e:
        raise BusOpenError(f"cannot open the bus (transport {transport!r}, channel {channel!r}): {e}") from None
