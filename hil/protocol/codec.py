"""Frame codec primitives: field and frame descriptions, compiled packers, decoded records, scaling.

This module is the single place where bytes on the bus are produced and read. The frame *lists*
(which frames a layout has, and where each field sits) live in `hil.protocol.layout`; the DBC file
(`hil.protocol.dbc`) and the bus-load calculator (`hil.protocol.busload`) are generated from the same
`FrameSpec` objects, so the three cannot drift apart.

Conventions
-----------
- Every field is an integer, little endian ("Intel", as CANopen), LSB-first bit numbering:
  a field with ``start`` s and ``bits`` b occupies bits s .. s+b-1 of
  ``int.from_bytes(data, "little")``. That is exactly DBC ``s|b@1``.
- Signed fields are two's complement. Values outside a field's range raise `CodecError`
  naming the frame and field; nothing wraps or rounds silently.
- Byte-aligned 8/16/32/64-bit fields are packed with one precompiled `struct.Struct`
  (about 0.1 us); any other width goes through Python integer shifts (about 1 us per frame).
"""

from __future__ import annotations

import math
import operator
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

# --- CANopen (CiA 301) / CiA 402 constants -------------------------------------------------------

DEFAULT_BITRATE = 1_000_000  # bit/s: classic CAN's usual rate, the default of every layout and tool here

COB_SYNC = 0x080
COB_TIME = 0x100
COB_EMCY_BASE = 0x080  # + node id
COB_TPDO_BASE = (0x180, 0x280, 0x380, 0x480)  # TPDO1..4, + node id
COB_RPDO_BASE = (0x200, 0x300, 0x400, 0x500)  # RPDO1..4, + node id
COB_HEARTBEAT_BASE = 0x700  # + node id
COB_NMT = 0x000  # NMT module control: 2 bytes, command specifier + node id (0 = all nodes)
COB_SDO_TX_BASE = 0x580  # SDO server -> client (the drive's responses), + node id
COB_SDO_RX_BASE = 0x600  # SDO client -> server (the master's requests), + node id

#: NMT commands (byte 0 of the NMT frame, CiA 301 7.2.8.3.1)
NMT_START = 0x01
NMT_STOP = 0x02
NMT_ENTER_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
NMT_COMMAND_NAMES = {
    NMT_START: "Start remote node",
    NMT_STOP: "Stop remote node",
    NMT_ENTER_PRE_OPERATIONAL: "Enter pre-operational",
    NMT_RESET_NODE: "Reset node",
    NMT_RESET_COMMUNICATION: "Reset communication",
}
NMT_ALL_NODES = 0
MAX_NODE_ID = 127
MASTER_NODE_ID = 127  # the NMT master's (our firmware's) own node id: its heartbeat is 0x77F (drives consume it)

#: NMT states (the heartbeat's byte, CiA 301 7.2.8.3.2)
NMT_BOOT_UP = 0x00
NMT_STOPPED = 0x04
NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F
NMT_STATE_NAMES = {
    NMT_BOOT_UP: "Boot-up",
    NMT_STOPPED: "Stopped",
    NMT_OPERATIONAL: "Operational",
    NMT_PRE_OPERATIONAL: "Pre-operational",
}

#: CiA 402 objects the PDO fields stand for (documentation, DBC comments)
OBJ_POSITION_ACTUAL = "0x6064"
OBJ_VELOCITY_ACTUAL = "0x606C"
OBJ_TARGET_TORQUE = "0x6071"

#: valid CAN FD payload lengths (DLC 0..15)
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

#: frame kinds
SYNC = "sync"
TIME = "time"
FEEDBACK = "feedback"  # TPDO: drive -> firmware, position / velocity actual values
COMMAND = "command"  # RPDO: firmware -> drive, target torque
HEARTBEAT = "heartbeat"
EMCY = "emcy"
NMT = "nmt"  # NMT module control from the master (0x000)
SDO = "sdo"  # SDO requests (0x600+n) and responses (0x580+n)
KINDS = (SYNC, TIME, FEEDBACK, COMMAND, HEARTBEAT, EMCY, NMT, SDO)

