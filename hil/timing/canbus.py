"""CAN / CAN FD wire timing: exact frame lengths from the actual bits, a bus with arbitration, frame loss.

Pure and deterministic: integer nanoseconds in, integer nanoseconds out, no clocks, no threads, no I/O.
Frames are `can.Message` objects (as `hil.protocol.Layout.encode_*` makes them).

Frame length (`frame_bits`)
---------------------------
The bit sequence of the frame is built as ISO 11898-1:2015 transmits it, from the message's real
identifier, flags, DLC and data, and counted:

classical CAN (data and remote frames)
    SOF, identifier (11 bits; or 11 base bits, SRR = 1, IDE = 1, 18 extension bits), RTR, IDE (standard only),
    r1 (extended only), r0, DLC (4), data (0..8 bytes, none in a remote frame), CRC-15 (poly 0x4599, init 0)
    over SOF .. end of data. Dynamic stuffing over SOF .. end of the CRC sequence: after 5 equal bits on the
    wire (stuff bits included) a complement bit is inserted, also after the last CRC bit.
CAN FD (data frames only; ISO 11898-1:2015 "FD frame format")
    SOF, identifier (as above, RTR replaced by RRS = 0), IDE, FDF = 1, res = 0, BRS, ESI, DLC (4), data
    (0..8, 12, 16, 20, 24, 32, 48, 64 bytes). Dynamic stuffing over SOF .. end of data. Then the CRC field:
    stuff count (number of dynamic stuff bits mod 8, Gray coded, plus an even-parity bit) and CRC-17
    (poly 0x1685B, up to 16 bytes) or CRC-21 (poly 0x102899, more), registers initialised to 1 followed by
    zeros, computed over SOF .. end of data *including* the dynamic stuff bits, and over the stuff count.
    Fixed stuff bits (the complement of the previous bit) before the first bit of the CRC field and after
    every 4th bit of it: 6 with CRC-17, 7 with CRC-21. When a dynamic stuff bit follows the last data bit it
    takes the place of the first fixed stuff bit (as the CTU CAN FD core does, its issue #297); this changes
    the stuff count, never the length.
both
    CRC delimiter (1), ACK slot (sent recessive, dominant on the wire when acknowledged), ACK delimiter (1),
    EOF (7), then the 3-bit intermission (IFS).

`FrameBits.wire` is the exact bit string SOF .. EOF as it appears on an acknowledged bus. Checked against:
CRC catalogue check values (CRC-15/CAN, CRC-17/21 CAN-FD), frames captured on a real bus with their
CRC-15, a port of can-utils' exact length algorithm (classical frames), GF(2) division, brute-force
stuffing. No published CAN FD frame with its CRC was found: the FD CRC details (stuff bits and stuff count
covered, initial value) follow the standard's text as read here, and they cannot change an FD frame's length
(the CRC field has fixed stuff bits only), which is all the timing uses.

Durations and rounding (`frame_times_ns`, `frame_duration_ns`)
----------------------------------------------------------------
Nominal bits take 1e9 / bitrate ns each. With FD and BRS the data phase runs at `data_bitrate`: from the
bit after BRS (ESI, or the stuff bit after BRS) to the CRC delimiter included; BRS itself and everything
after the CRC delimiter are nominal (the rate switch is put at the end of those two bits: sample points and
phase segments are not modelled). FD without BRS runs entirely at the nominal rate. The exact (rational)
time from SOF to the end of EOF and to the end of the IFS are each rounded UP to an integer ns (a frame is
never shorter than on the wire; the error is < 1 ns per frame and does not accumulate, because every frame
starts at an integer ns). At 1, 2, 4, 5, 8 Mbit/s and 125/250/500 kbit/s no rounding happens at all.

Bus (`CanBusModel`)
-------------------
Nodes have transmit queues: "fifo" (default: one transmit buffer, frames leave a node in the order it
submitted them, as a controller with a single TX buffer or a FIFO) or "priority" (the node offers its
lowest-identifier pending frame, as a controller with several TX buffers). Whenever the bus is idle, every
node offers its head frame among those submitted at or before that instant; the winner is the one whose
arbitration field (base identifier, RTR/SRR/RRS, IDE, extension, RTR/RRS) is smallest with dominant 0 <
recessive 1, compared bit by bit exactly as the wire does. Consequences: lower identifier wins; a standard
frame beats an extended one with the same base identifier (SRR / IDE are recessive); a data frame beats a
remote frame with the same identifier; a classical and an FD data frame with the same identifier tie in
the arbitration field (a real bus then gives a bit error): the model refuses it (HilError), as it refuses
two nodes sending the same identifier at the same time. Once a frame has started nothing preempts it;
frames queued meanwhile wait for the end of its intermission. Delivery (all receivers at once) = end of
EOF; the bus is free again 3 bits later (end of IFS), when the next arbitration takes place.

Bus load: busy time = SOF .. end of IFS of every frame (the intermission cannot carry another frame).
`busy_fraction(t0, t1)` is the busy time inside [t0, t1) divided by t1 - t0, exact in integer ns.

Use (virtual time): `bus.submit(t, node, msg)` whenever a node queues a frame (t >= bus.now_ns);
`bus.next_delivery_ns()` says when the next frame completes if nothing else is submitted;
`bus.run_until(t)` decides every transmission starting before t and returns the deliveries at or before t,
`Delivery(delivery_ns, start_ns, node, msg)`, in bus order; `transmissions()` also gives lost frames, their
submit instant and bits; `forget_until(t)` drops old history in long runs.

Frame loss (`LossModel`)
------------------------
Per identifier: a probability (a seeded numpy Generator per identifier, so one identifier's pattern does not
depend on how the others interleave), a Gilbert-Elliott two-state burst model, or an explicit schedule of
lost transmission indices. A lost frame occupies the wire for its whole length (SOF .. IFS) and is not
delivered to anyone: the model of a frame corrupted on the wire and sent by a controller in one-shot mode.

Not modelled: error frames and their bus time, automatic retransmission, overload frames, error counters
and error-passive suspend transmission; bit timing (segments, sample point, synchronisation, propagation
delay, the transceiver loop delay and secondary sample point of FD); a node joining arbitration at the third
intermission bit; frames that become pending during another frame's SOF bit (only frames pending at the
exact idle instant arbitrate: simultaneous submissions start synchronously); host-side latencies (driver,
kernel, controller acceptance and transmit scheduling) and the order in which receivers see a frame.
"""

