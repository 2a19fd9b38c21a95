"""Frame layouts: which frames carry what, built once from a small config and used by both nodes.

Three layouts, all CANopen / CiA 402 flavoured so a bus trace reads like a real drive bus. Common to
all of them (firmware = NMT master and SYNC producer, drives = the plant's joints):

    0x000        NMT        2 B   command specifier UNSIGNED8 (NMT_START, NMT_STOP, ...), node id UNSIGNED8
                                  (0 = all nodes), sent by the firmware (NMT master)
    0x080        SYNC       1 B   counter UNSIGNED8, sent by the firmware at every lower-loop sample
    0x100        TIME       8 B   t_ns UNSIGNED64, virtual time in ns (lockstep mode; CiA 301's TIME
                                  object is 6 bytes of ms + days, here it is widened to ns)
    0x700+node   HB_<n>     1 B   NMT state (0x05 operational)
    0x080+node   EMCY_<n>   8 B   error code UNSIGNED16, error register UNSIGNED8, vendor 5 bytes (UNSIGNED40)
    0x600+node   SDORX_<n>  8 B   SDO request to drive n (client -> server): command specifier UNSIGNED8,
                                  index UNSIGNED16, subindex UNSIGNED8, data UNSIGNED32 (expedited transfers
                                  and initiate frames; in segments bytes 1-7 are segment data)
    0x580+node   SDOTX_<n>  8 B   SDO response of drive n (server -> client), same fields

"cia402": one drive node per joint, node ids 1..N (joint j = node j+1):
    0x180+n  TPDO1_<n>  pos_<n> INT32 (0x6064, increments), vel_<n> INT32 (0x606C, increments/s)
    0x200+n  RPDO1_<n>  torque_<n> INT16 (0x6071, torque units; per mille of rated torque in CiA 402)
  Wider fields where the configured resolution needs them (documented deviations, never rounding):
  pos/vel INT64 (if pos+vel no longer fit in 8 bytes, velocity moves to TPDO2_<n> at 0x280+n),
  torque INT32 (RPDO1 becomes 4 bytes).

"packed": one multi-axis drive (node 1) whose PDOs carry all joints, fields bit-packed with the
  minimal widths picked from the configured resolutions (any 2..64 bits). Feedback fields in the order
  pos_1, vel_1, pos_2, vel_2, ... are filled into as few 8-byte TPDOs as possible (a field never
  straddles two frames); torques torque_1..N likewise into RPDOs. PDO k of the drive uses the CiA 301
  default COB-IDs TPDO1..4 = 0x180/0x280/0x380/0x480 + node, RPDO1..4 = 0x200/0x300/0x400/0x500 + node;
  a fifth frame would continue on node 2.

"fd": one multi-axis drive (node 1), one CAN FD frame (with bit-rate switch) per direction carrying all
  joints with the cia402 field widths: TPDO1_1 = pos_1, vel_1, pos_2, vel_2, ...; RPDO1_1 = torque_1..N;
  payloads rounded up to the next valid FD length (zero padded); more than 64 bytes continue in TPDO2...
  SYNC, TIME, heartbeat and EMCY stay classic frames.

Encode / decode (hot path, both nodes):
    layout.encode_nmt(command, node=0) -> can.Message            (NMT_START, NMT_STOP, ...; 0 = all nodes)
    layout.encode_heartbeat(node, state) -> can.Message          (NMT_BOOT_UP, NMT_OPERATIONAL, ...)
    layout.encode_sync(counter) -> can.Message
    layout.encode_emcy(node, error_code, error_register, vendor) -> can.Message
    layout.encode_sdo_request(node, data8) / layout.encode_sdo_response(node, data8) -> can.Message
    layout.encode_time(t_ns) -> can.Message
    layout.encode_feedback(pos_counts, vel_counts) -> list[can.Message]
    layout.encode_command(torque_counts) -> list[can.Message]
    layout.decode(msg) -> Record(kind, node, values, spec)     (UnknownFrameError for other ids)
    layout.decode_feedback(msgs) -> (pos, vel);  layout.decode_command(msgs) -> torque
    Collector(layout, "feedback" | "command") assembles one sample from frames arriving one by one.

With ``reuse=True`` the encoders return the same can.Message objects (and list) on every call, with new
``data``: about 1.4 us saved per frame. The objects are then owned by the layout: send them, do not keep
them (copy.copy() one to keep it). Default False.
"""

