"""The master side of the drive bring-up, as frames: what our firmware sends to configure and enable a drive.

Pure (no bus, no clock): the firmware node sends each request, waits for the drive's SDO response
(0x580+n) with a timeout of its own and passes it to `check_sdo_response`, which raises a one-line
HilError naming the drive, the object and the abort reason. The whole sequence per drive:

    for req in configure_requests(layout, node, master_id=..., heartbeat_ms=..., sync_period_us=...):
        send(req); check_sdo_response(wait_for(0x580 + node), req)      # in NMT pre-operational
    send(layout.encode_nmt(NMT_START, node))                           # (or once, node 0 = all)
    for req in enable_requests(layout, node):                          # shutdown, switch on, enable
        send(req); check_sdo_response(wait_for(0x580 + node), req)
    # then SYNC; the drive answers with TPDO1 (position, velocity) at every SYNC and applies RPDO1

The multi-axis drive of the packed / fd layouts (one node, axis a at 0x6000 + 0x800 * a) gets the same
sequence with `axes=layout.n_joints`, preceded by `mapping_requests` (the layout's PDO mapping written
over SDO on classic frames, as a master configures a drive whose defaults it does not trust; in the fd
layout the PDOs themselves are CAN FD frames):

    for req in mapping_requests(layout, 1) + configure_requests(layout, 1, ..., axes=n, rpdos=k): ...
    send(layout.encode_nmt(NMT_START))
    for req in enable_requests(layout, 1, axes=n): ...                 # every axis to OPERATION ENABLED
"""

from __future__ import annotations

import can

from ..errors import HilError
from ..protocol import Layout
from ..protocol.codec import COB_SDO_TX_BASE
from .drive import MODE_CST
from .eds import AXIS_OFFSET, PDO_INVALID, default_mappings

#: controlwords from SWITCH ON DISABLED to OPERATION ENABLED: shutdown, switch on, enable operation
ENABLE_CONTROLWORDS = (0x0006, 0x0007, 0x000F)
CW_QUICK_STOP = 0x0002
CW_FAULT_RESET = 0x0080

ABORT_TEXT = {
    0x05030000: "toggle bit not alternated",
    0x05040001: "command specifier not valid",
    0x06010001: "attempt to read a write-only object",
    0x06010002: "attempt to write a read-only object",
    0x06020000: "object does not exist",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "mapped objects exceed the PDO length",
    0x06070010: "data type length mismatch",
    0x06090011: "subindex does not exist",
    0x06090030: "value range exceeded",
    0x08000022: "not possible in the present device state",
}


def sdo_write(layout: Layout, node: int, index: int, sub: int, value: int, size: int) -> can.Message:
    """Expedited SDO download request: `size` (1, 2 or 4) bytes of integer `value` into index:sub."""
    if size not in (1, 2, 4):
        raise HilError(f"sdo_write 0x{index:04X}:{sub}: size {size} is not 1, 2 or 4 bytes")
    data = value.to_bytes(size, "little", signed=value < 0)
    head = bytes([0x23 | (4 - size) << 2, index & 0xFF, index >> 8, sub])
    return layout.encode_sdo_request(node, head + data.ljust(4, b"\0"))


def sdo_read(layout: Layout, node: int, index: int, sub: int = 0) -> can.Message:
    """SDO upload request of index:sub (the answer is expedited for objects up to 4 bytes)."""
    return layout.encode_sdo_request(node, bytes([0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0]))


def check_sdo_response(msg: can.Message, request: can.Message) -> int | None:
    """Check the drive's answer to `request`; returns the value of an expedited upload (else None).

    Raises HilError (one line) for an abort, an answer to another object, or a frame that is not the
    response of the requested drive.
    """
    node = request.arbitration_id & 0x7F
    req = bytes(request.data)
    index, sub = req[1] | req[2] << 8, req[3]
    where = f"drive {node}: SDO {'read' if req[0] >> 5 == 2 else 'write'} of 0x{index:04X}:{sub}"
    data = bytes(msg.data)
    if msg.arbitration_id != COB_SDO_TX_BASE + node or len(data) != 8:
        raise HilError(f"{where}: got frame 0x{msg.arbitration_id:03X} with {len(data)} bytes, not its SDO response")
    if (data[1] | data[2] << 8, data[3]) != (index, sub):
        raise HilError(f"{where}: the response is for 0x{data[1] | data[2] << 8:04X}:{data[3]}")
    if data[0] == 0x80:
        code = int.from_bytes(data[4:8], "little")
        raise HilError(f"{where}: aborted with 0x{code:08X} ({ABORT_TEXT.get(code, 'see CiA 301 table 22')})")
    scs = data[0] >> 5
    if req[0] >> 5 == 1:
        if data[0] != 0x60:
            raise HilError(f"{where}: unexpected response 0x{data[0]:02X}")
        return None
    if scs != 2 or not data[0] & 0x02:
        raise HilError(f"{where}: expected an expedited upload response, got 0x{data[0]:02X}")
    n = 4 - ((data[0] >> 2) & 3) if data[0] & 0x01 else 4
    return int.from_bytes(data[4:4 + n], "little")


