"""A FirmwareNode on one end of a python-can virtual bus and the test as the plant on the other."""

from __future__ import annotations

import contextlib
import uuid
from collections.abc import Iterator
from pathlib import Path

import can

from hil.config import RunConfig
from hil.runtime import common
from hil.runtime.firmware_node import FirmwareNode


@contextlib.contextmanager
def firmware_and_plant_bus(cfg: RunConfig, tmp_path: Path, mode: str = "realtime") -> Iterator[tuple[FirmwareNode, can.BusABC, object]]:
    """(the node, the plant's bus handle, the layout); both handles shut down at the end."""
    channel = f"fwnode-{uuid.uuid4().hex[:8]}"
    fw_bus = can.Bus(interface="virtual", channel=channel)
    plant_bus = can.Bus(interface="virtual", channel=channel)
    try:
        yield FirmwareNode(cfg, fw_bus, mode, tmp_path), plant_bus, common.layout_of(cfg)
    finally:
        fw_bus.shutdown()
        plant_bus.shutdown()
