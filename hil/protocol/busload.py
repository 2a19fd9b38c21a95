"""Bus load of a layout at a sample rate and bit rate: would it run on a real CAN bus?

Frame lengths (bits on the wire, including the 3-bit interframe space):

Classical CAN (worst-case bit stuffing as in Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN)
schedulability analysis: refuted, revisited and revised", Real-Time Systems 35, 2007, eq. (3)):
    unstuffed      = g + 8 s + 13
    worst stuffed  = g + 8 s + 13 + floor((g + 8 s - 1) / 4)
    g = 34 (11-bit identifier) or 54 (29-bit), s = data bytes. An 8-byte standard frame: 111 .. 135 bits.

CAN FD (ISO 11898-1:2015 frame format, counted field by field):
    arbitration phase, nominal rate: SOF, identifier, RRS (+ SRR, IDE and 18 more identifier bits for
        29-bit ids), IDE, FDF, res, BRS                                 -> a = 17 (11-bit) or 36 (29-bit)
    data phase, data rate when BRS is set: ESI + DLC (5), data 8 s, stuff count (4), CRC (17 if s <= 16
        else 21), CRC delimiter (1), fixed stuff bits ceil((4 + CRC) / 4) (6 or 7)
    after the CRC delimiter, nominal rate again: ACK slot, ACK delimiter, EOF (7), IFS (3) -> 12
    dynamic stuff bits (worst case) over SOF .. end of data: floor((a + 5 + 8 s - 1) / 4), of which
        floor((a - 1) / 4) fall in the arbitration phase and the rest in the data phase.
    "unstuffed" drops the dynamic stuff bits only (fixed stuff bits are part of the format).
    The rate switch is taken at the BRS bit (counted nominal) and at the CRC delimiter (counted at the
    data rate); the sample-point offsets inside those two bits are ignored.

Per lower-loop period the schedule is: SYNC, every feedback (TPDO) and command (RPDO) frame once, the
TIME frame if `time_frame` (lockstep mode), heartbeats at `heartbeat_period_ns` per drive node;
EMCY frames are event-driven and not counted. Load = bus-busy time per period / period, worst case
(stuffed) and unstuffed. Above 100 % a real bus could not carry the schedule at all.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

from .codec import DEFAULT_BITRATE, CodecError, FrameSpec
from .layout import LAYOUTS, Layout, pick_widths

HEARTBEAT_PERIOD_NS = 100_000_000  # 100 ms, a common CiA 301 producer heartbeat time


@dataclass(frozen=True)
class FrameBits:
    """Bits of one frame at the nominal (arbitration) rate and at the data rate (FD with BRS only)."""

    nominal: int  # worst-case stuffed
    data: int
    nominal_unstuffed: int
    data_unstuffed: int

    @property
    def total(self) -> int:
        return self.nominal + self.data

    @property
    def total_unstuffed(self) -> int:
        return self.nominal_unstuffed + self.data_unstuffed


def frame_bits(n_bytes: int, *, extended: bool = False, fd: bool = False, brs: bool = False) -> FrameBits:
    """Worst-case stuffed and unstuffed length of a data frame with n_bytes of payload."""
    if fd:
        if n_bytes not in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64):
            raise CodecError(f"frame_bits: {n_bytes} is not a valid CAN FD payload length")
        a = 36 if extended else 17
        crc = 17 if n_bytes <= 16 else 21
        fixed = -(-(4 + crc) // 4)
        dyn_total = (a + 5 + 8 * n_bytes - 1) // 4
        dyn_arb = (a - 1) // 4
        data_unstuffed = 5 + 8 * n_bytes + 4 + crc + 1 + fixed
        nominal_unstuffed = a + 12
        nominal = nominal_unstuffed + dyn_arb
        data = data_unstuffed + dyn_total - dyn_arb
        if not brs:
            return FrameBits(nominal + data, 0, nominal_unstuffed + data_unstuffed, 0)
        return FrameBits(nominal, data, nominal_unstuffed, data_unstuffed)
    if not 0 <= n_bytes <= 8:
        raise CodecError(f"frame_bits: {n_bytes} bytes do not fit a classical CAN frame (0..8)")
    g = 54 if extended else 34
    unstuffed = g + 8 * n_bytes + 13
    return FrameBits(unstuffed + (g + 8 * n_bytes - 1) // 4, 0, unstuffed, 0)


def _time_ns(nominal: int, data: int, bitrate: int, data_bitrate: int) -> Fraction:
    return Fraction(nominal * 1_000_000_000, bitrate) + Fraction(data * 1_000_000_000, data_bitrate)


def frame_time_ns(bits: FrameBits, bitrate: int, data_bitrate: int | None = None, *, stuffed: bool = True) -> int:
    """Time on the wire in integer ns (rounded up)."""
    dbr = data_bitrate or bitrate
    t = _time_ns(bits.nominal, bits.data, bitrate, dbr) if stuffed else \
        _time_ns(bits.nominal_unstuffed, bits.data_unstuffed, bitrate, dbr)
    return -(-t.numerator // t.denominator)


@dataclass(frozen=True)
class FrameLoad:
    spec: FrameSpec
    per_period: Fraction  # how many of this frame per lower-loop period
    bits: FrameBits
    time_ns: Fraction  # worst case, one frame
    time_ns_unstuffed: Fraction


@dataclass(frozen=True)
class BusLoad:
    layout: Layout
    period_ns: int
    bitrate: int
    data_bitrate: int
    time_frame: bool
    heartbeat_period_ns: int | None
    frames: tuple[FrameLoad, ...]

    @property
    def busy_ns(self) -> Fraction:
        """Worst-case bus-busy time per period."""
        return sum((f.per_period * f.time_ns for f in self.frames), Fraction(0))

    @property
    def busy_ns_unstuffed(self) -> Fraction:
        return sum((f.per_period * f.time_ns_unstuffed for f in self.frames), Fraction(0))

    @property
    def load(self) -> float:
        """Worst-case load (1.0 = 100 %)."""
        return float(self.busy_ns / self.period_ns)

    @property
    def load_unstuffed(self) -> float:
        return float(self.busy_ns_unstuffed / self.period_ns)

    @property
    def fits(self) -> bool:
        """True if the worst-case (stuffed) schedule fits in the period."""
        return self.busy_ns <= self.period_ns

    @property
    def rates(self) -> str:
        uses_fd = any(f.spec.fd for f in self.frames)
        text = f"{_mbit(self.bitrate)} Mbit/s"
        if uses_fd:
            text = f"{_mbit(self.bitrate)}/{_mbit(self.data_bitrate)} Mbit/s (arbitration/data)"
        return text

    def headline(self) -> str:
        """One line: layout, setup, load, verdict."""
        lo = self.layout
        verdict = "fits" if self.fits else "DOES NOT FIT: could not run on a real bus"
        return (f"{lo.name} ({lo.n_joints} joints, pos/vel/torque {lo.pos_bits}/{lo.vel_bits}/{lo.torque_bits} bits) "
                f"every {self.period_ns / 1e3:g} us at {self.rates}: {len(self._per_sample())} frames per sample, "
                f"load {100 * self.load:.1f} % worst case ({100 * self.load_unstuffed:.1f} % unstuffed) - {verdict}")

    def _per_sample(self) -> list[FrameLoad]:
        return [f for f in self.frames if f.per_period == 1]

    def table(self) -> str:
        lines = [self.headline()]
        for f in self.frames:
            if f.per_period == 0:
                continue
            n = f"x{f.per_period}" if f.per_period.denominator == 1 else f"x{float(f.per_period):.4f}"
            lines.append(
                f"  0x{f.spec.cob_id:03X} {f.spec.name:<9} {'FD' if f.spec.fd else '  '} {f.spec.length:>2} B "
                f"{n:>9}  {f.bits.total:>4} bits worst ({f.bits.total_unstuffed} unstuffed)"
                f"  {float(f.time_ns) / 1e3:7.2f} us"
            )
        lines.append(f"  busy {float(self.busy_ns) / 1e3:.2f} us worst / {float(self.busy_ns_unstuffed) / 1e3:.2f} us "
                     f"unstuffed per {self.period_ns / 1e3:g} us period")
        return "\n".join(lines)


def _mbit(rate: int) -> str:
    return f"{rate / 1e6:g}"


def bus_load(layout: Layout, period_ns: int, bitrate: int = DEFAULT_BITRATE, data_bitrate: int | None = None, *,
             time_frame: bool = False, heartbeat_period_ns: int | None = HEARTBEAT_PERIOD_NS) -> BusLoad:
    """Bus load of `layout` sampled every `period_ns` (the lower loop) at `bitrate` (and FD `data_bitrate`)."""
    for name, v in (("period_ns", period_ns), ("bitrate", bitrate)):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise CodecError(f"bus_load: {name} must be a positive integer, got {v!r}")
    dbr = bitrate if data_bitrate is None else data_bitrate
    if isinstance(dbr, bool) or not isinstance(dbr, int) or dbr <= 0:
        raise CodecError(f"bus_load: data_bitrate must be a positive integer, got {data_bitrate!r}")
    if heartbeat_period_ns is not None and heartbeat_period_ns <= 0:
        heartbeat_period_ns = None
    loads = []
    for spec in layout.frames:
        if spec.kind in ("sync", "feedback", "command"):
            per = Fraction(1)
        elif spec.kind == "time":
            per = Fraction(1 if time_frame else 0)
        elif spec.kind == "heartbeat":
            per = Fraction(period_ns, heartbeat_period_ns) if heartbeat_period_ns else Fraction(0)
        else:
            per = Fraction(0)
        bits = frame_bits(spec.length, fd=spec.fd, brs=spec.fd)
        loads.append(FrameLoad(spec, per, bits, _time_ns(bits.nominal, bits.data, bitrate, dbr),
                               _time_ns(bits.nominal_unstuffed, bits.data_unstuffed, bitrate, dbr)))
    return BusLoad(layout, period_ns, bitrate, dbr, time_frame, heartbeat_period_ns, tuple(loads))


def heartbeat_load(producers: int, heartbeat_period_ns: int, bitrate: int = DEFAULT_BITRATE) -> tuple[float, float]:
    """(worst case, unstuffed) load of `producers` heartbeats (1-byte classic frames) every
    heartbeat_period_ns: what the drives' and the master's heartbeats add to a run (1.0 = 100 %)."""
    if heartbeat_period_ns <= 0 or producers <= 0:
        return 0.0, 0.0
    bits = frame_bits(1)
    per = Fraction(producers, heartbeat_period_ns)
    return (float(per * _time_ns(bits.nominal, 0, bitrate, bitrate)),
            float(per * _time_ns(bits.nominal_unstuffed, 0, bitrate, bitrate)))


def compare(n_joints: int, period_ns: int, bitrate: int = DEFAULT_BITRATE, data_bitrate: int | None = None, *,
            widths: dict[str, dict[str, int]] | None = None,
            max_counts: tuple[int, int, int] | None = None, **kw) -> dict[str, BusLoad]:
    """Bus load of every layout for one setup. Widths per layout: `widths[layout]`, or picked from
    `max_counts` = (max |pos|, max |vel|, max |torque| counts), or the CiA 402 defaults
    (the packed layout then keeps 32/32/16 and only saves frames by packing the torques)."""
    out = {}
    for name in LAYOUTS:
        if widths and name in widths:
            w = widths[name]
        elif max_counts is not None:
            w = pick_widths(*max_counts, layout=name)
        else:
            w = {"pos_bits": 32, "vel_bits": 32, "torque_bits": 16}
        out[name] = bus_load(Layout.build(n_joints, name, **w), period_ns, bitrate, data_bitrate, **kw)
    return out


def advise(load: BusLoad, alternatives: dict[str, BusLoad] | None = None) -> str:
    """The headline, plus, for a schedule above 100 %, a plain statement and the layouts that would fit."""
    lines = [load.headline()]
    if not load.fits:
        lines.append(f"  The {load.layout.name} schedule needs {float(load.busy_ns) / 1e3:.1f} us of bus time every "
                     f"{load.period_ns / 1e3:g} us: a real CAN bus at {load.rates} could not carry it.")
        for name, alt in (alternatives or {}).items():
            if name != load.layout.name:
                lines.append(f"  alternative: {alt.headline()}")
    return "\n".join(lines)
