"""One emulated CiA 301 / CiA 402 torque drive: frames in, frames out, time passed in by the caller.

A `Drive` is the CANopen node of one joint (node id n): its object dictionary comes from the shipped
EDS (`hil_drive.eds`, read by `canopen.objectdictionary.import_od`); it answers SDO requests, follows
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
from ..protocol.codec import COB_HEARTBEAT_BASE, COB_SDO_RX_BASE, MAX_NODE_ID, POS, TORQUE, VEL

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

    __slots__ = ("number", "rx", "cob_id", "enabled", "trans_type", "event_timer_ms", "keys", "struct",
                 "length", "count", "last_rx_ns")

    def __init__(self, number: int, rx: bool) -> None:
        self.number, self.rx = number, rx
        self.count = 0  # SYNCs since the last transmission (TPDO)
        self.last_rx_ns: int | None = None  # RPDO timeout arming


class Drive:
    """The emulated CiA 402 drive of one joint. See the module docstring."""

    def __init__(self, node: int, *, values: Mapping[int | Key, Any] | None = None,
                 layout: Layout | None = None, eds: str | Path = EDS_PATH) -> None:
        if isinstance(node, bool) or not isinstance(node, int) or not 1 <= node <= MAX_NODE_ID:
            raise ConfigError(f"drive: node id {node!r} is not an integer in 1..{MAX_NODE_ID}")
        self.node = node
        self.layout = layout if layout is not None else Layout.build(node)
        if node not in self.layout.nodes:
            raise ConfigError(f"drive {node}: not a node of layout {self.layout!r}")
        try:
            self.od = import_od(str(eds), node)
        except Exception as e:  # noqa: BLE001  (any parse problem is a bad file)
            raise ConfigError(f"drive {node}: cannot read the EDS {eds}: {e}") from None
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
                raise ConfigError(f"drive {node}: object 0x{k[0]:04X}:{k[1]} is not in the EDS {Path(eds).name}")
            try:
                var.encode_raw(value)
            except Exception:  # noqa: BLE001
                raise ConfigError(f"drive {node}: value {value!r} does not fit object 0x{k[0]:04X}:{k[1]} "
                                  f"({var.name})") from None
            self._stored[k] = value
        self._check_layout()
        if self.layout.torque_bits == 32:  # the documented wider integer: RPDO1 maps 0x2071 (INT32)
            self._stored.setdefault((0x1600, 1), 0x2071_0020)
        self._sdo_rx = COB_SDO_RX_BASE + node
        self.nmt_state: int | None = None  # None: not powered
        self.state = NOT_READY_TO_SWITCH_ON
        self._v: dict[Key, Any] = {}
        self._reset_values(all_values=True)
        self._check_default_mapping()

    # --- public API --------------------------------------------------------------------------------

    @property
    def torque_enabled(self) -> bool:
        """Power stage on: OPERATION ENABLED, or braking in QUICK STOP ACTIVE / FAULT REACTION ACTIVE."""
        return self.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE)

    @property
    def target_torque_counts(self) -> int:
        """The torque the plant applies now, in torque counts (0x6071 limited by 0x6072 in OPERATION ENABLED;
        0x2071, the INT32 target torque of a layout with torque_bits 32, unlimited by the drive)."""
        st = self.state
        if st == OPERATION_ENABLED:
            if self._v[(0x6061, 0)] != MODE_CST:
                return 0
            tq = self._v[self._tq_key]
            if self._tq_key != (0x6071, 0):
                return tq  # the INT32 target torque 0x2071: the plant's actuator range limits it
            lim = self._v[(0x6072, 0)]
            return lim if tq > lim else -lim if tq < -lim else tq
        if st in (QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE):
            return self._ramp_torque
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

    def set_actuals(self, pos_counts: int, vel_counts: int, torque_counts: int) -> None:
        """Position (0x6064), velocity (0x606C) and applied torque (0x6077) for the next TPDOs."""
        lo, hi = _I32
        if not (lo <= pos_counts <= hi and lo <= vel_counts <= hi):
            raise HilError(f"drive {self.node}: position {pos_counts} or velocity {vel_counts} counts outside "
                           f"INT32 (0x6064 / 0x606C): use a coarser encoder resolution")
        v = self._v
        v[(0x6064, 0)] = pos_counts
        v[(0x606C, 0)] = vel_counts
        v[(0x6077, 0)] = max(_I16[0], min(_I16[1], torque_counts))
        if self._ramp_sign and (vel_counts > 0) - (vel_counts < 0) != self._ramp_sign:
            self._end_ramp()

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
            if self.state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE):
                self._set_state(SWITCH_ON_DISABLED if self.state != FAULT_REACTION_ACTIVE else FAULT)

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
                data = p.struct.pack(*[v[k] for k in p.keys])
                out.append(can.Message(arbitration_id=p.cob_id, data=data, dlc=p.length, is_extended_id=False))

    def _on_rpdo(self, t: int, p: _Pdo, data: bytes, out: list[can.Message]) -> None:
        if len(data) != p.length:
            code = EMCY_PDO_LENGTH if len(data) < p.length else EMCY_PDO_LENGTH_EXCEEDED
            self._emcy(code, ERR_GENERIC | ERR_COMMUNICATION, out, vendor=len(data))
            return
        p.last_rx_ns = t
        values = p.struct.unpack(data)
        if p.trans_type <= 240:
            self._pending[p.number] = values
        else:
            self._apply_rpdo(t, p, values, out)

    def _apply_rpdo(self, t: int, p: _Pdo, values: tuple[int, ...], out: list[can.Message]) -> None:
        for key, value in zip(p.keys, values):
            if key == (0x6040, 0):
                self._controlword(value, out)
            elif key == (0x6060, 0):
                if value in MODES:
                    self._v[key] = value
                    self._v[(0x6061, 0)] = value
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
        # the target torque: 0x6071, or the INT32 0x2071 where an enabled RPDO maps it
        wide = any((0x2071, 0) in p.keys for p in self._rpdos if p.enabled)
        self._tq_key = (0x2071, 0) if wide else (0x6071, 0)
        self._pending: dict[int, tuple[int, ...]] = {}

    def _check_layout(self) -> None:
        lo = self.layout
        if lo.name != "cia402" or (lo.pos_bits, lo.vel_bits) != (32, 32) or lo.torque_bits not in (16, 32):
            raise ConfigError(f"drive {self.node}: the emulated drives speak the cia402 layout with CiA 402 field "
                              f"sizes (32/32/16 bits, or torque INT32 in 0x2071), not {lo!r}")

    def _check_default_mapping(self) -> None:
        """The EDS's default PDOs must be the layout's TPDO1_n / RPDO1_n (same COB-IDs, objects, sizes)."""
        objects = {POS: 0x6064, VEL: 0x606C, TORQUE: 0x2071 if self.layout.torque_bits == 32 else 0x6071}
        for frames, pdos in ((self.layout.feedback_frames, self._tpdos), (self.layout.command_frames, self._rpdos)):
            for spec in frames:
                if spec.node != self.node:
                    continue
                want = [(objects[f.quantity], 0, f.bits) for f in spec.fields]
                have = [(p.keys, p.length) for p in pdos if p.enabled and p.cob_id == spec.cob_id]
                got = [(i, s, len(self._vars[(i, s)])) for i, s in have[0][0]] if have else None
                if got != want or [f.start for f in spec.fields] != [sum(b for *_, b in want[:k]) for k in range(len(want))]:
                    raise ConfigError(f"drive {self.node}: the EDS's default PDO mapping {got} does not match the "
                                      f"layout's {spec.name} {want}")

    def pdo_mapping(self, rx: bool, number: int = 1) -> tuple[int, bool, int, list[tuple[int, int, int]]]:
        """(COB-ID, enabled, transmission type, [(index, subindex, bits)]) of RPDOn / TPDOn now."""
        for p in self._rpdos if rx else self._tpdos:
            if p.number == number:
                return p.cob_id, p.enabled, p.trans_type, [(i, s, len(self._vars[(i, s)])) for i, s in p.keys]
        raise KeyError(f"{'R' if rx else 'T'}PDO{number}")

    # --- CiA 402 power state machine ---------------------------------------------------------------

    def _set_state(self, state: str) -> None:
        self.state = state
        self._v[(0x6041, 0)] = STATUSWORD[state] | SW_REMOTE
        if state not in (QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE):
            self._ramp_sign = 0
            self._ramp_torque = 0

    def _controlword(self, cw: int, out: list[can.Message]) -> None:
        prev = self._v[(0x6040, 0)]
        self._v[(0x6040, 0)] = cw
        st = self.state
        if st == FAULT:
            if cw & CW_FAULT_RESET and not prev & CW_FAULT_RESET:  # transition 15 on the rising edge
                self._v[(0x603F, 0)] = 0
                self._v[(0x1001, 0)] = 0
                self._set_state(SWITCH_ON_DISABLED)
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
                self._set_state(READY_TO_SWITCH_ON)  # 2
        elif st == READY_TO_SWITCH_ON:
            if switch_on:
                self._set_state(SWITCHED_ON)  # 3
            elif enable:
                self._set_state(OPERATION_ENABLED)  # 3 + 4
            elif disable_voltage or quick_stop:
                self._set_state(SWITCH_ON_DISABLED)  # 7
        elif st == SWITCHED_ON:
            if enable:
                self._set_state(OPERATION_ENABLED)  # 4
            elif shutdown:
                self._set_state(READY_TO_SWITCH_ON)  # 6
            elif disable_voltage or quick_stop:
                self._set_state(SWITCH_ON_DISABLED)  # 10
        elif st == OPERATION_ENABLED:
            if switch_on:
                self._set_state(SWITCHED_ON)  # 5
            elif shutdown:
                self._set_state(READY_TO_SWITCH_ON)  # 8
            elif disable_voltage:
                self._set_state(SWITCH_ON_DISABLED)  # 9
            elif quick_stop:
                self._start_ramp(QUICK_STOP_ACTIVE)  # 11
        elif st == QUICK_STOP_ACTIVE:
            if disable_voltage:
                self._set_state(SWITCH_ON_DISABLED)  # 12
            elif enable:
                self._set_state(OPERATION_ENABLED)  # 16

    def _start_ramp(self, state: str) -> None:
        self._set_state(state)
        vel = self._v[(0x606C, 0)]
        sign = (vel > 0) - (vel < 0)
        brake = min(self._v[(0x2001, 0)], self._v[(0x6072, 0)], _I16[1])
        if brake == 0 or sign == 0:
            self._end_ramp()
            return
        self._ramp_sign = sign
        self._ramp_torque = -sign * brake

    def _end_ramp(self) -> None:
        if self.state == QUICK_STOP_ACTIVE:
            self._set_state(SWITCH_ON_DISABLED)  # quick stop option code 2: stop, then switch on disabled
        elif self.state == FAULT_REACTION_ACTIVE:
            self._set_state(FAULT)  # 14
        else:
            self._ramp_sign = 0

    def _fault(self, code: int, out: list[can.Message], vendor: int = 0) -> None:
        self._v[(0x603F, 0)] = code
        self._v[(0x1001, 0)] |= ERR_GENERIC | ERR_COMMUNICATION
        self._emcy(code, self._v[(0x1001, 0)], out, vendor)
        if self.state not in (FAULT, FAULT_REACTION_ACTIVE):
            self._start_ramp(FAULT_REACTION_ACTIVE)  # 13

    def _emcy(self, code: int, register: int, out: list[can.Message], vendor: int = 0) -> None:
        if self.nmt_state in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL):
            out.append(self.layout.encode_emcy(self.node, code, register, vendor))

    # --- object dictionary values --------------------------------------------------------------------

    def _reset_values(self, all_values: bool) -> None:
        for k, d in self._defaults.items():
            if all_values or 0x1000 <= k[0] <= 0x1FFF:
                self._v[k] = self._stored.get(k, d)
        if all_values:
            self._set_state(NOT_READY_TO_SWITCH_ON)
            self._set_state(SWITCH_ON_DISABLED)  # transition 1: automatic after initialisation
            self._v[(0x6061, 0)] = self._v[(0x6060, 0)] if self._v[(0x6060, 0)] in MODES else 0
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
        if key == (0x6040, 0):
            self._controlword(value, out)
            return
        if key == (0x6060, 0):
            if value not in MODES:
                raise SdoAbort(ABORT_VALUE_RANGE)
            self._v[(0x6061, 0)] = value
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
                if value > 8:
                    raise SdoAbort(ABORT_VALUE_RANGE)
                bits = 0
                for s in range(1, value + 1):
                    entry = v[(mapping, s)]
                    self._check_entry(entry, rx)
                    if entry == 0:
                        raise SdoAbort(ABORT_NOT_MAPPABLE)
                    bits += entry & 0xFF
                if bits > 64:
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
        if (var is None or not var.pdo_mappable or var.data_type not in _STRUCT or len(var) != entry & 0xFF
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
    """The drives of all joints of a cia402 layout (joint j = node j+1), as the plant node holds them.

    Every frame goes to every drive (each ignores what is not addressed to it); the answers come back in
    node order. Per SYNC the plant calls `set_actuals` with its sampled counts *before* `on_frame(t, sync)`,
    so the TPDOs carry the sample of that SYNC; after every frame, `target_torque_counts` is the torque
    to apply from now on.
    """

    def __init__(self, layout: Layout, values: list[Mapping[int | Key, Any]] | None = None) -> None:
        if values is not None and len(values) != layout.n_joints:
            raise ConfigError(f"drives: {len(values)} value sets for {layout.n_joints} joints")
        self.layout = layout
        self.drives = [Drive(j + 1, layout=layout, values=values[j] if values else None)
                       for j in range(layout.n_joints)]

    def power_on(self, t_ns: int) -> list[can.Message]:
        return [m for d in self.drives for m in d.power_on(t_ns)]

    def on_frame(self, t_ns: int, msg: can.Message) -> list[can.Message]:
        return [m for d in self.drives for m in d.on_frame(t_ns, msg)]

    def on_time(self, t_ns: int) -> list[can.Message]:
        return [m for d in self.drives for m in d.on_time(t_ns)]

    def set_actuals(self, pos_counts, vel_counts, torque_counts) -> None:
        for d, p, v, tq in zip(self.drives, pos_counts, vel_counts, torque_counts):
            d.set_actuals(p, v, tq)

    @property
    def target_torque_counts(self) -> tuple[int, ...]:
        return tuple(d.target_torque_counts for d in self.drives)

    @property
    def torque_enabled(self) -> tuple[bool, ...]:
        return tuple(d.torque_enabled for d in self.drives)