from __future__ import annotations

import operator
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import can

from .codec import (
    COB_EMCY_BASE,
    COB_HEARTBEAT_BASE,
    COB_NMT,
    COB_RPDO_BASE,
    COB_SDO_RX_BASE,
    COB_SDO_TX_BASE,
    COB_SYNC,
    COB_TIME,
    COB_TPDO_BASE,
    COMMAND,
    EMCY,
    FEEDBACK,
    HEARTBEAT,
    MAX_NODE_ID,
    NMT,
    NMT_ALL_NODES,
    NMT_COMMAND_NAMES,
    NMT_OPERATIONAL,
    OBJ_POSITION_ACTUAL,
    OBJ_TARGET_TORQUE,
    OBJ_VELOCITY_ACTUAL,
    POS,
    SDO,
    SYNC,
    TIME,
    TORQUE,
    VEL,
    CodecError,
    FieldSpec,
    FrameSpec,
    Record,
    UnknownFrameError,
    fd_length,
)

LAYOUTS = ("cia402", "packed", "fd")
FIRMWARE = "FIRMWARE"

#: field widths allowed per quantity in the byte-aligned layouts (first = CiA 402 size)
CIA_WIDTHS = {POS: (32, 64), VEL: (32, 64), TORQUE: (16, 32)}
DEFAULT_WIDTHS = {"pos_bits": 32, "vel_bits": 32, "torque_bits": 16}
MAX_JOINTS = 127


def drive(node: int) -> str:
    return f"DRIVE_{node}"


def signed_bits(max_abs: int) -> int:
    """Bits of the smallest two's-complement field holding -max_abs .. +max_abs (at least 2)."""
    max_abs = operator.index(max_abs)
    if max_abs < 0:
        raise CodecError(f"a maximum |count| must be >= 0, got {max_abs}")
    return max(2, max_abs.bit_length() + 1)


def pick_widths(
    max_pos_counts: int, max_vel_counts: int, max_torque_counts: int, layout: str = "cia402"
) -> dict[str, int]:
    """Field widths for a layout from the largest |counts| a run can produce.

    cia402 / fd: the CiA 402 size if it is wide enough, else the documented wider integer
    (pos/vel INT32 -> INT64, torque INT16 -> INT32). packed: the minimal signed width.
    Raises CodecError if a value does not fit even in 64 bits.
    """
    _check_layout_name(layout)
    need = {
        "pos_bits": signed_bits(max_pos_counts),
        "vel_bits": signed_bits(max_vel_counts),
        "torque_bits": signed_bits(max_torque_counts),
    }
    out = {}
    for key, bits in need.items():
        quantity = key.split("_")[0]
        if bits > 64:
            raise CodecError(f"{key}: {bits} bits needed, more than 64 (check the resolution in the config)")
        if layout == "packed":
            out[key] = bits
        else:
            out[key] = next(w for w in CIA_WIDTHS[quantity] + (64,) if w >= bits)
    return out


def _check_layout_name(layout: str) -> None:
    if layout not in LAYOUTS:
        raise CodecError(f"layout: unknown layout {layout!r} (choose one of {', '.join(LAYOUTS)})")


def _joint_field(quantity: str, joint: int, start: int, bits: int) -> FieldSpec:
    n = joint + 1
    if quantity == POS:
        return FieldSpec(f"pos_{n}", POS, joint, start, bits, True, "inc",
                         f"joint {n} position actual value ({OBJ_POSITION_ACTUAL}), encoder increments")
    if quantity == VEL:
        return FieldSpec(f"vel_{n}", VEL, joint, start, bits, True, "inc/s",
                         f"joint {n} velocity actual value ({OBJ_VELOCITY_ACTUAL}), increments per second")
    return FieldSpec(f"torque_{n}", TORQUE, joint, start, bits, True, "tq",
                     f"joint {n} target torque ({OBJ_TARGET_TORQUE}), torque units of the plant boundary")


def _sdo_fields(what: str) -> tuple[FieldSpec, ...]:
    return (FieldSpec("cs", "sdo_cs", -1, 0, 8, False, "", f"SDO command specifier of the {what}"),
            FieldSpec("index", "sdo_index", -1, 8, 16, False, "", "object index (initiate frames)"),
            FieldSpec("subindex", "sdo_subindex", -1, 24, 8, False, "", "object subindex (initiate frames)"),
            FieldSpec("data", "sdo_data", -1, 32, 32, False, "", "expedited data or size indication"))