#: field quantities carrying joint data
POS = "pos"
VEL = "vel"
TORQUE = "torque"


def encode_master_heartbeat(state: int, node: int = MASTER_NODE_ID):
    """The NMT master's own heartbeat (0x700 + its node id, one byte: its NMT state, CiA 301 7.2.8.3.2.2).
    Not a frame of a layout (a layout's heartbeats are its drive nodes'), so it is built here, once."""
    import can

    if state not in NMT_STATE_NAMES:
        known = ", ".join(f"0x{c:02X} {n}" for c, n in NMT_STATE_NAMES.items())
        raise CodecError(f"master heartbeat (0x{COB_HEARTBEAT_BASE + MASTER_NODE_ID:03X}): state {state!r} is not an "
                         f"NMT state ({known})")  # fmt: skip
    if isinstance(node, bool) or not isinstance(node, int) or not 1 <= node <= MAX_NODE_ID:
        raise CodecError(f"master heartbeat: node {node!r} is not a node id in 1..127")
    return can.Message(arbitration_id=COB_HEARTBEAT_BASE + node, data=bytes([state]), is_extended_id=False)


class CodecError(ValueError):
    """A value or frame that the layout cannot encode or decode (message names the frame and field)."""


class UnknownFrameError(CodecError):
    """A frame whose identifier is not part of the layout."""


def fd_length(n_bytes: int) -> int:
    """Smallest valid CAN FD payload length >= n_bytes."""
    for length in FD_LENGTHS:
        if length >= n_bytes:
            return length
    raise CodecError(f"{n_bytes} bytes do not fit in one CAN FD frame (at most 64)")


def int_type_name(bits: int, signed: bool) -> str:
    return f"{'INT' if signed else 'UNSIGNED'}{bits}"


# --- descriptions ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class FieldSpec:
    """One integer signal inside a frame."""

    name: str  # signal name, as in the DBC (e.g. "pos_2")
    quantity: str  # "pos" | "vel" | "torque" | "counter" | "t_ns" | "nmt_state" | "error_code" | ...
    joint: int  # 0-based joint index, -1 when the field is not joint data
    start: int  # LSB bit offset in the little-endian payload
    bits: int
    signed: bool
    unit: str = ""
    comment: str = ""

    @property
    def minimum(self) -> int:
        return -(1 << (self.bits - 1)) if self.signed else 0

    @property
    def maximum(self) -> int:
        return (1 << (self.bits - 1)) - 1 if self.signed else (1 << self.bits) - 1

    @property
    def type_name(self) -> str:
        return int_type_name(self.bits, self.signed)


@dataclass(frozen=True)
class FrameSpec:
    """One CAN frame of a layout (standard 11-bit identifier)."""

    name: str  # e.g. "TPDO1_2"
    kind: str  # one of KINDS
    cob_id: int
    node: int  # CANopen node id (0 for SYNC / TIME, which the firmware produces)
    length: int  # payload bytes (for FD frames a valid FD length)
    fd: bool
    fields: tuple[FieldSpec, ...]
    sender: str  # "FIRMWARE" or "DRIVE_<node>"
    comment: str = ""
    packer: _Packer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not 0 <= self.cob_id <= 0x7FF:
            raise CodecError(f"frame {self.name}: COB-ID 0x{self.cob_id:X} is not an 11-bit identifier")
        limit = 64 if self.fd else 8
        if self.length > limit or (self.fd and self.length not in FD_LENGTHS):
            raise CodecError(f"frame {self.name}: {self.length} bytes is not a valid {'FD ' if self.fd else ''}length")
        end = 0
        for f in sorted(self.fields, key=lambda f: f.start):
            if f.start < end:
                raise CodecError(f"frame {self.name}: field {f.name} overlaps the previous field")
            if not 1 <= f.bits <= 64:
                raise CodecError(f"frame {self.name}: field {f.name} has {f.bits} bits (1..64 allowed)")
            end = f.start + f.bits
        if end > 8 * self.length:
            raise CodecError(f"frame {self.name}: fields need {end} bits, the frame has {8 * self.length}")
        object.__setattr__(self, "packer", _Packer(self))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def describe(self) -> str:
        """One line: id, name, length and the byte layout of every field."""
        parts = []
        for f in self.fields:
            if f.start % 8 == 0 and f.bits % 8 == 0:
                lo, hi = f.start // 8, (f.start + f.bits) // 8 - 1
                where = f"byte {lo}" if lo == hi else f"bytes {lo}-{hi}"
            else:
                where = f"bits {f.start}-{f.start + f.bits - 1}"
            parts.append(f"{f.name} {f.type_name} ({where})")
        kind = "FD+BRS" if self.fd else "CAN"
        return f"0x{self.cob_id:03X} {self.name:<9} {kind:<6} {self.length:>2} B: " + ", ".join(parts)