from __future__ import annotations

import bisect
import copy
import operator
import re
from collections.abc import Hashable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from fractions import Fraction
from typing import NamedTuple

import can
import numpy as np

from hil.errors import HilError
from hil.protocol.codec import FD_LENGTHS

NS_PER_S = 1_000_000_000
IFS_BITS = 3
#: bits after the CRC delimiter up to the end of the frame: ACK slot, ACK delimiter, EOF
TAIL_BITS = 1 + 1 + 7

CRC15_POLY, CRC15_WIDTH = 0x4599, 15
CRC17_POLY, CRC17_WIDTH = 0x1685B, 17
CRC21_POLY, CRC21_WIDTH = 0x102899, 21

_FD_DLC = {n: code for code, n in enumerate(FD_LENGTHS)}
QUEUE_POLICIES = ("fifo", "priority")
_CACHE_SIZE = 4096


# --- bits ----------------------------------------------------------------------------------------------


def _crc_table(poly: int, width: int) -> tuple[int, ...]:
    top, mask = 1 << (width - 1), (1 << width) - 1
    table = []
    for byte in range(256):
        r = byte << (width - 8)
        for _ in range(8):
            r = ((r << 1) ^ poly) & mask if r & top else (r << 1) & mask
        table.append(r)
    return tuple(table)


_CRC_TABLES: dict[tuple[int, int], tuple[int, ...]] = {}