def _common_frames() -> list[FrameSpec]:
    return [
        FrameSpec("NMT", NMT, COB_NMT, 0, 2, False,
                  (FieldSpec("command", "nmt_command", -1, 0, 8, False, "", "NMT command specifier"),
                   FieldSpec("node", "nmt_node", -1, 8, 8, False, "", "addressed node id (0: all nodes)")),
                  FIRMWARE, "NMT module control (CiA 301), sent by the firmware as NMT master"),
        FrameSpec("SYNC", SYNC, COB_SYNC, 0, 1, False,
                  (FieldSpec("counter", "counter", -1, 0, 8, False, "", "SYNC counter"),), FIRMWARE,
                  "SYNC (CiA 301), sent by the firmware at every lower-loop sample; drives sample at SYNC"),
        FrameSpec("TIME", TIME, COB_TIME, 0, 8, False,
                  (FieldSpec("t_ns", "t_ns", -1, 0, 64, False, "ns", "virtual time of this sample, ns"),),
                  FIRMWARE, "TIME: virtual time in ns (lockstep mode), UNSIGNED64 instead of CiA 301's 6 bytes"),
    ]


def _node_frames(node: int) -> list[FrameSpec]:
    return [
        FrameSpec(f"HB_{node}", HEARTBEAT, COB_HEARTBEAT_BASE + node, node, 1, False,
                  (FieldSpec("nmt_state", "nmt_state", -1, 0, 8, False, "", "NMT state (0x05 operational)"),),
                  drive(node), f"heartbeat of drive node {node}"),
        FrameSpec(f"EMCY_{node}", EMCY, COB_EMCY_BASE + node, node, 8, False,
                  (FieldSpec("error_code", "error_code", -1, 0, 16, False, "", "emergency error code"),
                   FieldSpec("error_register", "error_register", -1, 16, 8, False, "", "error register (0x1001)"),
                   FieldSpec("vendor", "vendor", -1, 24, 40, False, "", "manufacturer-specific error field")),
                  drive(node), f"emergency of drive node {node}"),
        FrameSpec(f"SDORX_{node}", SDO, COB_SDO_RX_BASE + node, node, 8, False, _sdo_fields("request"),
                  FIRMWARE, f"SDO request (client -> server) to drive node {node}"),
        FrameSpec(f"SDOTX_{node}", SDO, COB_SDO_TX_BASE + node, node, 8, False, _sdo_fields("response"),
                  drive(node), f"SDO response (server -> client) of drive node {node}"),
    ]


def _pdo_cob(kind: str, index: int) -> tuple[int, int, int]:
    """(cob_id, node, pdo number 1..4) of the index-th PDO of a multi-axis drive starting at node 1."""
    node, pdo = 1 + index // 4, index % 4
    base = COB_TPDO_BASE if kind == FEEDBACK else COB_RPDO_BASE
    return base[pdo] + node, node, pdo + 1


def _fill(items: list[tuple[str, int, int]], capacity_bits: int) -> list[list[tuple[str, int, int, int]]]:
    """Next-fit of (quantity, joint, bits) into frames of capacity_bits; returns (q, joint, start, bits)."""
    frames: list[list[tuple[str, int, int, int]]] = []
    used = capacity_bits
    for q, j, bits in items:
        if used + bits > capacity_bits:
            frames.append([])
            used = 0
        frames[-1].append((q, j, used, bits))
        used += bits
    return frames