# --- packing -----------------------------------------------------------------------------------------

_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}


class _Packer:
    """Compiled encoder/decoder of one FrameSpec (values in field order)."""

    __slots__ = ("spec", "struct", "pack", "unpack", "_bitfields", "length", "_dtype")

    def __init__(self, spec: FrameSpec) -> None:
        self.spec = spec
        self.length = spec.length
        self.struct: struct.Struct | None = None
        self._dtype = None
        fmt = self._struct_format(spec)
        if fmt is not None:
            self.struct = struct.Struct(fmt)
            self.pack = self._pack_struct
            self.unpack = self._unpack_struct
        else:
            self._bitfields = tuple(
                (f.start, (1 << f.bits) - 1, f.minimum, f.maximum, (1 << (f.bits - 1)) if f.signed else 0, 1 << f.bits)
                for f in spec.fields
            )
            self.pack = self._pack_bits
            self.unpack = self._unpack_bits

    @staticmethod
    def _struct_format(spec: FrameSpec) -> str | None:
        fmt = "<"
        pos = 0
        for f in spec.fields:  # fields must be in ascending, byte-aligned order with struct widths
            code = _STRUCT_CODES.get((f.bits, f.signed))
            if code is None or f.start % 8 or f.start < pos:
                return None
            if f.start > pos:
                fmt += f"{(f.start - pos) // 8}x"
            fmt += code
            pos = f.start + f.bits
        if pos < 8 * spec.length:
            fmt += f"{(8 * spec.length - pos) // 8}x"
        return fmt

    # struct path
    def _pack_struct(self, values: Sequence[int]) -> bytes:
        try:
            return self.struct.pack(*values)
        except struct.error:
            self._raise_for(values)
            raise

    def _unpack_struct(self, data: bytes | bytearray) -> tuple[int, ...]:
        return self.struct.unpack(data)

    # bit-field path
    def _pack_bits(self, values: Sequence[int]) -> bytes:
        if len(values) != len(self._bitfields):
            self._raise_for(values)
        acc = 0
        index = operator.index
        for (start, mask, lo, hi, _sign, _span), v in zip(self._bitfields, values):
            try:
                v = index(v)
            except TypeError:
                self._raise_for(values)
            if v < lo or v > hi:
                self._raise_for(values)
            acc |= (v & mask) << start
        return acc.to_bytes(self.length, "little")

    def _unpack_bits(self, data: bytes | bytearray) -> tuple[int, ...]:
        acc = int.from_bytes(data, "little")
        out = []
        for start, mask, _lo, _hi, sign, span in self._bitfields:
            v = (acc >> start) & mask
            if v & sign:
                v -= span
            out.append(v)
        return tuple(out)

    # many frames at once (a simulated run's trace: every frame of a kind is known at once)
    def pack_many(self, raw: Any) -> bytes:
        """`pack` of each row of `raw` (an (n, fields) integer numpy array), the n payloads concatenated:
        the same bytes as ``b"".join(pack(row) for row in raw)`` (tested), range-checked the same way (the
        first row outside a field's range raises `pack`'s CodecError)."""
        import numpy as np  # noqa: PLC0415 (the per-frame path needs no numpy)

        raw = np.asarray(raw)
        fields = self.spec.fields
        if raw.ndim != 2 or raw.shape[1] != len(fields) or raw.dtype.kind not in "iu":
            raise CodecError(f"frame {self.spec.name}: pack_many needs an (n, {len(fields)}) integer array, "
                             f"got {raw.dtype} {raw.shape}")  # fmt: skip
        n = raw.shape[0]
        if n == 0:
            return b""
        for i, f in enumerate(fields):
            col = raw[:, i]
            bad = (col < f.minimum) | (col > f.maximum)
            if bad.any():
                self.pack(raw[int(np.argmax(bad))].tolist())  # raises, naming the field
        if self.struct is not None:
            if self._dtype is None:
                self._dtype = np.dtype({"names": [f"f{i}" for i in range(len(fields))],
                                        "formats": [f"<{'i' if f.signed else 'u'}{f.bits // 8}" for f in fields],
                                        "offsets": [f.start // 8 for f in fields], "itemsize": self.length})  # fmt: skip
            out = np.zeros(n, dtype=self._dtype)
            for i in range(len(fields)):
                out[f"f{i}"] = raw[:, i]
            return out.tobytes()
        if self.length <= 8:
            acc = np.zeros(n, dtype=np.uint64)
            for (start, mask, *_), i in zip(self._bitfields, range(len(fields)), strict=True):
                acc |= (raw[:, i].astype(np.uint64) & np.uint64(mask)) << np.uint64(start)
            return np.ascontiguousarray(acc.astype("<u8").view(np.uint8).reshape(n, 8)[:, : self.length]).tobytes()
        return b"".join(self.pack(row) for row in raw.tolist())

    def _raise_for(self, values: Sequence[int]) -> None:
        """Raise a CodecError that names the offending field (only called on the error path)."""
        spec = self.spec
        where = f"frame {spec.name} (0x{spec.cob_id:03X})"
        if len(values) != len(spec.fields):
            raise CodecError(f"{where}: {len(values)} values for {len(spec.fields)} fields {spec.names}")
        for f, v in zip(spec.fields, values):
            try:
                iv = operator.index(v)
            except TypeError:
                raise CodecError(
                    f"{where}: {f.name} = {v!r} is not an integer count (quantize before encoding)"
                ) from None
            if not f.minimum <= iv <= f.maximum:
                raise CodecError(
                    f"{where}: {f.name} = {iv} is outside {f.type_name} [{f.minimum}, {f.maximum}]"
                    + (" (choose wider fields, see hil.protocol.pick_widths)" if f.joint >= 0 else "")
                )
        raise CodecError(f"{where}: cannot encode {tuple(values)!r}")


# --- decoded frames ----------------------------------------------------------------------------------


class Record(NamedTuple):
    """A decoded frame: kind, CANopen node id, raw integer values by signal name (as in the DBC)."""

    kind: str
    node: int
    values: dict[str, int]
    spec: FrameSpec

    @property
    def name(self) -> str:
        return self.spec.name

    def joint_values(self) -> list[tuple[str, int, int]]:
        """(quantity, 0-based joint, counts) of every joint field in the frame."""
        return [(f.quantity, f.joint, self.values[f.name]) for f in self.spec.fields if f.joint >= 0]


# --- engineering units ------------------------------------------------------------------------------

_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class Scaling:
    """Resolutions of the plant boundary, per joint: encoder increments per joint revolution, N*m per torque count.

    Used to turn decoded counts into SI units for trace review (never in the hot path of a node)
    and to derive the largest counts a run produces (for `pick_widths`).
    """

    counts_per_rev: tuple[float, ...]
    torque_unit_nm: tuple[float, ...]

    def __post_init__(self) -> None:
        cpr = tuple(float(c) for c in self.counts_per_rev)
        tu = tuple(float(t) for t in self.torque_unit_nm)
        if len(cpr) != len(tu):
            raise CodecError(f"scaling: {len(cpr)} counts_per_rev values but {len(tu)} torque_unit_nm values")
        for name, seq in (("counts_per_rev", cpr), ("torque_unit_nm", tu)):
            for j, v in enumerate(seq):
                if not (v > 0 and math.isfinite(v)):
                    raise CodecError(f"scaling: {name}[{j}] = {v} must be a positive finite number")
        object.__setattr__(self, "counts_per_rev", cpr)
        object.__setattr__(self, "torque_unit_nm", tu)

    @classmethod
    def uniform(cls, n_joints: int, counts_per_rev: float, torque_unit_nm: float) -> Scaling:
        return cls((counts_per_rev,) * n_joints, (torque_unit_nm,) * n_joints)

    @classmethod
    def per_mille(cls, counts_per_rev: Sequence[float], rated_torque_nm: Sequence[float]) -> Scaling:
        """CiA 402 torque units: one count is 1/1000 of the rated torque."""
        return cls(tuple(counts_per_rev), tuple(r / 1000.0 for r in rated_torque_nm))

    @property
    def n_joints(self) -> int:
        return len(self.counts_per_rev)

    def position_rad(self, joint: int, counts: int) -> float:
        return counts * _TWO_PI / self.counts_per_rev[joint]

    def velocity_rad_s(self, joint: int, counts_per_s: int) -> float:
        return counts_per_s * _TWO_PI / self.counts_per_rev[joint]

    def torque_nm(self, joint: int, counts: int) -> float:
        return counts * self.torque_unit_nm[joint]

    def to_si(self, record: Record) -> dict[str, float | int]:
        """Values of a decoded record in SI units (rad, rad/s, N*m); other fields unchanged (t_ns stays ns)."""
        spec = record.spec
        return dict(zip(spec.names, self.si_of(spec)(tuple(record.values[n] for n in spec.names)), strict=True))

    def si_of(self, spec: FrameSpec) -> Callable[[Sequence[int]], list[float | int]]:
        """The conversion of a frame's raw values (field order, as `spec.packer.unpack` gives them) to SI
        values in field order, built once per frame (the trace's per-frame path): positions and
        velocities ``counts * 2 pi / counts_per_rev``, torques ``counts * torque_unit_nm`` (the arithmetic of
        `position_rad` / `torque_nm`, so the same floats); other fields unchanged."""
        ops = []
        for f in spec.fields:
            if f.quantity in (POS, VEL):
                ops.append((1, self.counts_per_rev[f.joint]))
            elif f.quantity == TORQUE:
                ops.append((2, self.torque_unit_nm[f.joint]))
            else:
                ops.append((0, 0.0))
        ops_t = tuple(ops)

        def convert(raw: Sequence[int]) -> list[float | int]:
            return [v * _TWO_PI / c if k == 1 else v * c if k == 2 else v for v, (k, c) in zip(raw, ops_t, strict=True)]

        return convert

    def si_columns(self, spec: FrameSpec, raw: Any) -> list[Any]:
        """`si_of` for many frames of one kind at once: `raw` an (n, fields) integer numpy array, the SI
        values as one numpy column per field (the same IEEE operations in the same order, so the same floats
        as `si_of`, tested); fields without a unit stay integer columns."""
        cols = []
        for i, f in enumerate(spec.fields):
            v = raw[:, i]
            if f.quantity in (POS, VEL):
                cols.append(v * _TWO_PI / self.counts_per_rev[f.joint])
            elif f.quantity == TORQUE:
                cols.append(v * self.torque_unit_nm[f.joint])
            else:
                cols.append(v)
        return cols

    def max_counts(
        self, q_max_rad: Sequence[float], dq_max_rad_s: Sequence[float], tau_max_nm: Sequence[float]
    ) -> tuple[int, int, int]:
        """Largest |position|, |velocity| and |torque| counts over all joints for the given limits."""
        n = self.n_joints
        for name, seq in (("q_max_rad", q_max_rad), ("dq_max_rad_s", dq_max_rad_s), ("tau_max_nm", tau_max_nm)):
            if len(seq) != n:
                raise CodecError(f"scaling.max_counts: {name} has {len(seq)} values for {n} joints")
        pos = max(math.ceil(abs(q_max_rad[j]) * self.counts_per_rev[j] / _TWO_PI) for j in range(n))
        vel = max(math.ceil(abs(dq_max_rad_s[j]) * self.counts_per_rev[j] / _TWO_PI) for j in range(n))
        tau = max(math.ceil(abs(tau_max_nm[j]) / self.torque_unit_nm[j]) for j in range(n))
        return pos, vel, tau
