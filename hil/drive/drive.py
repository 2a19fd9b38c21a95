"""One emulated CiA 301 / CiA 402 torque drive: frames in, frames out, time passed in by the caller.

A `Drive` is the CANopen node of one joint (node id n; cia402 layout) or, in the packed / fd layouts,
the CiA 402 multi-axis drive of all joints (node 1, axis a's profile objects at 0x6000 + 0x800 * a, its
PDOs the layout's multi-axis frames: bit-wise mapping, CAN FD PDOs in fd; see hil.drive.eds). Its object
dictionary comes from the shipped EDS (`hil_drive.eds`, generated per number of axes from it for a
multi-axis drive, read by `canopen.objectdictionary.import_od`); it answers SDO requests, follows
NMT commands, produces heartbeats, EMCYs and TPDOs, consumes RPDOs, runs the CiA 402 power state
machine and watches the master (heartbeat consumer, SYNC watchdog, RPDO timeout). It is pure: no
threads, clocks or sockets. The caller (the plant node) passes the time of every event in integer ns:

    d = Drive(1, values={0x6076: 20_000, (0x608F, 1): 1 << 17})   # rated torque mN m, encoder increments
    out = d.power_on(t_ns)                  # boot-up heartbeat, NMT pre-operational
    out = d.on_frame(t_ns, msg)             # every received frame -> response frames (maybe none)
    out = d.on_time(t_ns)                   # now and then (at least every few ms): heartbeats, watchdogs
    d.set_actuals(pos_counts, vel_counts, torque_counts)   # before passing a SYNC: what the TPDOs carry
    d.target_torque_counts                  # the torque to apply now (0 unless OPERATION ENABLED, or the
                                            # braking torque of a quick stop / fault reaction)

Behaviour (CiA 301 / 402, see also the README section on the drives):
- NMT slave: power-on -> boot-up (heartbeat 0x00) -> pre-operational; start / stop / enter
  pre-operational / reset node (all values back to their defaults and the constructor's `values`) /
  reset communication (0x1000-0x1FFF only). SDO in pre-operational and operational, PDOs only in
  operational, EMCY not in stopped. Leaving operational while the power stage is enabled disables it
  (SWITCH ON DISABLED, torque 0).
- SDO server: expedited and segmented upload and download with toggle-bit check; block transfer is
  answered with abort 0x05040001.
- PDOs: TPDOs with transmission type 1..240 (every n-th SYNC); RPDOs with type 0..240 (the data takes
  effect at the next SYNC) or 254/255 (on receipt). Mapping changes over SDO in pre-operational only
  (disable via COB-ID bit 31, count 0, entries, count, enable), for objects the EDS marks mappable;
  others abort 0x06040041. An RPDO shorter than its mapping is ignored with EMCY 0x8210 (longer: 0x8220).
- Fault reactions: heartbeat consumer 0x1016 (EMCY 0x8130), SYNC watchdog 0x1006 x 0x2002 periods
  (EMCY 0x8100, armed by the first SYNC in operational), RPDO timeout = RPDO event timer 0x140x:5
  (EMCY 0x8250, armed by the first RPDO). Each starts the fault reaction: braking torque 0x2001 opposing
  the motion until the velocity changes sign (0: torque 0 at once), then FAULT; 0x603F and 0x1001 set.
  A timeout is detected at the first `on_frame` / `on_time` call after it expired, so the plant's
  calling period bounds the detection delay.
- Multi-axis: each axis has its own 402 state machine, controlword, statusword, mode, error code and
  torque (`axis_states`, `target_torques`, `set_actuals(..., axis)`); the node-wide faults above (one
  EMCY of the node) start every axis's fault reaction, so the quick stop zeroes every axis; a fault
  reset clears the error register once no axis is in FAULT.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import can
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, import_od

from ..errors import ConfigError, HilError
from ..protocol import (
    COB_NMT,
    COB_SYNC,
    NMT_BOOT_UP,
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    NMT_STOPPED,
    Layout,
    Scaling,
)
from ..protocol.codec import (
    COB_HEARTBEAT_BASE,
    COB_SDO_RX_BASE,
    COMMAND,
    FEEDBACK,
    MAX_NODE_ID,
    CodecError,
    FieldSpec,
    FrameSpec,
    fd_length,
)
from .eds import AXIS_OFFSET, axis_index, import_multi_axis_od, is_axis_object, mapped_object
from .eds import check_layout as check_multi_axis_layout

EDS_PATH = Path(__file__).with_name("hil_drive.eds")

# --- CiA 402 power states (the names python-canopen's BaseNode402 uses) -------------------------------
NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

#: statusword bits 0-6 per state (CiA 402 table 30); bit 4 voltage enabled; bit 9 remote is always set
STATUSWORD = {
    NOT_READY_TO_SWITCH_ON: 0x0000,
    SWITCH_ON_DISABLED: 0x0040,
    READY_TO_SWITCH_ON: 0x0031,
    SWITCHED_ON: 0x0033,
    OPERATION_ENABLED: 0x0037,
    QUICK_STOP_ACTIVE: 0x0017,
    FAULT_REACTION_ACTIVE: 0x001F,
    FAULT: 0x0008,
}
SW_REMOTE = 0x0200
CW_FAULT_RESET = 0x0080

MODE_CST = 10  # cyclic synchronous torque
MODES = (0, MODE_CST)  # 0: no mode (no torque)

# --- EMCY error codes (CiA 301 table 21) and error register bits ------------------------------------
EMCY_ERROR_RESET = 0x0000
EMCY_COMMUNICATION = 0x8100  # generic communication error: used for the SYNC watchdog
EMCY_HEARTBEAT = 0x8130  # life guard / heartbeat error
EMCY_PDO_LENGTH = 0x8210  # PDO not processed due to length error
EMCY_PDO_LENGTH_EXCEEDED = 0x8220  # PDO length exceeded
EMCY_RPDO_TIMEOUT = 0x8250
ERR_GENERIC = 0x01
ERR_COMMUNICATION = 0x10

# --- SDO abort codes (CiA 301 table 22) ---------------------------------------------------------------
ABORT_TOGGLE = 0x05030000
ABORT_COMMAND = 0x05040001
ABORT_WRITE_ONLY = 0x06010001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_LENGTH = 0x06070010
ABORT_NO_SUBINDEX = 0x06090011
ABORT_VALUE_RANGE = 0x06090030
ABORT_STATE = 0x08000022

PDO_INVALID = 0x8000_0000
PDO_EXTENDED = 0x2000_0000
_STRUCT = {0x2: "b", 0x3: "h", 0x4: "i", 0x5: "B", 0x6: "H", 0x7: "I"}  # mappable CANopen integer types
_RPDO_COMM, _RPDO_MAP, _TPDO_COMM, _TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
_I32 = (-(1 << 31), (1 << 31) - 1)
_I16 = (-(1 << 15), (1 << 15) - 1)

Key = tuple[int, int]


class SdoAbort(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = code


class _Pdo:
    """One PDO as configured now (communication + mapping), compiled for encoding / decoding."""

    __slots__ = ("number", "rx", "cob_id", "enabled", "trans_type", "event_timer_ms", "keys", "bits", "struct",
                 "packer", "length", "count", "last_rx_ns")

    def __init__(self, number: int, rx: bool) -> None:
        self.number, self.rx = number, rx
        self.count = 0  # SYNCs since the last transmission (TPDO)
        self.last_rx_ns: int | None = None  # RPDO timeout arming


class _Axis:
    """The CiA 402 side of one axis: its object keys (axis a at 0x6000 + 0x800 * a, 0x2071 + 0x800 * a),
    power state and fault-reaction ramp. A single-axis drive has one, a multi-axis drive one per joint."""

    __slots__ = ("axis", "cw", "sw", "err", "mode", "mode_disp", "pos", "vel", "tq_actual", "tq", "tq_wide",
                 "max_tq", "state", "ramp_sign", "ramp_torque", "tq_key")

    def __init__(self, axis: int) -> None:
        o = AXIS_OFFSET * axis
        self.axis = axis
        self.cw, self.sw, self.err = (0x6040 + o, 0), (0x6041 + o, 0), (0x603F + o, 0)
        self.mode, self.mode_disp = (0x6060 + o, 0), (0x6061 + o, 0)
        self.pos, self.vel, self.tq_actual = (0x6064 + o, 0), (0x606C + o, 0), (0x6077 + o, 0)
        self.tq, self.tq_wide, self.max_tq = (0x6071 + o, 0), (0x2071 + o, 0), (0x6072 + o, 0)
        self.state = NOT_READY_TO_SWITCH_ON
        self.ramp_sign = 0
        self.ramp_torque = 0
        self.tq_key = self.tq


class Drive:
    """The emulated CiA 402 drive of one joint, or (packed / fd layouts) the multi-axis drive of all joints.
    See the module docstring."""

    def __init__(self, node: int, *, values: Mapping[int | Key, Any] | None = None,
                 layout: Layout | None = None, eds: str | Path | None = None) -> None:
        if isinstance(node, bool) or not isinstance(node, int) or not 1 <= node <= MAX_NODE_ID:
            raise ConfigError(f"drive: node id {node!r} is not an integer in 1..{MAX_NODE_ID}")
        self.node = node
        self.layout = layout if layout is not None else Layout.build(node)
        if node not in self.layout.nodes:
            raise ConfigError(f"drive {node}: not a node of layout {self.layout!r}")
        # the packed / fd layouts: one CiA 402 multi-axis drive (axis a at 0x6000 + 0x800 * a), its EDS
        # generated from hil_drive.eds (hil.drive.eds); bit-wise PDO mapping, CAN FD PDOs in the fd layout
        self.multi_axis = self.layout.name != "cia402"
        self.fd = self.layout.name == "fd"
        if self.multi_axis:
            check_multi_axis_layout(self.layout, node)
        eds_name = Path(eds).name if eds is not None else ("hil_drive.eds (multi-axis)" if self.multi_axis
                                                           else EDS_PATH.name)
        try:
            if eds is None and self.multi_axis:
                self.od = import_multi_axis_od(self.layout, node)
            else:
                self.od = import_od(str(eds if eds is not None else EDS_PATH), node)
        except Exception as e:  # noqa: BLE001  (any parse problem is a bad file)
            raise ConfigError(f"drive {node}: cannot read the EDS {eds if eds is not None else eds_name}: {e}") from None
        self._vars: dict[Key, ODVariable] = {}
        for index in self.od:
            obj = self.od[index]
            if isinstance(obj, (ODRecord, ODArray)):
                for sub in obj.subindices:
                    self._vars[(index, sub)] = obj.subindices[sub]
            else:
                self._vars[(index, 0)] = obj
        self._defaults: dict[Key, Any] = {k: v.default for k, v in self._vars.items()}
        self._stored: dict[Key, Any] = {}
        for key, value in (values or {}).items():
            k = key if isinstance(key, tuple) else (key, 0)
            if len(k) != 2 or not all(isinstance(x, int) and not isinstance(x, bool) for x in k):
                raise ConfigError(f"drive {node}: object key {key!r} is not an index or an (index, subindex) pair")
            var = self._vars.get(k)
            if var is None:
                raise ConfigError(f"drive {node}: object 0x{k[0]:04X}:{k[1]} is not in the EDS {eds_name}")
            try:
                var.encode_raw(value)
            except Exception:  # noqa: BLE001
                raise ConfigError(f"drive {node}: value {value!r} does not fit object 0x{k[0]:04X}:{k[1]} "
                                  f"({var.name})") from None
            self._stored[k] = value
        self._check_layout()
        if not self.multi_axis and self.layout.torque_bits == 32:  # the documented wider integer: RPDO1 maps 0x2071 (INT32)
            self._stored.setdefault((0x1600, 1), 0x2071_0020)
        self._sdo_rx = COB_SDO_RX_BASE + node
        self.nmt_state: int | None = None  # None: not powered
        self.n_axes = self.layout.n_joints if self.multi_axis else 1
        self._axes = [_Axis(a) for a in range(self.n_axes)]
        self._cw_axis = {ax.cw: ax for ax in self._axes}
        self._mode_axis = {ax.mode: ax for ax in self._axes}
        # PDO limits: a classic frame holds 64 bits, a CAN FD frame 512; a mapping at most 64 entries
        self._pdo_bits = 512 if self.fd else 64
        self._v: dict[Key, Any] = {}
        self._reset_values(all_values=True)
        self._check_default_mapping()

    # --- public API --------------------------------------------------------------------------------

    @property
    def state(self) -> str:
        """The CiA 402 power state (of axis 1 in a multi-axis drive: see `axis_states`)."""
        return self._axes[0].state

    @property
    def axis_states(self) -> tuple[str, ...]:
        return tuple(ax.state for ax in self._axes)

    @property
    def torque_enabled(self) -> bool:
        """Power stage on: OPERATION ENABLED, or braking in QUICK STOP ACTIVE / FAULT REACTION ACTIVE (axis 1)."""
        return self._axes[0].state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE)

    @property
    def axis_torque_enabled(self) -> tuple[bool, ...]:
        return tuple(ax.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE) for ax in self._axes)

    @property
    def target_torque_counts(self) -> int:
        """The torque the plant applies now, in torque counts (0x6071 limited by 0x6072 in OPERATION ENABLED;
        0x2071, the INT32 target torque of a layout with torque_bits 32, unlimited by the drive). Axis 1 of
        a multi-axis drive: see `target_torques`."""
        return self._axis_torque(self._axes[0])

    @property
    def target_torques(self) -> tuple[int, ...]:
        """Per axis, the torque the plant applies now (see `target_torque_counts`)."""
        return tuple(self._axis_torque(ax) for ax in self._axes)

    def _axis_torque(self, ax: _Axis) -> int:
        st = ax.state
        if st == OPERATION_ENABLED:
            if self._v[ax.mode_disp] != MODE_CST:
                return 0
            tq = self._v[ax.tq_key]
            if ax.tq_key != ax.tq:
                return tq  # the INT32 target torque 0x2071: the plant's actuator range limits it
            lim = self._v[ax.max_tq]
            return lim if tq > lim else -lim if tq < -lim else tq
        if st in (QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE):
            return ax.ramp_torque
        return 0

    @property
    def statusword(self) -> int:
        return self._v[(0x6041, 0)]

    @property
    def error_code(self) -> int:
        return self._v[(0x603F, 0)]

    def value(self, index: int, subindex: int = 0) -> Any:
        """Current value of an object (as an SDO upload would return it)."""
        return self._v[(index, subindex)]

    def set_actuals(self, pos_counts: int, vel_counts: int, torque_counts: int, axis: int = 0) -> None:
        """Position (0x6064), velocity (0x606C) and applied torque (0x6077) of `axis` for the next TPDOs."""
        lo, hi = _I32
        if not (lo <= pos_counts <= hi and lo <= vel_counts <= hi):
            where = f"drive {self.node}" + (f" axis {axis + 1}" if self.multi_axis else "")
            o = AXIS_OFFSET * axis
            raise HilError(f"{where}: position {pos_counts} or velocity {vel_counts} counts outside "
                           f"INT32 (0x{0x6064 + o:04X} / 0x{0x606C + o:04X}): use a coarser encoder resolution")
        ax = self._axes[axis]
        v = self._v
        v[ax.pos] = pos_counts
        v[ax.vel] = vel_counts
        v[ax.tq_actual] = max(_I16[0], min(_I16[1], torque_counts))
        if ax.ramp_sign and (vel_counts > 0) - (vel_counts < 0) != ax.ramp_sign:
            self._end_ramp(ax)

    def set_axes_actuals(self, pos_counts, vel_counts, torque_counts) -> None:
        """`set_actuals` of every axis (a multi-axis drive: one value per joint)."""
        for a, (p, vel, tq) in enumerate(zip(pos_counts, vel_counts, torque_counts)):
            self.set_actuals(p, vel, tq, a)

    def power_on(self, t_ns: int) -> list[can.Message]:
        """Power-on (or reset node): boot-up message, then pre-operational."""
        self._reset_values(all_values=True)
        return self._boot(t_ns)

    def on_time(self, t_ns: int) -> list[can.Message]:
        """Heartbeat production and the watchdogs, at time t_ns."""
        out: list[can.Message] = []
        if self.nmt_state is None:
            out += self.power_on(t_ns)
        self._poll(t_ns, out)
        return out

    def on_frame(self, t_ns: int, msg: can.Message) -> list[can.Message]:
        """Process one received frame at time t_ns; returns the frames to send (responses, TPDOs, EMCYs)."""
        out: list[can.Message] = []
        if self.nmt_state is None:
            out += self.power_on(t_ns)
        self._poll(t_ns, out)  # timeouts that expired before this frame come first
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return out
        cid = msg.arbitration_id
        data = msg.data
        nmt = self.nmt_state
        if cid == COB_SYNC:
            if nmt == NMT_OPERATIONAL:
                self._on_sync(t_ns, out)
        elif cid == self._sdo_rx:
            if nmt in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL) and len(data) == 8:
                self._on_sdo(t_ns, bytes(data), out)
        elif cid == COB_NMT:
            if len(data) == 2 and data[1] in (0, self.node):
                self._on_nmt(t_ns, data[0], out)
        elif cid in self._rpdo_by_cob:
            if nmt == NMT_OPERATIONAL:
                self._on_rpdo(t_ns, self._rpdo_by_cob[cid], bytes(data), out)
        elif cid == self._hb_consumer_cob:
            self._hb_last_ns = t_ns
        return out

    # --- NMT -----------------------------------------------------------------------------------------

    def _boot(self, t_ns: int) -> list[can.Message]:
        self.nmt_state = NMT_PRE_OPERATIONAL
        self._hb_next_ns = t_ns + self._hb_period_ns()
        self._sync_last_ns = None
        self._hb_last_ns = None
        for p in self._pdos:
            p.last_rx_ns = None
            p.count = 0
        return [self.layout.encode_heartbeat(self.node, NMT_BOOT_UP)]

    def _on_nmt(self, t_ns: int, command: int, out: list[can.Message]) -> None:
        was = self.nmt_state
        if command == NMT_START:
            self.nmt_state = NMT_OPERATIONAL
            for p in self._pdos:
                p.count = 0
        elif command == NMT_STOP:
            self.nmt_state = NMT_STOPPED
        elif command == NMT_ENTER_PRE_OPERATIONAL:
            self.nmt_state = NMT_PRE_OPERATIONAL
        elif command == NMT_RESET_NODE:
            out += self.power_on(t_ns)
        elif command == NMT_RESET_COMMUNICATION:
            self._reset_values(all_values=False)
            out += self._boot(t_ns)
        if was == NMT_OPERATIONAL and self.nmt_state != NMT_OPERATIONAL:
            self._sync_last_ns = None
            for p in self._pdos:
                p.last_rx_ns = None
            for ax in self._axes:
                if ax.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE):
                    self._set_state(ax, SWITCH_ON_DISABLED if ax.state != FAULT_REACTION_ACTIVE else FAULT)

    def _hb_period_ns(self) -> int:
        return self._v[(0x1017, 0)] * 1_000_000

    # --- time-driven: heartbeat production, watchdogs ------------------------------------------------

    def _poll(self, t: int, out: list[can.Message]) -> None:
        period = self._hb_period_ns()
        if period and t >= self._hb_next_ns:
            out.append(self.layout.encode_heartbeat(self.node, self.nmt_state))
            self._hb_next_ns += period
            if self._hb_next_ns <= t:
                self._hb_next_ns = t + period
        if self._hb_last_ns is not None and self._hb_timeout_ns and t - self._hb_last_ns > self._hb_timeout_ns:
            self._hb_last_ns = None  # re-armed by the next heartbeat of the master
            self._fault(EMCY_HEARTBEAT, out, vendor=self._hb_consumer_cob - COB_HEARTBEAT_BASE)
        if self.nmt_state != NMT_OPERATIONAL:
            return
        if self._sync_last_ns is not None:
            limit = self._v[(0x1006, 0)] * 1000 * self._v[(0x2002, 0)]
            if limit and t - self._sync_last_ns > limit:
                self._sync_last_ns = None
                self._fault(EMCY_COMMUNICATION, out, vendor=1)
        for p in self._rpdos:
            if p.last_rx_ns is not None and p.event_timer_ms and t - p.last_rx_ns > p.event_timer_ms * 1_000_000:
                p.last_rx_ns = None
                self._fault(EMCY_RPDO_TIMEOUT, out, vendor=p.number)

    # --- PDOs ----------------------------------------------------------------------------------------

    def _on_sync(self, t: int, out: list[can.Message]) -> None:
        self._sync_last_ns = t
        v = self._v
        for p in self._rpdos:  # synchronous RPDO data takes effect at this SYNC
            pending = self._pending.pop(p.number, None)
            if pending is not None:
                self._apply_rpdo(t, p, pending, out)
        for p in self._tpdos:
            if not p.enabled:
                continue
            p.count += 1
            if p.count >= p.trans_type:
                p.count = 0
                if p.packer is None:
                    data = p.struct.pack(*[v[k] for k in p.keys])
                    out.append(can.Message(arbitration_id=p.cob_id, data=data, dlc=p.length, is_extended_id=False))
                else:  # multi-axis: the codec's packer of the mapping (bit-wise, CAN FD padded)
                    try:
                        data = p.packer.pack([v[k] for k in p.keys])
                    except CodecError as e:
                        raise HilError(f"drive {self.node}: TPDO{p.number}: {e}") from None
                    out.append(can.Message(arbitration_id=p.cob_id, data=data, dlc=p.length, is_extended_id=False,
                                           is_fd=self.fd, bitrate_switch=self.fd))

    def _on_rpdo(self, t: int, p: _Pdo, data: bytes, out: list[can.Message]) -> None:
        if len(data) != p.length:
            code = EMCY_PDO_LENGTH if len(data) < p.length else EMCY_PDO_LENGTH_EXCEEDED
            self._emcy(code, ERR_GENERIC | ERR_COMMUNICATION, out, vendor=len(data))
            return
        p.last_rx_ns = t
        values = p.struct.unpack(data) if p.packer is None else p.packer.unpack(data)
        if p.trans_type <= 240:
            self._pending[p.number] = values
        else:
            self._apply_rpdo(t, p, values, out)

    def _apply_rpdo(self, t: int, p: _Pdo, values: tuple[int, ...], out: list[can.Message]) -> None:
        for key, value in zip(p.keys, values):
            if key in self._cw_axis:
                self._controlword(self._cw_axis[key], value, out)
            elif key in self._mode_axis:
                if value in MODES:
                    self._v[key] = value
                    self._v[self._mode_axis[key].mode_disp] = value
            else:
                self._v[key] = value

    def _compile_pdos(self) -> None:
        v = self._v
        self._pdos: list[_Pdo] = []
        for comm, mapping, rx in ((_RPDO_COMM, _RPDO_MAP, True), (_TPDO_COMM, _TPDO_MAP, False)):
            for i in range(512):
                if (comm + i, 1) not in v:
                    continue
                p = _Pdo(i + 1, rx)
                cob = v[(comm + i, 1)]
                p.cob_id = cob & 0x7FF
                p.enabled = not cob & PDO_INVALID
                p.trans_type = v[(comm + i, 2)]
                p.event_timer_ms = v.get((comm + i, 5), 0)
                entries = [v[(mapping + i, s)] for s in range(1, v[(mapping + i, 0)] + 1)]
                p.keys = [(e >> 16, (e >> 8) & 0xFF) for e in entries]
                p.bits = [e & 0xFF for e in entries]
                if self.multi_axis:  # bit-wise mapping: entry length = field width, packed by the codec
                    p.struct = None
                    p.packer = self._pdo_packer(p, entries)
                    p.length = p.packer.length
                else:
                    p.packer = None
                    p.struct = struct.Struct("<" + "".join(_STRUCT[self._vars[k].data_type] for k in p.keys))
                    p.length = p.struct.size
                self._pdos.append(p)
        old = {(p.rx, p.number): p for p in getattr(self, "_rpdos", []) + getattr(self, "_tpdos", [])}
        for p in self._pdos:
            if (p.rx, p.number) in old:
                p.last_rx_ns = old[(p.rx, p.number)].last_rx_ns
        self._rpdos = [p for p in self._pdos if p.rx]
        self._tpdos = [p for p in self._pdos if not p.rx]
        self._rpdo_by_cob = {p.cob_id: p for p in self._rpdos if p.enabled}
        # the target torque of each axis: 0x6071, or the INT32 0x2071 where an enabled RPDO maps it
        mapped = {k for p in self._rpdos if p.enabled for k in p.keys}
        for ax in self._axes:
            ax.tq_key = ax.tq_wide if ax.tq_wide in mapped else ax.tq
        self._pending: dict[int, tuple[int, ...]] = {}

    def _pdo_packer(self, p: _Pdo, entries: list[int]):
        """The codec's packer (hil.protocol) of a multi-axis PDO: fields at the mapping's bit offsets, the
        payload rounded up to whole bytes (and to the next CAN FD length in the fd layout)."""
        fields, start = [], 0
        for e in entries:
            var = self._vars[(e >> 16, (e >> 8) & 0xFF)]
            bits = e & 0xFF
            fields.append(FieldSpec(var.name.replace(" ", "_"), "od", -1, start, bits,
                                    var.data_type in (0x2, 0x3, 0x4)))
            start += bits
        n_bytes = (start + 7) // 8
        length = fd_length(n_bytes) if self.fd else n_bytes
        kind = COMMAND if p.rx else FEEDBACK
        spec = FrameSpec(f"{'R' if p.rx else 'T'}PDO{p.number}_{self.node}", kind, p.cob_id, self.node, length,
                         self.fd, tuple(fields), "", "")
        return spec.packer

    def _check_layout(self) -> None:
        lo = self.layout
        if self.multi_axis:
            return  # checked by hil.drive.eds.check_layout
        if lo.name != "cia402" or (lo.pos_bits, lo.vel_bits) != (32, 32) or lo.torque_bits not in (16, 32):
            raise ConfigError(f"drive {self.node}: the emulated drives speak the cia402 layout with CiA 402 field "
                              f"sizes (32/32/16 bits, or torque INT32 in 0x2071), not {lo!r}")

    def _check_default_mapping(self) -> None:
        """The EDS's default PDOs must be the layout's TPDO1_n / RPDO1_n (same COB-IDs, objects, sizes)."""
        tb = self.layout.torque_bits
        for frames, pdos in ((self.layout.feedback_frames, self._tpdos), (self.layout.command_frames, self._rpdos)):
            for spec in frames:
                if spec.node != self.node:
                    continue
                want = [(axis_index(mapped_object(f.quantity, f.bits, tb), f.joint if self.multi_axis else 0), 0, f.bits)
                        for f in spec.fields]
                have = [p for p in pdos if p.enabled and p.cob_id == spec.cob_id]
                got = [(i, s, b) for (i, s), b in zip(have[0].keys, have[0].bits)] if have else None
                if have and have[0].length != spec.length:
                    got = None
                if got != want or [f.start for f in spec.fields] != [sum(b for *_, b in want[:k]) for k in range(len(want))]:
                    raise ConfigError(f"drive {self.node}: the EDS's default PDO mapping {got} does not match the "
                                      f"layout's {spec.name} {want}")

    def pdo_mapping(self, rx: bool, number: int = 1) -> tuple[int, bool, int, list[tuple[int, int, int]]]:
        """(COB-ID, enabled, transmission type, [(index, subindex, bits)]) of RPDOn / TPDOn now."""
        for p in self._rpdos if rx else self._tpdos:
            if p.number == number:
                return p.cob_id, p.enabled, p.trans_type, [(i, s, b) for (i, s), b in zip(p.keys, p.bits)]
        raise KeyError(f"{'R' if rx else 'T'}PDO{number}")

    # --- CiA 402 power state machine ---------------------------------------------------------------

    def _set_state(self, ax: _Axis, state: str) -> None:
        ax.state = state
        self._v[ax.sw] = STATUSWORD[state] | SW_REMOTE
        if state not in (QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE):
            ax.ramp_sign = 0
            ax.ramp_torque = 0

    def _controlword(self, ax: _Axis, cw: int, out: list[can.Message]) -> None:
        prev = self._v[ax.cw]
        self._v[ax.cw] = cw
        st = ax.state
        if st == FAULT:
            if cw & CW_FAULT_RESET and not prev & CW_FAULT_RESET:  # transition 15 on the rising edge
                self._v[ax.err] = 0
                self._set_state(ax, SWITCH_ON_DISABLED)
                if all(a.state != FAULT for a in self._axes):  # the node's error register: no axis in fault
                    self._v[(0x1001, 0)] = 0
                    self._emcy(EMCY_ERROR_RESET, 0, out)
            return
        if st in (FAULT_REACTION_ACTIVE, NOT_READY_TO_SWITCH_ON) or cw & CW_FAULT_RESET:
            return
        disable_voltage = not cw & 0x02
        quick_stop = cw & 0x06 == 0x02
        shutdown = cw & 0x07 == 0x06
        switch_on = cw & 0x0F == 0x07
        enable = cw & 0x0F == 0x0F
        if st == SWITCH_ON_DISABLED:
            if shutdown:
                self._set_state(ax, READY_TO_SWITCH_ON)  # 2
        elif st == READY_TO_SWITCH_ON:
            if switch_on:
                self._set_state(ax, SWITCHED_ON)  # 3
            elif enable:
                self._set_state(ax, OPERATION_ENABLED)  # 3 + 4
            elif disable_voltage or quick_stop:
                self._set_state(ax, SWITCH_ON_DISABLED)  # 7
        elif st == SWITCHED_ON:
            if enable:
                self._set_state(ax, OPERATION_ENABLED)  # 4
            elif shutdown:
                self._set_state(ax, READY_TO_SWITCH_ON)  # 6
            elif disable_voltage or quick_stop:
                self._set_state(ax, SWITCH_ON_DISABLED)  # 10
        elif st == OPERATION_ENABLED:
            if switch_on:
                self._set_state(ax, SWITCHED_ON)  # 5
            elif shutdown:
                self._set_state(ax, READY_TO_SWITCH_ON)  # 8
            elif disable_voltage:
                self._set_state(ax, SWITCH_ON_DISABLED)  # 9
            elif quick_stop:
                self._start_ramp(ax, QUICK_STOP_ACTIVE)  # 11
        elif st == QUICK_STOP_ACTIVE:
            if disable_voltage:
                self._set_state(ax, SWITCH_ON_DISABLED)  # 12
            elif enable:
                self._set_state(ax, OPERATION_ENABLED)  # 16

    def _start_ramp(self, ax: _Axis, state: str) -> None:
        self._set_state(ax, state)
        vel = self._v[ax.vel]
        sign = (vel > 0) - (vel < 0)
        brake = min(self._v[(0x2001, 0)], self._v[ax.max_tq], _I16[1])
        if brake == 0 or sign == 0:
            self._end_ramp(ax)
            return
        ax.ramp_sign = sign
        ax.ramp_torque = -sign * brake

    def _end_ramp(self, ax: _Axis) -> None:
        if ax.state == QUICK_STOP_ACTIVE:
            self._set_state(ax, SWITCH_ON_DISABLED)  # quick stop option code 2: stop, then switch on disabled
        elif ax.state == FAULT_REACTION_ACTIVE:
            self._set_state(ax, FAULT)  # 14
        else:
            ax.ramp_sign = 0

    def _fault(self, code: int, out: list[can.Message], vendor: int = 0) -> None:
        """A node-wide fault (heartbeat, SYNC watchdog, RPDO timeout): one EMCY, every axis's fault reaction."""
        for ax in self._axes:
            self._v[ax.err] = code
        self._v[(0x1001, 0)] |= ERR_GENERIC | ERR_COMMUNICATION
        self._emcy(code, self._v[(0x1001, 0)], out, vendor)
        for ax in self._axes:
            if ax.state not in (FAULT, FAULT_REACTION_ACTIVE):
                self._start_ramp(ax, FAULT_REACTION_ACTIVE)  # 13

    def _emcy(self, code: int, register: int, out: list[can.Message], vendor: int = 0) -> None:
        if self.nmt_state in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL):
            out.append(self.layout.encode_emcy(self.node, code, register, vendor))

    # --- object dictionary values --------------------------------------------------------------------

    def _reset_values(self, all_values: bool) -> None:
        for k, d in self._defaults.items():
            if all_values or 0x1000 <= k[0] <= 0x1FFF:
                self._v[k] = self._stored.get(k, d)
        if all_values:
            for ax in self._axes:
                self._set_state(ax, NOT_READY_TO_SWITCH_ON)
                self._set_state(ax, SWITCH_ON_DISABLED)  # transition 1: automatic after initialisation
                self._v[ax.mode_disp] = self._v[ax.mode] if self._v[ax.mode] in MODES else 0
        self._seg: dict[str, Any] | None = None
        self._compile_pdos()
        self._configure_consumer()

    def _configure_consumer(self) -> None:
        hb = self._v.get((0x1016, 1), 0)
        node, ms = (hb >> 16) & 0xFF, hb & 0xFFFF
        self._hb_consumer_cob = COB_HEARTBEAT_BASE + node if node and ms else -1
        self._hb_timeout_ns = ms * 1_000_000 if node else 0
        self._hb_last_ns = None

    # --- SDO server ----------------------------------------------------------------------------------

    def _on_sdo(self, t: int, req: bytes, out: list[can.Message]) -> None:
        ccs = req[0] >> 5
        index, sub = req[1] | req[2] << 8, req[3]
        try:
            if ccs == 4:  # abort from the client
                self._seg = None
                return
            if ccs == 2:
                resp = self._upload_initiate(index, sub)
            elif ccs == 3:
                resp = self._upload_segment(req)
            elif ccs == 1:
                resp = self._download_initiate(t, index, sub, req, out)
            elif ccs == 0:
                resp = self._download_segment(t, req, out)
                if self._seg is not None:
                    index, sub = self._seg["key"]
            else:
                raise SdoAbort(ABORT_COMMAND)
        except SdoAbort as a:
            if ccs in (0, 3) and self._seg is not None:
                index, sub = self._seg["key"]
            self._seg = None
            resp = bytes([0x80, index & 0xFF, index >> 8, sub]) + a.code.to_bytes(4, "little")
        out.append(self.layout.encode_sdo_response(self.node, resp))

    def _var(self, index: int, sub: int) -> ODVariable:
        var = self._vars.get((index, sub))
        if var is None:
            raise SdoAbort(ABORT_NO_SUBINDEX if index in self.od else ABORT_NO_OBJECT)
        return var

    def _upload_initiate(self, index: int, sub: int) -> bytes:
        var = self._var(index, sub)
        if not var.readable:
            raise SdoAbort(ABORT_WRITE_ONLY)
        value = self._v[(index, sub)]
        data = var.encode_raw(value)
        head = bytes([0, index & 0xFF, index >> 8, sub])
        if len(data) <= 4:
            return bytes([0x43 | (4 - len(data)) << 2]) + head[1:] + data.ljust(4, b"\0")
        self._seg = {"up": True, "key": (index, sub), "data": data, "pos": 0, "toggle": 0}
        return bytes([0x41]) + head[1:] + len(data).to_bytes(4, "little")

    def _upload_segment(self, req: bytes) -> bytes:
        seg = self._seg
        if seg is None or not seg["up"]:
            raise SdoAbort(ABORT_COMMAND)
        toggle = (req[0] >> 4) & 1
        if toggle != seg["toggle"]:
            raise SdoAbort(ABORT_TOGGLE)
        chunk = seg["data"][seg["pos"]: seg["pos"] + 7]
        seg["pos"] += len(chunk)
        last = seg["pos"] >= len(seg["data"])
        seg["toggle"] ^= 1
        if last:
            self._seg = None
        return bytes([toggle << 4 | (7 - len(chunk)) << 1 | int(last)]) + chunk.ljust(7, b"\0")

    def _download_initiate(self, t: int, index: int, sub: int, req: bytes, out: list[can.Message]) -> bytes:
        var = self._var(index, sub)
        if not var.writable:
            raise SdoAbort(ABORT_READ_ONLY)
        expedited, sized = req[0] & 0x02, req[0] & 0x01
        ok = bytes([0x60, index & 0xFF, index >> 8, sub, 0, 0, 0, 0])
        if expedited:
            n = 4 - ((req[0] >> 2) & 3) if sized else (len(var) // 8 if var.fixed_size else 4)
            self._write(t, (index, sub), req[4:4 + n], out)
            return ok
        size = int.from_bytes(req[4:8], "little") if sized else None
        if size is not None and var.fixed_size and size != len(var) // 8:
            raise SdoAbort(ABORT_LENGTH)
        self._seg = {"up": False, "key": (index, sub), "data": bytearray(), "size": size, "toggle": 0}
        return ok

    def _download_segment(self, t: int, req: bytes, out: list[can.Message]) -> bytes:
        seg = self._seg
        if seg is None or seg["up"]:
            raise SdoAbort(ABORT_COMMAND)
        toggle = (req[0] >> 4) & 1
        if toggle != seg["toggle"]:
            raise SdoAbort(ABORT_TOGGLE)
        n = 7 - ((req[0] >> 1) & 7)
        seg["data"] += req[1:1 + n]
        seg["toggle"] ^= 1
        if req[0] & 0x01:  # last segment
            if seg["size"] is not None and seg["size"] != len(seg["data"]):
                raise SdoAbort(ABORT_LENGTH)
            self._write(t, seg["key"], bytes(seg["data"]), out)
            self._seg = None
        return bytes([0x20 | toggle << 4]) + bytes(7)

    def _write(self, t: int, key: Key, data: bytes, out: list[can.Message]) -> None:
        """An SDO download of `data` into `key`: checks, then the write and its effects."""
        var = self._vars[key]
        if var.fixed_size and len(data) != len(var) // 8:
            raise SdoAbort(ABORT_LENGTH)
        value = var.decode_raw(data)
        index, sub = key
        if (var.min is not None and value < var.min) or (var.max is not None and value > var.max):
            raise SdoAbort(ABORT_VALUE_RANGE)
        if 0x1400 <= index <= 0x1BFF:
            self._write_pdo_parameter(key, value)
            return
        if key in self._cw_axis:
            self._controlword(self._cw_axis[key], value, out)
            return
        if key in self._mode_axis:
            if value not in MODES:
                raise SdoAbort(ABORT_VALUE_RANGE)
            self._v[self._mode_axis[key].mode_disp] = value
        self._v[key] = value
        if key == (0x1017, 0):
            self._hb_next_ns = t + self._hb_period_ns()
        elif index == 0x1016:
            self._configure_consumer()

    def _write_pdo_parameter(self, key: Key, value: int) -> None:
        index, sub = key
        if self.nmt_state != NMT_PRE_OPERATIONAL:
            raise SdoAbort(ABORT_STATE)
        rx = index < _TPDO_COMM
        base = index & 0xFDFF  # the communication parameter of this PDO (0x16xx -> 0x14xx, 0x1Axx -> 0x18xx)
        comm, mapping = base, base | 0x0200
        v = self._v
        enabled = not v[(comm, 1)] & PDO_INVALID
        if index == comm:
            if sub == 1:
                if value & PDO_EXTENDED or (value & 0x7FF) == 0:
                    raise SdoAbort(ABORT_VALUE_RANGE)
                if enabled and not value & PDO_INVALID and (value & 0x7FF) != (v[key] & 0x7FF):
                    raise SdoAbort(ABORT_VALUE_RANGE)  # the COB-ID of a valid PDO cannot change
            elif sub == 2:
                allowed = (value <= 240 or value in (254, 255)) if rx else 1 <= value <= 240
                if not allowed:
                    raise SdoAbort(ABORT_VALUE_RANGE)
        else:  # mapping parameter
            if enabled:
                raise SdoAbort(ABORT_STATE)
            if sub == 0:
                if value > (64 if self.multi_axis else 8) or (mapping, value) not in v:
                    raise SdoAbort(ABORT_VALUE_RANGE)
                bits = 0
                for s in range(1, value + 1):
                    entry = v[(mapping, s)]
                    self._check_entry(entry, rx)
                    if entry == 0:
                        raise SdoAbort(ABORT_NOT_MAPPABLE)
                    bits += entry & 0xFF
                if bits > self._pdo_bits:
                    raise SdoAbort(ABORT_PDO_LENGTH)
            else:
                if v[(mapping, 0)] != 0:
                    raise SdoAbort(ABORT_STATE)
                self._check_entry(value, rx)
        v[key] = value
        self._compile_pdos()

    def _check_entry(self, entry: int, rx: bool) -> None:
        if entry == 0:
            return
        key = (entry >> 16, (entry >> 8) & 0xFF)
        var = self._vars.get(key)
        bits = entry & 0xFF
        size_ok = 1 <= bits <= len(var) if self.multi_axis and var is not None else var is not None and len(var) == bits
        if (var is None or not var.pdo_mappable or var.data_type not in _STRUCT or not size_ok
                or not (var.writable if rx else var.readable)):
            raise SdoAbort(ABORT_NOT_MAPPABLE)


def scaling_values(scaling: Scaling, joint: int) -> dict[int | Key, int]:
    """Object values that describe the plant boundary of `joint` to a master (see `Drive(values=...)`).

    CiA 402 torque units are per mille of the motor rated torque (0x6076, mN m), so one torque count of
    `scaling.torque_unit_nm` N m is a rated torque of 1000 counts; 0x608F holds the encoder increments per
    joint revolution. Raises ConfigError if a value does not fit its UNSIGNED32.
    """
    rated_mnm = round(scaling.torque_unit_nm[joint] * 1000 * 1000)
    increments = round(scaling.counts_per_rev[joint])
    for what, v in (("rated torque 0x6076 [mN m]", rated_mnm), ("encoder increments 0x608F:1", increments)):
        if not 1 <= v <= 0xFFFF_FFFF:
            raise ConfigError(f"drive {joint + 1}: {what} = {v} does not fit UNSIGNED32 (1..4294967295)")
    return {0x6076: rated_mnm, (0x608F, 1): increments, (0x608F, 2): 1}


class DriveSet:
    """The drives of the plant node: in the cia402 layout one drive per joint (joint j = node j+1); in the
    packed / fd layouts one multi-axis drive (node 1, joint j = axis j at 0x6000 + 0x800 * j).

    Every frame goes to every drive (each ignores what is not addressed to it); the answers come back in
    node order. Per SYNC the plant calls `set_actuals` with its sampled counts *before* `on_frame(t, sync)`,
    so the TPDOs carry the sample of that SYNC; after every frame, `target_torque_counts` is the torque
    to apply from now on (one per joint). `values`: per joint, object values of that joint's drive / axis
    (per-axis objects are moved to the joint's axis; node-wide ones of a multi-axis drive come from joint 1).
    """

    def __init__(self, layout: Layout, values: list[Mapping[int | Key, Any]] | None = None) -> None:
        if values is not None and len(values) != layout.n_joints:
            raise ConfigError(f"drives: {len(values)} value sets for {layout.n_joints} joints")
        self.layout = layout
        self.multi_axis = layout.name != "cia402"
        if not self.multi_axis:
            self.drives = [Drive(j + 1, layout=layout, values=values[j] if values else None)
                           for j in range(layout.n_joints)]
            return
        merged: dict[Key, Any] = {}
        for j, vals in enumerate(values or []):
            for key, value in vals.items():
                k = key if isinstance(key, tuple) else (key, 0)
                if is_axis_object(k[0]):
                    merged[(axis_index(k[0], j), k[1])] = value
                elif j == 0:
                    merged[k] = value
        (node,) = layout.nodes[:1] or (1,)
        self.drives = [Drive(node, layout=layout, values=merged)]
        self._drive = self.drives[0]

    def power_on(self, t_ns: int) -> list[can.Message]:
        return [m for d in self.drives for m in d.power_on(t_ns)]

    def on_frame(self, t_ns: int, msg: can.Message) -> list[can.Message]:
        return [m for d in self.drives for m in d.on_frame(t_ns, msg)]

    def on_time(self, t_ns: int) -> list[can.Message]:
        return [m for d in self.drives for m in d.on_time(t_ns)]

    def set_actuals(self, pos_counts, vel_counts, torque_counts) -> None:
        if self.multi_axis:
            self._drive.set_axes_actuals(pos_counts, vel_counts, torque_counts)
            return
        for d, p, v, tq in zip(self.drives, pos_counts, vel_counts, torque_counts):
            d.set_actuals(p, v, tq)

    @property
    def target_torque_counts(self) -> tuple[int, ...]:
        if self.multi_axis:
            return self._drive.target_torques
        return tuple(d.target_torque_counts for d in self.drives)

    @property
    def torque_enabled(self) -> tuple[bool, ...]:
        if self.multi_axis:
            return self._drive.axis_torque_enabled
        return tuple(d.torque_enabled for d in self.drives)


def can_emulate(layout: Layout) -> bool:
    """The plant can run emulated drives for `layout`: always in cia402 (one per joint); in packed / fd if
    one CiA 402 multi-axis drive carries it (at most 8 axes, PDOs on node 1 only, fields of <= 32 bits)."""
    if layout.name == "cia402":
        return True  # (a cia402 layout with wider fields is refused by the drive with one line)
    try:
        check_multi_axis_layout(layout, 1)
    except ConfigError:
        return False
    return True
