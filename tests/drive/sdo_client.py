"""A minimal CiA 301 SDO client and NMT helpers for driving a `Drive` in virtual time (tests only).

Written from the CiA 301 frame formats, independently of hil.drive, so the tests check the server's
bytes rather than reuse its code.
"""

from __future__ import annotations

import can

from hil.protocol import NMT_START, Layout

LAYOUT = Layout.build(3)


class Aborted(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = code


def frame(cob_id: int, data: bytes | list[int]) -> can.Message:
    return can.Message(arbitration_id=cob_id, data=bytes(data), is_extended_id=False)


def _exchange(drive, t: int, req: bytes) -> bytes:
    out = [m for m in drive.on_frame(t, frame(0x600 + drive.node, req)) if m.arbitration_id == 0x580 + drive.node]
    assert len(out) == 1, f"expected one SDO response, got {out}"
    resp = bytes(out[0].data)
    assert len(resp) == 8
    if resp[0] == 0x80:
        raise Aborted(int.from_bytes(resp[4:8], "little"))
    return resp


def upload(drive, t: int, index: int, sub: int = 0, *, bad_toggle: bool = False) -> bytes:
    head = bytes([index & 0xFF, index >> 8, sub])
    resp = _exchange(drive, t, bytes([0x40]) + head + bytes(4))
    assert resp[0] >> 5 == 2 and resp[1:4] == head
    if resp[0] & 0x02:  # expedited
        n = 4 - ((resp[0] >> 2) & 3) if resp[0] & 0x01 else 4
        return resp[4:4 + n]
    size = int.from_bytes(resp[4:8], "little")
    data, toggle = b"", 0
    while True:
        resp = _exchange(drive, t, bytes([0x60 | (toggle ^ bad_toggle) << 4]) + bytes(7))
        assert resp[0] >> 5 == 0 and (resp[0] >> 4) & 1 == toggle
        n = 7 - ((resp[0] >> 1) & 7)
        data += resp[1:1 + n]
        toggle ^= 1
        if resp[0] & 0x01:
            break
    assert len(data) == size
    return data


def download(drive, t: int, index: int, sub: int, data: bytes, *, segmented: bool = False) -> None:
    head = bytes([index & 0xFF, index >> 8, sub])
    if not segmented:
        assert 1 <= len(data) <= 4
        resp = _exchange(drive, t, bytes([0x23 | (4 - len(data)) << 2]) + head + data.ljust(4, b"\0"))
        assert resp[0] == 0x60 and resp[1:4] == head
        return
    resp = _exchange(drive, t, bytes([0x21]) + head + len(data).to_bytes(4, "little"))
    assert resp[0] == 0x60
    toggle = 0
    for k in range(0, len(data), 7):
        chunk = data[k:k + 7]
        last = k + 7 >= len(data)
        resp = _exchange(drive, t, bytes([toggle << 4 | (7 - len(chunk)) << 1 | last]) + chunk.ljust(7, b"\0"))
        assert resp[0] == 0x20 | toggle << 4
        toggle ^= 1


def read_u(drive, t: int, index: int, sub: int = 0, signed: bool = False) -> int:
    return int.from_bytes(upload(drive, t, index, sub), "little", signed=signed)


def write_u(drive, t: int, index: int, sub: int, value: int, size: int) -> None:
    download(drive, t, index, sub, value.to_bytes(size, "little", signed=value < 0))


def nmt(drive, t: int, command: int = NMT_START) -> list[can.Message]:
    return drive.on_frame(t, LAYOUT.encode_nmt(command, drive.node))


def zero_torque_after_last_sync(d, layout, command: list[int], period: int, is_zero) -> tuple[int | None, int]:
    """Five SYNC periods of `command` to an enabled drive, then silence, the drive polled every T/4:
    (the first poll instant at which is_zero(d) holds, or None; the last SYNC's instant)."""
    t = 10 * period
    for _ in range(5):
        d.on_frame(t, layout.encode_sync(0))
        d.on_frame(t + 1000, layout.encode_command(command)[0])
        t += period
    last_sync = t - period
    for k in range(1, 12):
        now = last_sync + k * period // 4
        d.on_time(now)
        if is_zero(d):
            return now, last_sync
    return None, last_sync