class Layout:
    """The frames of one configuration and their encoders/decoders. Build with `Layout.build`."""

    def __init__(self, name: str, n_joints: int, pos_bits: int, vel_bits: int, torque_bits: int,
                 frames: Sequence[FrameSpec], reuse: bool = False) -> None:
        self.name = name
        self.n_joints = n_joints
        self.pos_bits = pos_bits
        self.vel_bits = vel_bits
        self.torque_bits = torque_bits
        self.reuse = reuse
        self.frames: tuple[FrameSpec, ...] = tuple(frames)
        self.by_id: dict[int, FrameSpec] = {}
        for f in self.frames:
            if f.cob_id in self.by_id:
                raise CodecError(f"layout {name}: COB-ID 0x{f.cob_id:03X} used by {self.by_id[f.cob_id].name} and {f.name}")
            self.by_id[f.cob_id] = f
        self.sync_frame = self.by_id[COB_SYNC]
        self.nmt_frame = self.by_id[COB_NMT]
        self.time_frame = self.by_id[COB_TIME]
        self.feedback_frames = tuple(f for f in self.frames if f.kind == FEEDBACK)
        self.command_frames = tuple(f for f in self.frames if f.kind == COMMAND)
        self.nodes = tuple(sorted({f.node for f in self.frames if f.node}))
        self._check_coverage()
        # per feedback frame: getter picking its values from (*pos, *vel); per command frame from torque
        n = n_joints
        self._fb_index = [[(n if q.quantity == VEL else 0) + q.joint for q in f.fields] for f in self.feedback_frames]
        self._cmd_index = [[q.joint for q in f.fields] for f in self.command_frames]
        self._fb_plan = [(f, f.packer.pack, _getter(ix)) for f, ix in zip(self.feedback_frames, self._fb_index)]
        self._cmd_plan = [(f, f.packer.pack, _getter(ix)) for f, ix in zip(self.command_frames, self._cmd_index)]
        self._sync_pack = self.sync_frame.packer.pack
        self._time_pack = self.time_frame.packer.pack
        if reuse:
            self._fb_msgs = [_message(f) for f in self.feedback_frames]
            self._cmd_msgs = [_message(f) for f in self.command_frames]
            self._sync_msg = _message(self.sync_frame)
            self._time_msg = _message(self.time_frame)

    # --- construction ------------------------------------------------------------------------------

    @classmethod
    def build(cls, n_joints: int, layout: str = "cia402", *, pos_bits: int = 32, vel_bits: int = 32,
              torque_bits: int = 16, reuse: bool = False) -> Layout:
        """A layout for n_joints joints with the given field widths (bits of the signed integers)."""
        _check_layout_name(layout)
        if isinstance(n_joints, bool) or not isinstance(n_joints, int) or not 1 <= n_joints <= MAX_JOINTS:
            raise CodecError(f"n_joints: {n_joints!r} is not an integer in 1..{MAX_JOINTS}")
        widths = {POS: pos_bits, VEL: vel_bits, TORQUE: torque_bits}
        for q, bits in widths.items():
            key = f"{q}_bits"
            if isinstance(bits, bool) or not isinstance(bits, int):
                raise CodecError(f"{key}: {bits!r} is not an integer")
            if layout == "packed":
                if not 2 <= bits <= 64:
                    raise CodecError(f"{key}: {bits} is outside 2..64 for the packed layout")
            elif bits not in CIA_WIDTHS[q]:
                allowed = " or ".join(str(w) for w in CIA_WIDTHS[q])
                raise CodecError(
                    f"{key}: {bits} is not allowed in the {layout} layout ({allowed}: the CiA 402 size or the "
                    f"documented wider integer); use layout 'packed' for other widths"
                )
        frames = _common_frames()
        if layout == "cia402":
            for j in range(n_joints):
                node = j + 1
                if pos_bits + vel_bits <= 64:
                    tp = [FrameSpec(f"TPDO1_{node}", FEEDBACK, COB_TPDO_BASE[0] + node, node,
                                    (pos_bits + vel_bits) // 8, False,
                                    (_joint_field(POS, j, 0, pos_bits), _joint_field(VEL, j, pos_bits, vel_bits)),
                                    drive(node), f"TPDO1 of drive {node}: position and velocity actual values")]
                else:
                    tp = [FrameSpec(f"TPDO1_{node}", FEEDBACK, COB_TPDO_BASE[0] + node, node, pos_bits // 8, False,
                                    (_joint_field(POS, j, 0, pos_bits),), drive(node),
                                    f"TPDO1 of drive {node}: position actual value"),
                          FrameSpec(f"TPDO2_{node}", FEEDBACK, COB_TPDO_BASE[1] + node, node, vel_bits // 8, False,
                                    (_joint_field(VEL, j, 0, vel_bits),), drive(node),
                                    f"TPDO2 of drive {node}: velocity actual value")]
                frames += tp
                frames.append(FrameSpec(f"RPDO1_{node}", COMMAND, COB_RPDO_BASE[0] + node, node, torque_bits // 8,
                                        False, (_joint_field(TORQUE, j, 0, torque_bits),), FIRMWARE,
                                        f"RPDO1 of drive {node}: target torque"))
                frames += _node_frames(node)
        else:
            fd = layout == "fd"
            capacity = 512 if fd else 64
            fb_items = [(q, j, widths[q]) for j in range(n_joints) for q in (POS, VEL)]
            cmd_items = [(TORQUE, j, torque_bits) for j in range(n_joints)]
            nodes: set[int] = set()
            for kind, items in ((FEEDBACK, fb_items), (COMMAND, cmd_items)):
                for i, group in enumerate(_fill(items, capacity)):
                    cob, node, pdo = _pdo_cob(kind, i)
                    nodes.add(node)
                    used = group[-1][2] + group[-1][3]
                    n_bytes = (used + 7) // 8
                    length = fd_length(n_bytes) if fd else n_bytes
                    fields = tuple(_joint_field(q, j, start, bits) for q, j, start, bits in group)
                    joints = sorted({f.joint + 1 for f in fields})
                    span = f"joints {joints[0]}-{joints[-1]}" if len(joints) > 1 else f"joint {joints[0]}"
                    what = "position/velocity actual values" if kind == FEEDBACK else "target torques"
                    prefix = "T" if kind == FEEDBACK else "R"
                    frames.append(FrameSpec(f"{prefix}PDO{pdo}_{node}", kind, cob, node, length, fd, fields,
                                            drive(node) if kind == FEEDBACK else FIRMWARE,
                                            f"{prefix}PDO{pdo} of multi-axis drive {node}: {what}, {span}"))
            for node in sorted(nodes):
                frames += _node_frames(node)
        order = {NMT: -1, SYNC: 0, TIME: 1, FEEDBACK: 2, COMMAND: 3, HEARTBEAT: 4, EMCY: 5, SDO: 6}
        frames.sort(key=lambda f: (order[f.kind], f.cob_id))
        return cls(layout, n_joints, pos_bits, vel_bits, torque_bits, frames, reuse=reuse)

    @classmethod
    def from_config(cls, config: Mapping[str, Any], n_joints: int | None = None, *, where: str = "protocol",
                    reuse: bool = False) -> Layout:
        """Build from a small mapping, e.g. {"layout": "packed", "pos_bits": 20, "vel_bits": 21, "torque_bits": 16}.

        Keys: layout (default "cia402"), n_joints (or the argument), and either pos_bits / vel_bits /
        torque_bits, or max_pos_counts / max_vel_counts / max_torque_counts (widths then come from
        `pick_widths`); explicit *_bits win over picked ones. Errors name `where`.<key>.
        """
        known = {"layout", "n_joints", "pos_bits", "vel_bits", "torque_bits",
                 "max_pos_counts", "max_vel_counts", "max_torque_counts"}
        if not isinstance(config, Mapping):
            raise CodecError(f"{where}: expected a mapping, got {type(config).__name__}")
        unknown = sorted(set(config) - known)
        if unknown:
            raise CodecError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(sorted(known))})")
        name = config.get("layout", "cia402")
        n = config.get("n_joints", n_joints)
        if n is None:
            raise CodecError(f"{where}.n_joints: missing")
        if n_joints is not None and n != n_joints:
            raise CodecError(f"{where}.n_joints: {n} but the arm has {n_joints} joints")
        try:
            widths = dict(DEFAULT_WIDTHS)
            maxima = [config.get(k) for k in ("max_pos_counts", "max_vel_counts", "max_torque_counts")]
            if any(m is not None for m in maxima):
                if any(m is None for m in maxima):
                    raise CodecError("max_pos_counts, max_vel_counts and max_torque_counts go together")
                widths = pick_widths(*maxima, layout=name)
            elif name == "packed" and not all(k in config for k in DEFAULT_WIDTHS):
                raise CodecError("the packed layout needs pos_bits, vel_bits, torque_bits or the max_*_counts")
            for k in DEFAULT_WIDTHS:
                if k in config:
                    widths[k] = config[k]
            return cls.build(n, name, reuse=reuse, **widths)
        except CodecError as e:
            raise CodecError(f"{where}.{e}" if str(e).split(":")[0] in known else f"{where}: {e}") from None

    def config(self) -> dict[str, Any]:
        """The mapping that rebuilds this layout (for run metadata)."""
        return {"layout": self.name, "n_joints": self.n_joints, "pos_bits": self.pos_bits,
                "vel_bits": self.vel_bits, "torque_bits": self.torque_bits}

    def __repr__(self) -> str:
        return (f"Layout({self.name!r}, n_joints={self.n_joints}, pos_bits={self.pos_bits}, "
                f"vel_bits={self.vel_bits}, torque_bits={self.torque_bits})")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Layout) and self.config() == other.config()

    def __hash__(self) -> int:
        return hash(tuple(self.config().values()))

    def describe(self) -> str:
        """Multi-line listing of every frame and its byte layout."""
        head = f"layout {self.name}: {self.n_joints} joints, pos INT{self.pos_bits}, vel INT{self.vel_bits}, torque INT{self.torque_bits}"
        return "\n".join([head] + ["  " + f.describe() for f in self.frames])

    def _check_coverage(self) -> None:
        for kind, frames, quantities in ((FEEDBACK, self.feedback_frames, (POS, VEL)),
                                         (COMMAND, self.command_frames, (TORQUE,))):
            have = sorted((f.quantity, f.joint) for fr in frames for f in fr.fields)
            want = sorted((q, j) for q in quantities for j in range(self.n_joints))
            if have != want:
                raise CodecError(f"layout {self.name}: {kind} frames do not carry every joint exactly once")

    # --- encoding -----------------------------------------------------------------------------------

    def encode_sync(self, counter: int) -> can.Message:
        data = self._sync_pack((counter,))
        if self.reuse:
            m = self._sync_msg
            m.data = bytearray(data)
            return m
        return _new_message(self.sync_frame, data)

    def encode_time(self, t_ns: int) -> can.Message:
        data = self._time_pack((t_ns,))
        if self.reuse:
            m = self._time_msg
            m.data = bytearray(data)
            return m
        return _new_message(self.time_frame, data)

    def encode_feedback(self, pos_counts: Sequence[int], vel_counts: Sequence[int]) -> list[can.Message]:
        """TPDO frames carrying every joint's position and velocity (counts, increments/s)."""
        n = self.n_joints
        if len(pos_counts) != n or len(vel_counts) != n:
            raise CodecError(f"encode_feedback: {len(pos_counts)} positions and {len(vel_counts)} velocities "
                             f"for {n} joints")
        both = (*pos_counts, *vel_counts)
        if self.reuse:
            msgs = self._fb_msgs
            for m, (_spec, pack, get) in zip(msgs, self._fb_plan):
                m.data = bytearray(pack(get(both)))
            return msgs
        return [_new_message(spec, pack(get(both))) for spec, pack, get in self._fb_plan]

    def encode_command(self, torque_counts: Sequence[int]) -> list[can.Message]:
        """RPDO frames carrying every joint's target torque (torque counts)."""
        if len(torque_counts) != self.n_joints:
            raise CodecError(f"encode_command: {len(torque_counts)} torques for {self.n_joints} joints")
        if self.reuse:
            msgs = self._cmd_msgs
            for m, (_spec, pack, get) in zip(msgs, self._cmd_plan):
                m.data = bytearray(pack(get(torque_counts)))
            return msgs
        return [_new_message(spec, pack(get(torque_counts))) for spec, pack, get in self._cmd_plan]

    # the same frames for many samples at once (a simulated run's trace): per frame, its raw values as an
    # (samples, fields) integer array, for FrameSpec.packer.pack_many; the same plans as the encoders above
    def feedback_columns(self, pos_counts: Any, vel_counts: Any) -> list[tuple[FrameSpec, Any]]:
        """`encode_feedback` of each row of the (samples, joints) count arrays: [(TPDO spec, raw values)]."""
        import numpy as np  # noqa: PLC0415

        both = np.concatenate([np.asarray(pos_counts, dtype=np.int64), np.asarray(vel_counts, dtype=np.int64)], axis=1)
        if both.ndim != 2 or both.shape[1] != 2 * self.n_joints:
            raise CodecError(f"feedback_columns: {both.shape[1]} columns for {self.n_joints} joints")
        return [(f, both[:, ix]) for f, ix in zip(self.feedback_frames, self._fb_index, strict=True)]

    def command_columns(self, torque_counts: Any) -> list[tuple[FrameSpec, Any]]:
        """`encode_command` of each row of the (samples, joints) torque counts: [(RPDO spec, raw values)]."""
        import numpy as np  # noqa: PLC0415

        cmd = np.asarray(torque_counts, dtype=np.int64)
        if cmd.ndim != 2 or cmd.shape[1] != self.n_joints:
            raise CodecError(f"command_columns: {cmd.shape} torques for {self.n_joints} joints")
        return [(f, cmd[:, ix]) for f, ix in zip(self.command_frames, self._cmd_index, strict=True)]

    def frame_message(self, spec: FrameSpec, data: bytes) -> can.Message:
        """The can.Message the encoders send for `spec` with payload `data`."""
        return _new_message(spec, data)

    def encode_nmt(self, command: int, node: int = NMT_ALL_NODES) -> can.Message:
        """NMT module control frame (0x000): `command` (NMT_START, NMT_STOP, ...) to `node` (0 = all nodes)."""
        if command not in NMT_COMMAND_NAMES:
            known = ", ".join(f"0x{c:02X} {n}" for c, n in NMT_COMMAND_NAMES.items())
            raise CodecError(f"frame NMT (0x000): command {command!r} is not an NMT command ({known})")
        if isinstance(node, bool) or not isinstance(node, int) or not 0 <= node <= MAX_NODE_ID:
            raise CodecError(f"frame NMT (0x000): node {node!r} is not a node id in 0..127 (0 = all nodes)")
        return _new_message(self.nmt_frame, self.nmt_frame.packer.pack((command, node)))

    def encode_heartbeat(self, node: int, state: int = NMT_OPERATIONAL) -> can.Message:
        spec = self._node_spec(COB_HEARTBEAT_BASE, node, "heartbeat")
        return _new_message(spec, spec.packer.pack((state,)))

    def encode_emcy(self, node: int, error_code: int, error_register: int = 0, vendor: int = 0) -> can.Message:
        spec = self._node_spec(COB_EMCY_BASE, node, "EMCY")
        return _new_message(spec, spec.packer.pack((error_code, error_register, vendor)))

    def encode_sdo_response(self, node: int, data: bytes) -> can.Message:
        """SDO server -> client frame of drive `node` (0x580+node), 8 bytes as CiA 301 requires."""
        return self._sdo(COB_SDO_TX_BASE, node, data, "SDO response")

    def encode_sdo_request(self, node: int, data: bytes) -> can.Message:
        """SDO client -> server frame to drive `node` (0x600+node), 8 bytes as CiA 301 requires."""
        return self._sdo(COB_SDO_RX_BASE, node, data, "SDO request")

    def _sdo(self, base: int, node: int, data: bytes, what: str) -> can.Message:
        spec = self._node_spec(base, node, what)
        if len(data) != 8:
            raise CodecError(f"frame {spec.name} (0x{spec.cob_id:03X}): {len(data)} data bytes, expected 8")
        return _new_message(spec, bytes(data))

    def _node_spec(self, base: int, node: int, what: str) -> FrameSpec:
        if node not in self.nodes:
            raise CodecError(f"{what}: node {node!r} is not a drive node of layout {self.name} (nodes {list(self.nodes)})")
        return self.by_id[base + node]

    # --- decoding -----------------------------------------------------------------------------------

    def spec_of(self, msg: can.Message) -> FrameSpec:
        """The FrameSpec of a received message; UnknownFrameError / CodecError if it is not one of ours."""
        spec = None if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame else self.by_id.get(msg.arbitration_id)
        if spec is None:
            raise UnknownFrameError(f"unknown frame {_id_text(msg)} for layout {self.name} ({self.n_joints} joints)")
        if len(msg.data) != spec.length:
            raise CodecError(f"frame {spec.name} (0x{spec.cob_id:03X}): {len(msg.data)} data bytes, expected {spec.length}")
        return spec

    def is_known(self, msg: can.Message) -> bool:
        return not (msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame) and msg.arbitration_id in self.by_id

    def decode(self, msg: can.Message) -> Record:
        """Decode any frame of the layout into a Record(kind, node, values by signal name, spec)."""
        spec = self.spec_of(msg)
        return Record(spec.kind, spec.node, dict(zip(spec.names, spec.packer.unpack(msg.data))), spec)

    def try_decode(self, msg: can.Message) -> Record | None:
        """Like decode, but None for a frame id that is not in the layout (wrong lengths still raise)."""
        if not self.is_known(msg):
            return None
        return self.decode(msg)

    def decode_feedback(self, msgs: Iterable[can.Message]) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(positions, velocities) from exactly the layout's feedback frames (any order)."""
        c = Collector(self, FEEDBACK)
        for m in msgs:
            c.add(m)
        if not c.complete:
            raise CodecError(f"decode_feedback: missing frames {c.missing()}")
        return c.pos, c.vel

    def decode_command(self, msgs: Iterable[can.Message]) -> tuple[int, ...]:
        """Torque counts from exactly the layout's command frames (any order)."""
        c = Collector(self, COMMAND)
        for m in msgs:
            c.add(m)
        if not c.complete:
            raise CodecError(f"decode_command: missing frames {c.missing()}")
        return c.torque


