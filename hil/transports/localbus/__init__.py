"""The embedded local bus: python-can plugin ``hil_local`` (`bus`), its hub (`hub`), the bytes between them (`wire`).

    bus = can.Bus(interface="hil_local", channel="hil0")   # or LocalBus("hil0", rx_queue=..., name=..., run_id=...)
    channel_nodes("hil0")                                  # who is on the channel, with per-node frame counts
    with HubProcess(unique_channel()) as hub: ...          # a private channel for one run
    python -m hil.transports.localbus hil0 -v              # a hub in the foreground (= `hil bus hil0 -v`)

Channel names, socket paths and `hub_running` are in `hil.transports` (re-exported here).
"""

from __future__ import annotations

from .. import check_channel, hub_running, list_channels, socket_path, unique_channel
from .bus import (
    DEFAULT_RX_QUEUE,
    RECORDER_RX_QUEUE,
    LocalBus,
    LocalMessage,
    channel_nodes,
    no_hub_message,
    program_name,
)
from .hub import Hub, HubProcess, run_hub
from .wire import NodeInfo

__all__ = [
    "DEFAULT_RX_QUEUE",
    "RECORDER_RX_QUEUE",
    "Hub",
    "HubProcess",
    "LocalBus",
    "LocalMessage",
    "NodeInfo",
    "channel_nodes",
    "check_channel",
    "hub_running",
    "list_channels",
    "no_hub_message",
    "program_name",
    "run_hub",
    "socket_path",
    "unique_channel",
]