def configure_requests(layout: Layout, node: int, *, master_id: int | None = None, heartbeat_ms: int = 0,
                       sync_period_us: int = 0, sync_watchdog_periods: int = 0, rpdo_synchronous: bool = False,
                       rpdo_timeout_ms: int = 0, producer_heartbeat_ms: int | None = None, axes: int = 1,
                       rpdos: int = 1) -> list[can.Message]:
    """SDO writes (in pre-operational) that set a drive up for a run.

    master_id / heartbeat_ms: the drive watches the master's heartbeat (0x1016); sync_period_us and
    sync_watchdog_periods: the SYNC watchdog (0x1006, 0x2002); rpdo_synchronous: the torque takes effect
    at the next SYNC (RPDO1 transmission type 1) instead of on receipt (255); rpdo_timeout_ms: RPDO1
    deadline (0x1400:5); producer_heartbeat_ms: the drive's heartbeat period (0x1017). 0 = off.
    axes: the mode of operation of every axis (0x6060 + 0x800 * a); rpdos: the transmission type of
    RPDO1..rpdos (a multi-axis drive may take its torques in several RPDOs).
    """
    reqs = []
    if producer_heartbeat_ms is not None:
        reqs.append(sdo_write(layout, node, 0x1017, 0, producer_heartbeat_ms, 2))
    if master_id is not None:
        reqs.append(sdo_write(layout, node, 0x1016, 1, master_id << 16 | heartbeat_ms, 4))
    reqs.append(sdo_write(layout, node, 0x1006, 0, sync_period_us, 4))
    reqs.append(sdo_write(layout, node, 0x2002, 0, sync_watchdog_periods, 1))
    for i in range(rpdos):
        reqs.append(sdo_write(layout, node, 0x1400 + i, 2, 1 if rpdo_synchronous else 255, 1))
    reqs.append(sdo_write(layout, node, 0x1400, 5, rpdo_timeout_ms, 2))
    for a in range(axes):
        reqs.append(sdo_write(layout, node, 0x6060 + AXIS_OFFSET * a, 0, MODE_CST, 1))
    return reqs


def mapping_requests(layout: Layout, node: int = 1) -> list[can.Message]:
    """SDO writes (in pre-operational) of the layout's PDO mapping into a multi-axis drive: per PDO the
    CiA 301 sequence: COB-ID invalid (bit 31), mapping count 0, the entries, the count, COB-ID valid."""
    reqs = []
    for (rx, number), (cob, entries) in sorted(default_mappings(layout, node).items()):
        comm = (0x1400 if rx else 0x1800) + number - 1
        mapping = comm + 0x200
        reqs.append(sdo_write(layout, node, comm, 1, PDO_INVALID | cob, 4))
        reqs.append(sdo_write(layout, node, mapping, 0, 0, 1))
        for s, e in enumerate(entries, 1):
            reqs.append(sdo_write(layout, node, mapping, s, e, 4))
        reqs.append(sdo_write(layout, node, mapping, 0, len(entries), 1))
        reqs.append(sdo_write(layout, node, comm, 1, cob, 4))
    return reqs


def enable_requests(layout: Layout, node: int, axes: int = 1) -> list[can.Message]:
    """Controlword writes from SWITCH ON DISABLED to OPERATION ENABLED (shutdown, switch on, enable), axis
    by axis (0x6040 + 0x800 * a)."""
    return [sdo_write(layout, node, 0x6040 + AXIS_OFFSET * a, 0, cw, 2) for a in range(axes)
            for cw in ENABLE_CONTROLWORDS]