class Collector:
    """Assembles one sample (all feedback frames, or all command frames) from frames arriving one by one.

    ``add(msg)`` returns True once every frame of the kind arrived; read ``pos``/``vel`` (feedback) or
    ``torque`` (command) then, and ``reset()`` before the next sample. A second copy of a frame before
    the sample is complete raises CodecError; frames of other kinds raise too (filter first).
    """

    __slots__ = ("layout", "kind", "_plans", "_values", "_seen", "_need", "_count")

    def __init__(self, layout: Layout, kind: str) -> None:
        if kind not in (FEEDBACK, COMMAND):
            raise CodecError(f"Collector: kind must be {FEEDBACK!r} or {COMMAND!r}, got {kind!r}")
        self.layout = layout
        self.kind = kind
        frames = layout.feedback_frames if kind == FEEDBACK else layout.command_frames
        n = layout.n_joints
        self._plans = {f.cob_id: (i, f, [(n if q.quantity == VEL else 0) + q.joint for q in f.fields])
                       for i, f in enumerate(frames)}
        self._need = len(frames)
        self._values = [0] * (2 * n if kind == FEEDBACK else n)
        self._seen = [False] * len(frames)
        self._count = 0

    def reset(self) -> None:
        self._seen = [False] * self._need
        self._count = 0

    @property
    def complete(self) -> bool:
        return self._count == self._need

    def missing(self) -> list[str]:
        return [f.name for i, f, _ in self._plans.values() if not self._seen[i]]

    def add(self, msg: can.Message) -> bool:
        plan = self._plans.get(msg.arbitration_id)
        if plan is None or msg.is_extended_id:
            spec = self.layout.spec_of(msg)  # raises UnknownFrameError for foreign ids
            raise CodecError(f"{self.kind} collector: got {spec.kind} frame {spec.name}")
        i, spec, slots = plan
        if len(msg.data) != spec.length:
            raise CodecError(f"frame {spec.name} (0x{spec.cob_id:03X}): {len(msg.data)} data bytes, expected {spec.length}")
        if self._seen[i]:
            raise CodecError(f"{self.kind} collector: second {spec.name} before the sample was complete")
        self._seen[i] = True
        self._count += 1
        vals = self._values
        for slot, v in zip(slots, spec.packer.unpack(msg.data)):
            vals[slot] = v
        return self._count == self._need

    @property
    def pos(self) -> tuple[int, ...]:
        return tuple(self._values[: self.layout.n_joints])

    @property
    def vel(self) -> tuple[int, ...]:
        return tuple(self._values[self.layout.n_joints:])

    @property
    def torque(self) -> tuple[int, ...]:
        return tuple(self._values)


def _getter(indices: list[int]):
    if len(indices) == 1:
        i = indices[0]
        return lambda seq: (seq[i],)
    return operator.itemgetter(*indices)


def _message(spec: FrameSpec) -> can.Message:
    return can.Message(arbitration_id=spec.cob_id, is_extended_id=False, is_fd=spec.fd, bitrate_switch=spec.fd,
                       dlc=spec.length, data=bytes(spec.length), is_rx=False)


def _new_message(spec: FrameSpec, data: bytes) -> can.Message:
    return can.Message(arbitration_id=spec.cob_id, is_extended_id=False, is_fd=spec.fd, bitrate_switch=spec.fd,
                       dlc=spec.length, data=data, is_rx=False)


def _id_text(msg: can.Message) -> str:
    if msg.is_extended_id:
        text = f"0x{msg.arbitration_id:08X} (extended)"
    else:
        text = f"0x{msg.arbitration_id:03X}"
    if msg.is_error_frame:
        text += " (error frame)"
    if msg.is_remote_frame:
        text += " (remote frame)"
    return text