def crc(bits: str | Iterable[int], poly: int, width: int, init: int = 0) -> int:
    """CRC of a bit sequence (a '0'/'1' string or 0/1 ints, MSB first; no reflection, no final xor): the
    shift register of ISO 11898-1 (CRC_NXT = next bit xor CRC_RG msb; shift; xor poly if CRC_NXT),
    computed a byte at a time with a table, the remaining bits one by one. width >= 8."""
    text = bits if isinstance(bits, str) else "".join("1" if b else "0" for b in bits)
    table = _CRC_TABLES.get((poly, width))
    if table is None:
        table = _CRC_TABLES[(poly, width)] = _crc_table(poly, width)
    top, mask, shift = 1 << (width - 1), (1 << width) - 1, width - 8
    reg = init
    whole = len(text) // 8 * 8
    if whole:
        for byte in int(text[:whole], 2).to_bytes(whole // 8, "big"):
            reg = ((reg << 8) & mask) ^ table[((reg >> shift) ^ byte) & 0xFF]
    for ch in text[whole:]:
        feedback = bool(reg & top) ^ (ch == "1")
        reg = (reg << 1) & mask
        if feedback:
            reg ^= poly
    return reg


_RUN = re.compile("00000|11111")
_FLIP = {"0": "1", "1": "0"}
_FOUR = {"0": "0000", "1": "1111"}


def stuff(bits: str) -> tuple[str, int, bool]:
    """Dynamic bit stuffing of a '0'/'1' string: (wire bits, number of stuff bits, is the last wire bit one).

    After 5 consecutive equal wire bits (stuff bits count: a stuff bit opens the next run) the complement is
    inserted, also after the last input bit (the stuffed region ends with it)."""
    parts = []
    n = 0
    pos = 0  # input consumed up to here
    end = len(bits)
    at = 0
    while True:
        m = _RUN.search(bits, at)
        if m is None:
            parts.append(bits[pos:])
            return "".join(parts), n, False
        e = m.end()
        while True:
            parts.append(bits[pos:e])
            s = _FLIP[bits[e - 1]]
            parts.append(s)
            n += 1
            pos = e
            if e == end:
                return "".join(parts), n, True
            if bits[e:e + 4] != _FOUR[s]:
                break
            e += 4  # the stuff bit and the next four input bits are a run of five
        at = e


def _frame_name(msg: can.Message) -> str:
    ident = f"0x{msg.arbitration_id:08X} (extended)" if msg.is_extended_id else f"0x{msg.arbitration_id:03X}"
    return f"frame {ident}"


def _id_bits(msg: can.Message, rtr_or_rrs: str) -> str:
    """SOF and the arbitration field: identifier, RTR/SRR/RRS, IDE and for extended frames the rest."""
    ident = msg.arbitration_id
    if msg.is_extended_id:
        if not 0 <= ident <= 0x1FFFFFFF:
            raise HilError(f"{_frame_name(msg)}: identifier is not a 29-bit value")
        return f"0{ident >> 18:011b}11{ident & 0x3FFFF:018b}{rtr_or_rrs}"
    if not 0 <= ident <= 0x7FF:
        raise HilError(f"{_frame_name(msg)}: identifier is not an 11-bit value (set is_extended_id for 29 bits)")
    return f"0{ident:011b}{rtr_or_rrs}0"


def _data_bits(data: bytes) -> str:
    return f"{int.from_bytes(data, 'big'):0{8 * len(data)}b}" if data else ""


def arbitration_field(msg: can.Message) -> str:
    """The bits that decide arbitration ('0' dominant): base id, RTR/SRR/RRS, IDE, [extension, RTR/RRS].

    The smallest string (lexicographically) wins arbitration: stuff bits are the same in two frames up to
    their first differing bit, so comparing unstuffed fields is what the wire does."""
    remote = msg.is_remote_frame and not msg.is_fd
    return _id_bits(msg, "1" if remote else "0")[1:]


@dataclass(frozen=True)
class FrameBits:
    """Length of one frame on the wire, counted from its actual bits (see the module docstring)."""

    arbitration_bits: int  # bits at the nominal (arbitration) rate, SOF .. end of EOF, minus the data phase
    data_phase_bits: int  # bits at the data rate (FD with BRS: after BRS .. CRC delimiter), else 0
    stuff_bits: int  # dynamic stuff bits (both phases)
    fixed_stuff_bits: int  # FD CRC field fixed stuff bits (0 for classical frames)
    crc: int
    crc_width: int  # 15, 17 or 21
    stuff_count: int | None  # FD: dynamic stuff bits mod 8 (what the stuff count field carries), else None
    wire: str  # SOF .. EOF as on an acknowledged bus ('0' dominant, '1' recessive)
    ifs_bits: int = IFS_BITS

    @property
    def eof_bits(self) -> int:
        """Bits from SOF to the end of EOF (the delivery instant)."""
        return self.arbitration_bits + self.data_phase_bits

    @property
    def total(self) -> int:
        """Bits from SOF to the end of the intermission (bus occupation)."""
        return self.eof_bits + self.ifs_bits

    @property
    def total_unstuffed(self) -> int:
        """`total` of the same frame without dynamic stuffing (all fixed stuff bits kept: they are part of
        the FD format, 6 with CRC-17, 7 with CRC-21)."""
        if self.crc_width == CRC15_WIDTH:
            return self.total - self.stuff_bits
        return self.total - self.stuff_bits - self.fixed_stuff_bits + (6 if self.crc_width == CRC17_WIDTH else 7)


def frame_bits(msg: can.Message) -> FrameBits:
    """The exact bit length of `msg` (classical or FD, 11- or 29-bit identifier, data or remote)."""
    if msg.is_error_frame:
        raise HilError(f"{_frame_name(msg)}: error frames are not modelled")
    data = bytes(msg.data or b"")
    n = len(data)
    if msg.is_fd:
        return _fd_bits(msg, data, n)
    if msg.is_remote_frame:
        dlc = msg.dlc
        if not 0 <= dlc <= 15:
            raise HilError(f"{_frame_name(msg)}: DLC {dlc} of a remote frame is outside 0..15")
        payload = ""
    else:
        if n > 8:
            raise HilError(f"{_frame_name(msg)}: {n} data bytes do not fit a classical CAN frame (0..8)")
        dlc = msg.dlc if (n == 8 and 8 <= msg.dlc <= 15) else n
        if msg.dlc != dlc:
            raise HilError(f"{_frame_name(msg)}: DLC {msg.dlc} does not match its {n} data bytes")
        payload = _data_bits(data)
    # r1 r0 (extended) or r0 (standard: its IDE is part of _id_bits), DLC
    pre = _id_bits(msg, "1" if msg.is_remote_frame else "0") + ("00" if msg.is_extended_id else "0") + \
        f"{dlc:04b}" + payload
    c = crc(pre, CRC15_POLY, CRC15_WIDTH)
    wire, n_stuff, _ = stuff(pre + f"{c:015b}")
    bits = wire + "101" + "1111111"  # CRC delimiter, ACK slot (acknowledged), ACK delimiter, EOF
    return FrameBits(len(bits), 0, n_stuff, 0, c, CRC15_WIDTH, None, bits)


def _fd_bits(msg: can.Message, data: bytes, n: int) -> FrameBits:
    if msg.is_remote_frame:
        raise HilError(f"{_frame_name(msg)}: CAN FD has no remote frames")
    if n not in _FD_DLC:
        raise HilError(f"{_frame_name(msg)}: {n} data bytes is not a valid CAN FD length "
                       f"({', '.join(map(str, FD_LENGTHS))})")
    brs = bool(msg.bitrate_switch)
    head = _id_bits(msg, "0") + "10" + ("1" if brs else "0")  # RRS = 0 (and IDE), FDF = 1, res = 0, BRS
    pre = head + ("1" if msg.error_state_indicator else "0") + f"{_FD_DLC[n]:04b}" + _data_bits(data)
    wire, dynamic, last_is_stuff = stuff(pre)
    count = dynamic % 8
    gray = count ^ (count >> 1)
    sbc = f"{gray:03b}{bin(gray).count('1') & 1}"
    width, poly = (CRC17_WIDTH, CRC17_POLY) if n <= 16 else (CRC21_WIDTH, CRC21_POLY)
    c = crc(wire + sbc, poly, width, init=1 << (width - 1))
    field = sbc + f"{c:0{width}b}"
    out = [wire]
    prev = wire[-1]
    fixed = 0
    for i, b in enumerate(field):
        if i % 4 == 0 and not (i == 0 and last_is_stuff):
            prev = _FLIP[prev]
            out.append(prev)
            fixed += 1
        out.append(b)
        prev = b
    out.append("1")  # CRC delimiter: last bit of the data phase
    through_crc_delimiter = "".join(out)
    bits = through_crc_delimiter + "01" + "1111111"  # ACK slot, ACK delimiter, EOF
    if brs:
        # SOF .. BRS on the wire; a stuff bit right after BRS already belongs to the data phase
        head_wire, _, head_ends_stuffed = stuff(head)
        nominal_head = len(head_wire) - head_ends_stuffed
        data_phase = len(through_crc_delimiter) - nominal_head
        nominal = nominal_head + TAIL_BITS
    else:
        data_phase, nominal = 0, len(bits)
    return FrameBits(nominal, data_phase, dynamic, fixed, c, width, count, bits)


def _check_rate(name: str, v: object) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        raise HilError(f"CAN bus: {name} must be a positive integer (bit/s), got {v!r}")
    return v


def _ceil_ns(f: Fraction) -> int:
    return -(-f.numerator // f.denominator)


def frame_times_ns(frame: can.Message | FrameBits, bitrate: int,
                   data_bitrate: int | None = None) -> tuple[int, int]:
    """(SOF -> end of EOF, SOF -> end of IFS) in integer ns, each rounded up (see the module docstring)."""
    fb = frame if isinstance(frame, FrameBits) else frame_bits(frame)
    nbr = _check_rate("bitrate", bitrate)
    dbr = nbr if data_bitrate is None else _check_rate("data_bitrate", data_bitrate)
    t_eof = Fraction(fb.arbitration_bits * NS_PER_S, nbr) + Fraction(fb.data_phase_bits * NS_PER_S, dbr)
    t_end = t_eof + Fraction(fb.ifs_bits * NS_PER_S, nbr)
    return _ceil_ns(t_eof), _ceil_ns(t_end)


def frame_duration_ns(frame: can.Message | FrameBits, bitrate: int, data_bitrate: int | None = None) -> int:
    """Bus occupation of one frame, SOF .. end of the 3-bit intermission, in integer ns (rounded up)."""
    return frame_times_ns(frame, bitrate, data_bitrate)[1]


# --- loss ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GilbertElliott:
    """Two-state burst loss: per frame, lost with `loss_good` / `loss_bad` in the current state, then the
    state moves good -> bad with `p_good_to_bad`, bad -> good with `p_bad_to_good`. Mean burst length in
    the bad state 1 / p_bad_to_good frames; stationary share of bad frames p_gb / (p_gb + p_bg)."""

    p_good_to_bad: float
    p_bad_to_good: float
    loss_good: float = 0.0
    loss_bad: float = 1.0
    start_bad: bool = False

    def __post_init__(self) -> None:
        for name in ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad"):
            _check_probability(f"Gilbert-Elliott {name}", getattr(self, name))


@dataclass(frozen=True)
class Schedule:
    """Explicit loss: the transmissions with these 0-based indices (counted per identifier) are lost."""

    lost: frozenset[int]

    def __init__(self, lost: Iterable[int]) -> None:
        idx = frozenset(operator.index(i) for i in lost)
        if any(i < 0 for i in idx):
            raise HilError("loss schedule: transmission indices must be >= 0")
        object.__setattr__(self, "lost", idx)


LossRule = float | GilbertElliott | Schedule


def _check_probability(name: str, p: object) -> float:
    if isinstance(p, bool) or not isinstance(p, int | float) or not 0.0 <= float(p) <= 1.0:
        raise HilError(f"{name}: {p!r} is not a probability in [0, 1]")
    return float(p)


class LossModel:
    """Which transmissions are lost, per identifier; counts per identifier.

    rules: {arbitration_id: probability | GilbertElliott | Schedule}; `default` for identifiers not listed
    (None: never lost). Identifier keys match standard and extended frames with that numeric id alike.
    Each identifier draws from its own numpy Generator seeded with (seed, id), and a Gilbert-Elliott rule
    draws exactly two numbers per transmission, so a pattern depends only on (seed, id, index)."""

    def __init__(self, rules: Mapping[int, LossRule] | None = None, *, seed: int = 0,
                 default: LossRule | None = None) -> None:
        self.seed = operator.index(seed)
        self._rules: dict[int, LossRule] = {}
        for ident, rule in (rules or {}).items():
            self._rules[operator.index(ident)] = self._check_rule(f"loss rule for 0x{ident:X}", rule)
        self.default = None if default is None else self._check_rule("default loss rule", default)
        self._rng: dict[int, np.random.Generator] = {}
        self._bad: dict[int, bool] = {}
        self.sent: dict[int, int] = {}
        self.lost: dict[int, int] = {}

    @staticmethod
    def _check_rule(name: str, rule: object) -> LossRule:
        if isinstance(rule, GilbertElliott | Schedule):
            return rule
        return _check_probability(name, rule)

    def rule(self, ident: int) -> LossRule | None:
        return self._rules.get(ident, self.default)

    def _gen(self, ident: int) -> np.random.Generator:
        g = self._rng.get(ident)
        if g is None:
            g = self._rng[ident] = np.random.default_rng(np.random.SeedSequence([self.seed, ident]))
        return g

    def decide(self, ident: int) -> tuple[int, bool]:
        """(index of this transmission of `ident`, lost?); advances the counters."""
        index = self.sent.get(ident, 0)
        self.sent[ident] = index + 1
        rule = self.rule(ident)
        if rule is None:
            lost = False
        elif isinstance(rule, Schedule):
            lost = index in rule.lost
        elif isinstance(rule, GilbertElliott):
            g = self._gen(ident)
            bad = self._bad.get(ident, rule.start_bad)
            u_loss, u_move = g.random(2)
            lost = bool(u_loss < (rule.loss_bad if bad else rule.loss_good))
            self._bad[ident] = (u_move >= rule.p_bad_to_good) if bad else (u_move < rule.p_good_to_bad)
        else:
            lost = bool(self._gen(ident).random() < rule) if rule > 0.0 else False
        if lost:
            self.lost[ident] = self.lost.get(ident, 0) + 1
        return index, lost

    def counts(self) -> dict[int, tuple[int, int]]:
        """{arbitration_id: (transmitted, lost)}."""
        return {i: (n, self.lost.get(i, 0)) for i, n in sorted(self.sent.items())}

    def describe(self) -> dict:
        """Parameters as plain data (for summary.json / trace metadata)."""
        def one(rule: LossRule | None) -> object:
            if isinstance(rule, GilbertElliott):
                return {"gilbert_elliott": {"p_good_to_bad": rule.p_good_to_bad, "p_bad_to_good": rule.p_bad_to_good,
                                            "loss_good": rule.loss_good, "loss_bad": rule.loss_bad,
                                            "start_bad": rule.start_bad}}
            if isinstance(rule, Schedule):
                return {"schedule": sorted(rule.lost)}
            return rule if rule is None else {"probability": rule}
        return {"seed": self.seed, "default": one(self.default),
                "rules": {f"0x{i:X}": one(r) for i, r in sorted(self._rules.items())}}


# --- bus -----------------------------------------------------------------------------------------------


class Delivery(NamedTuple):
    delivery_ns: int  # end of EOF: every receiver has the frame
    start_ns: int  # SOF
    node: Hashable  # the transmitting node
    msg: can.Message


class Transmission(NamedTuple):
    delivery_ns: int  # end of EOF (a lost frame is not delivered at all)
    start_ns: int  # SOF
    node: Hashable
    msg: can.Message
    end_ns: int  # end of the intermission: the bus is free again
    submit_ns: int
    lost: bool
    index: int  # 0-based count of transmissions of this identifier
    bits: FrameBits


class _Pending(NamedTuple):
    t_ns: int
    seq: int
    key: str
    msg: can.Message
    bits: FrameBits
    eof_ns: int
    total_ns: int


class CanBusModel:
    """One CAN (FD) bus: per-node transmit queues, arbitration by identifier, wire timing, optional loss.

    submit(t_ns, node, msg) queues a frame; run_until(t_ns) decides every transmission that starts before
    t_ns and returns the frames delivered at or before t_ns (in bus order). Submissions must not go back
    before the last run_until instant (that past is decided). Deterministic: same calls, same result."""

    def __init__(self, bitrate: int = 1_000_000, data_bitrate: int | None = None, *, queue: str = "fifo",
                 loss: LossModel | None = None) -> None:
        self.bitrate = _check_rate("bitrate", bitrate)
        self.data_bitrate = self.bitrate if data_bitrate is None else _check_rate("data_bitrate", data_bitrate)
        if queue not in QUEUE_POLICIES:
            raise HilError(f"CAN bus: queue {queue!r} is not one of {', '.join(QUEUE_POLICIES)}")
        self.queue = queue
        self.loss = loss
        self._queues: dict[Hashable, list[_Pending]] = {}
        self._seq = 0
        self._horizon = 0  # every transmission starting before this instant is decided
        self._bus_free = 0  # end of the last intermission
        self._tx: list[Transmission] = []
        self._starts: list[int] = []  # start_ns of _tx, for bisection
        self._reported = 0  # index into _tx of the first transmission not yet returned by run_until
        self._forgotten_ns = 0  # transmissions ending at or before this instant have been dropped
        self._counts: dict[int, int] = {}  # transmissions per identifier when there is no LossModel
        self._cache: dict[tuple, tuple[FrameBits, int, int]] = {}  # SYNC counters, heartbeats, repeated PDOs
        self.last_submitted: can.Message | None = None  # the snapshot queued by the last submit (a caller's tag key)
        self.lost_log: list[Transmission] = []  # lost transmissions, appended by run_until (a caller may drain it)

    # --- input ------------------------------------------------------------------------------------

    def submit(self, t_ns: int, node: Hashable, msg: can.Message) -> FrameBits:
        """Queue `msg` at node `node` at t_ns (a snapshot of the message is taken). Returns its FrameBits."""
        if isinstance(t_ns, bool) or not isinstance(t_ns, int):
            raise HilError(f"CAN bus: submit time {t_ns!r} is not an integer ns")
        if t_ns < self._horizon:
            raise HilError(f"CAN bus: {_frame_name(msg)} submitted at {t_ns} ns, before {self._horizon} ns "
                           f"which the bus has already run to")
        data = bytes(msg.data or b"")
        ck = (msg.arbitration_id, msg.is_extended_id, msg.is_fd, msg.bitrate_switch, msg.error_state_indicator,
              msg.is_remote_frame, msg.is_error_frame, msg.dlc, data)
        hit = self._cache.get(ck)
        if hit is None:
            fb = frame_bits(msg)
            hit = (fb, *frame_times_ns(fb, self.bitrate, self.data_bitrate))
            if len(self._cache) >= _CACHE_SIZE:
                self._cache.clear()
            self._cache[ck] = hit
        fb, eof_ns, total_ns = hit
        snap = copy.copy(msg)
        snap.data = bytearray(data)
        p = _Pending(t_ns, self._seq, arbitration_field(msg), snap, fb, eof_ns, total_ns)
        self._seq += 1
        q = self._queues.setdefault(node, [])
        bisect.insort(q, p, key=lambda e: (e.t_ns, e.seq))
        self.last_submitted = snap
        return fb

    # --- the bus ------------------------------------------------------------------------------------

    def _offer(self, q: list[_Pending], t: int) -> int | None:
        """Index in q of the frame this node offers at instant t (None: nothing pending yet)."""
        if not q or q[0].t_ns > t:
            return None
        if self.queue == "fifo":
            return 0
        best = 0
        for i in range(1, len(q)):
            if q[i].t_ns > t:
                break
            if q[i].key < q[best].key:
                best = i
        return best

    def _next_arbitration(self) -> int | None:
        first = min((q[0].t_ns for q in self._queues.values() if q), default=None)
        return None if first is None else max(first, self._bus_free)

    def _winner(self, t: int) -> tuple[Hashable, int]:
        """(node, queue index) of the frame that wins the arbitration at instant t."""
        offers = []
        for node, q in self._queues.items():
            i = self._offer(q, t)
            if i is not None:
                offers.append((q[i].key, node, i))
        offers.sort(key=lambda o: o[0])
        if len(offers) > 1 and offers[0][0] == offers[1][0]:
            a, b = offers[0][1], offers[1][1]
            raise HilError(f"CAN bus: nodes {a!r} and {b!r} start {_frame_name(self._queues[a][offers[0][2]].msg)}"
                           f" with the same arbitration field at {t} ns (a real bus gives a bit error; "
                           f"not modelled)")
        return offers[0][1], offers[0][2]

    def run_until(self, t_ns: int) -> list[Delivery]:
        """Decide every transmission starting before t_ns; return the deliveries at or before t_ns not returned
        by an earlier call."""
        if isinstance(t_ns, bool) or not isinstance(t_ns, int):
            raise HilError(f"CAN bus: run_until({t_ns!r}): not an integer ns")
        if t_ns < self._horizon:
            raise HilError(f"CAN bus: run_until({t_ns}) goes back before {self._horizon} ns")
        while True:
            t = self._next_arbitration()
            if t is None or t >= t_ns:
                break
            node, i = self._winner(t)
            p = self._queues[node].pop(i)
            if self.loss is not None:
                index, lost = self.loss.decide(p.msg.arbitration_id)
            else:
                index, lost = self._count(p.msg.arbitration_id), False
            end = t + p.total_ns
            self._tx.append(Transmission(t + p.eof_ns, t, node, p.msg, end, p.t_ns, lost, index, p.bits))
            if lost:
                self.lost_log.append(self._tx[-1])
            self._starts.append(t)
            self._bus_free = end
        self._horizon = t_ns
        out = []
        i = self._reported
        while i < len(self._tx) and self._tx[i].delivery_ns <= t_ns:
            tx = self._tx[i]
            if not tx.lost:
                out.append(Delivery(tx.delivery_ns, tx.start_ns, tx.node, tx.msg))
            i += 1
        self._reported = i
        return out

    def _count(self, ident: int) -> int:
        n = self._counts.get(ident, 0)
        self._counts[ident] = n + 1
        return n

    # --- output -------------------------------------------------------------------------------------

    @property
    def free_ns(self) -> int:
        """End of the intermission of the last transmission decided so far (run_until(t) first to know the
        bus state at t): a frame winning the arbitration at t >= now_ns starts at max(t, free_ns)."""
        return self._bus_free

    @property
    def now_ns(self) -> int:
        """The instant the bus has been run to."""
        return self._horizon

    def transmissions(self) -> Iterator[Transmission]:
        """Every frame that has completed on the wire (delivered or lost) by now_ns, in bus order."""
        for tx in self._tx:
            if tx.delivery_ns > self._horizon:
                break
            yield tx

    def deliveries(self) -> Iterator[Delivery]:
        """(delivery_ns, start_ns, node, msg) of every frame delivered by now_ns, in bus order."""
        for tx in self.transmissions():
            if not tx.lost:
                yield Delivery(tx.delivery_ns, tx.start_ns, tx.node, tx.msg)

    def pending(self) -> int:
        """Frames queued and not yet started."""
        return sum(len(q) for q in self._queues.values())

    def next_delivery_ns(self) -> int | None:
        """When the next frame completes on the wire (delivered or lost) if nothing else is submitted: the
        frame in progress, else the winner of the next arbitration; None if nothing is queued. A virtual-time
        runner can run_until() there, and must ask again after every submit (a new frame can win)."""
        for tx in self._tx[self._reported:]:
            if tx.delivery_ns > self._horizon:
                return tx.delivery_ns
        t = self._next_arbitration()
        if t is None:
            return None
        t = max(t, self._horizon)
        node, i = self._winner(t)
        return t + self._queues[node][i].eof_ns

    def busy_ns(self, t0_ns: int, t1_ns: int) -> int:
        """Bus-busy time (SOF .. end of IFS of every frame, lost ones included) inside [t0_ns, t1_ns)."""
        if t1_ns < t0_ns:
            raise HilError(f"CAN bus: busy window [{t0_ns}, {t1_ns}) is reversed")
        if t1_ns > self._horizon:
            raise HilError(f"CAN bus: busy window ends at {t1_ns} ns, after {self._horizon} ns: run_until it first")
        if t0_ns < self._forgotten_ns:
            raise HilError(f"CAN bus: busy window starts at {t0_ns} ns, before {self._forgotten_ns} ns "
                           f"whose transmissions were forgotten")
        busy = 0
        # frames do not overlap: only the one starting last before t0 can reach into the window from before
        i = max(0, bisect.bisect_left(self._starts, t0_ns) - 1)
        for tx in self._tx[i:]:
            if tx.start_ns >= t1_ns:
                break
            lo, hi = max(tx.start_ns, t0_ns), min(tx.end_ns, t1_ns)
            if hi > lo:
                busy += hi - lo
        return busy

    def forget_until(self, t_ns: int) -> int:
        """Drop the transmissions (already returned by run_until) that ended at or before t_ns, to bound memory
        in long runs; transmissions(), deliveries(), frame_counts() and busy windows then start there.
        Returns how many were dropped."""
        t_ns = min(t_ns, self._horizon)
        k = 0
        while k < self._reported and self._tx[k].end_ns <= t_ns:
            k += 1
        del self._tx[:k], self._starts[:k]
        self._reported -= k
        self._forgotten_ns = max(self._forgotten_ns, t_ns)
        return k

    def busy_fraction(self, t0_ns: int, t1_ns: int) -> float:
        """Bus load over [t0_ns, t1_ns): busy time / window (1.0 = 100 %)."""
        if t1_ns <= t0_ns:
            raise HilError(f"CAN bus: load window [{t0_ns}, {t1_ns}) is empty")
        return self.busy_ns(t0_ns, t1_ns) / (t1_ns - t0_ns)

    def frame_counts(self) -> dict[int, tuple[int, int]]:
        """{arbitration_id: (transmitted, lost)} over the completed transmissions."""
        out: dict[int, list[int]] = {}
        for tx in self.transmissions():
            c = out.setdefault(tx.msg.arbitration_id, [0, 0])
            c[0] += 1
            c[1] += tx.lost
        return {i: (a, b) for i, (a, b) in sorted(out.items())}

    def describe(self) -> dict:
        """Parameters as plain data (for summary.json / trace metadata)."""
        return {"bitrate": self.bitrate, "data_bitrate": self.data_bitrate, "queue": self.queue,
                "loss": None if self.loss is None else self.loss.describe()}

