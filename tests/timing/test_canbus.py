"""CAN wire model: CRCs against published vectors and independent implementations, stuffing against a brute
force, frame lengths against can-utils' exact algorithm and the standard's bounds, bus arbitration and load
on the shipped layouts' frames, loss models."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.errors import HilError
from hil.protocol import Layout
from hil.protocol import busload as bl
from hil.timing.canbus import (
    CRC15_POLY,
    CRC17_POLY,
    CRC21_POLY,
    CanBusModel,
    GilbertElliott,
    LossModel,
    Schedule,
    arbitration_field,
    crc,
    frame_bits,
    frame_duration_ns,
    frame_times_ns,
    stuff,
)

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def msg(ident, data=b"", *, ext=False, fd=False, brs=None, remote=False, dlc=None):
    kw = {"dlc": dlc} if dlc is not None else {}
    return can.Message(arbitration_id=ident, data=bytes(data), is_extended_id=ext, is_fd=fd,
                       bitrate_switch=fd if brs is None else brs, is_remote_frame=remote, **kw)


def ascii_bits(text: bytes) -> list[int]:
    return [(byte >> (7 - i)) & 1 for byte in text for i in range(8)]


# --- CRC ----------------------------------------------------------------------------------------------

# check values of the CRC catalogue (reveng.sourceforge.io/crc-catalogue): CRC-15/CAN, CRC-17/CAN-FD and
# CRC-21/CAN-FD (the catalogue lists the FD ones with init 0) over ASCII "123456789"
@pytest.mark.parametrize("poly, width, check", [(CRC15_POLY, 15, 0x059E), (CRC17_POLY, 17, 0x04F03),
                                                (CRC21_POLY, 21, 0x0ED841)])
def test_crc_catalogue_check_values(poly, width, check):
    assert crc(ascii_bits(b"123456789"), poly, width) == check


def _crc_by_division(bits, poly, width, init):
    """Independent reference: remainder of M(x) x^width + init x^len modulo x^width + poly, over GF(2)."""
    m = 0
    for b in bits:
        m = (m << 1) | b
    m = (m << width) ^ (init << len(bits))
    g = (1 << width) | poly
    for shift in range(m.bit_length() - width - 1, -1, -1):
        if m >> (shift + width) & 1:
            m ^= g << shift
    return m


def _crc15_table_bytes(data: bytes) -> int:
    """Independent reference, byte-wise table-driven CRC-15 (the scheme of can-utils' canframelen.c)."""
    table = []
    for i in range(256):
        r = i << 7
        for _ in range(8):
            r = ((r << 1) ^ CRC15_POLY) if r & 0x4000 else (r << 1)
        table.append(r & 0x7FFF)
    c = 0
    for byte in data:
        c = (table[((c >> 7) ^ byte) & 0xFF] ^ (c << 8)) & 0x7FFF
    return c


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 1), max_size=700), st.sampled_from([(CRC15_POLY, 15), (CRC17_POLY, 17),
                                                                    (CRC21_POLY, 21)]), st.booleans())
def test_crc_against_polynomial_division(bits, pw, msb_init):
    poly, width = pw
    init = 1 << (width - 1) if msb_init else 0
    assert crc(bits, poly, width, init) == _crc_by_division(bits, poly, width, init)


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=80))
def test_crc15_against_table_driven_bytes(data):
    assert crc(ascii_bits(data), CRC15_POLY, 15) == _crc15_table_bytes(data)


# frames captured on a real bus and decoded by sigrok (every one ACKed by the receivers, so the CRC is the
# one the hardware computed): QuickRecon/DiveCAN, Messaging/Calibration.md and Messaging/PPO2.md; and one
# frame of a sigrok CAN decoder test (0x123)
@pytest.mark.parametrize("ident, ext, data, expect", [
    (0xD130201, True, [0x64, 0x03, 0xF6], 0x2146),
    (0xD120004, True, [0x05, 0x00, 0x00, 0x00, 0xFF, 0xFF, 0xFF, 0x00], 0x18BF),
    (0xD120004, True, [0x01, 0x34, 0x32, 0x34, 0x64, 0x03, 0xF6, 0x07], 0x6B81),
    (0xD040004, True, [0x00, 0x3A, 0x42, 0x43], 0x20E8),
    (0x123, False, [0xDE, 0xAD], 0x0B6E),
])
def test_crc15_of_published_frames(ident, ext, data, expect):
    assert frame_bits(msg(ident, data, ext=ext)).crc == expect


# --- stuffing -----------------------------------------------------------------------------------------


def _stuff_reference(bits):
    """Brute force on strings: after every bit, if the last five wire bits are equal, append the complement.
    (The destuffing direction is checked with _destuff_string, a run counter.)"""
    out = ""
    for b in bits:
        out += str(b)
        if out[-5:] in ("00000", "11111"):
            out += "1" if out[-1] == "0" else "0"
    return out


@settings(max_examples=400, deadline=None)
@given(st.lists(st.integers(0, 1), max_size=300))
def test_stuffing_against_brute_force(bits):
    text = "".join(map(str, bits))
    wire, n, last_is_stuff = stuff(text)
    assert wire == _stuff_reference(bits)
    assert _destuff_string(wire) == text
    assert "000000" not in wire and "111111" not in wire
    assert n == len(wire) - len(bits)
    assert n <= max(0, (len(bits) - 1) // 4)  # worst case: one stuff bit per 4 bits after the first 5
    assert last_is_stuff == (len(text) >= 5 and wire.endswith(("000001", "111110")) and
                             len(_destuff_string(wire[:-1])) == len(text))


def test_stuffing_worst_case_is_reached():
    # 0 0 0 0 0 [1] 1 1 1 1 [0] 0 0 0 0 [1]: the stuff bit opens the next run
    text = "00000" "1111" "0000"
    assert stuff(text) == ("00000" "1" "1111" "0" "0000" "1", 3, True)
    assert (len(text) - 1) // 4 == 3
    assert stuff("0000011") == ("00000111", 1, False)


# --- classical frame lengths ---------------------------------------------------------------------------


def _cfl_exact(ident, ext, data):
    """Python port of can-utils canframelen.c cfl_exact (Michal Sojka, CTU Prague): a byte bitmap of the frame,
    byte-wise CRC-15, stuff bits counted with a count-leading-zeros table over 5-bit windows. Data frames."""
    dlc = len(data)
    bm = bytearray(16)
    if ext:
        bm[0] = (ident & 0x1FFFFFFF) >> 23
        bm[1] = ((((ident >> 18) & 0x3F) << 3) | (3 << 1) | ((ident >> 17) & 1)) & 0xFF  # uint8_t in C
        bm[2] = (ident >> 9) & 0xFF
        bm[3] = (ident >> 1) & 0xFF
        bm[4] = ((ident & 1) << 7) | dlc
        bm[5:5 + dlc] = data
        start, end = 1, 40 + 8 * dlc
    else:
        bm[0] = (ident & 0x7FF) >> 9
        bm[1] = (ident >> 1) & 0xFF
        bm[2] = ((ident << 7) & 0xFF) | dlc
        bm[3:3 + dlc] = data
        start, end = 5, 24 + 8 * dlc

    def bitwise(c, byte, nbits):
        i = 0x80
        for _ in range(nbits):
            bit = bool(c & 0x4000) ^ bool(byte & i)
            c = (c << 1) & 0xFFFF
            if bit:
                c ^= 0x4599
            i >>= 1
        return c & 0x7FFF

    c = bitwise(0, (bm[start // 8] << (start % 8)) & 0xFF, 8 - start % 8)
    s = start + 8 - start % 8
    for byte in bm[s // 8:end // 8]:
        c = bitwise(c, byte, 8)
    c = bitwise(c, bm[end // 8], end % 8)
    be = (c << 1).to_bytes(2, "big")
    bm[end // 8:end // 8 + 2] = be
    end += 15
    clz = [5, 4, 3, 3, 2, 2, 2, 2] + [1] * 8 + [0] * 16
    mask, lookfor, i, stuffed = 0x1F, 0, start, 0
    while i < end:
        window = ((bm[i // 8] << 8 | bm[i // 8 + 1]) >> (16 - 5 - i % 8)) & 0xFF
        lookfor = 0 if lookfor else mask
        change = (window & mask) ^ lookfor
        if change:
            i += clz[change]
            mask = 0x1F
        else:
            i += 5 if mask == 0x1F else 4
            if i <= end:
                stuffed += 1
                mask = 0x1E
    return end - start + stuffed + 3 + 7 + 3


classic_frames = st.one_of(
    st.tuples(st.integers(0, 0x7FF), st.just(False), st.binary(max_size=8)),
    st.tuples(st.integers(0, 0x1FFFFFFF), st.just(True), st.binary(max_size=8)),
)


@settings(max_examples=400, deadline=None)
@given(classic_frames)
def test_classic_length_against_canframelen(frame):
    ident, ext, data = frame
    fb = frame_bits(msg(ident, data, ext=ext))
    assert fb.total == _cfl_exact(ident, ext, data)


@settings(max_examples=300, deadline=None)
@given(classic_frames)
def test_classic_length_bounds(frame):
    """Unstuffed length g + 8 s + 13 (g = 34 / 54: SOF .. DLC plus CRC-15) exactly; with stuffing at most
    floor((g + 8 s - 1) / 4) more bits (Davis et al. 2007 eq. 3, as hil.protocol.busload). An 8-byte frame:
    111 .. 135 bits (standard), 131 .. 160 (extended), IFS included."""
    ident, ext, data = frame
    fb = frame_bits(msg(ident, data, ext=ext))
    g = 54 if ext else 34
    s = len(data)
    assert fb.total_unstuffed == g + 8 * s + 13
    assert 0 <= fb.stuff_bits <= (g + 8 * s - 1) // 4
    assert (fb.data_phase_bits, fb.fixed_stuff_bits, fb.crc_width, fb.ifs_bits) == (0, 0, 15, 3)
    assert len(fb.wire) == fb.eof_bits == fb.total - 3
    if s == 8:
        assert (111 <= fb.total <= 135) if not ext else (131 <= fb.total <= 160)
    worst = bl.frame_bits(s, extended=ext)
    assert fb.total_unstuffed == worst.total_unstuffed and fb.total <= worst.total


def test_classic_wire_fields():
    """Fields at their places in the wire string, stuff bits removed: SOF, id, RTR, IDE, r0, DLC, data, CRC."""
    fb = frame_bits(msg(0x123, [0xDE, 0xAD]))
    sof_to_crc = 1 + 11 + 3 + 4 + 16 + 15
    stuffed_len = sof_to_crc + fb.stuff_bits
    text = _destuff_string(fb.wire[:stuffed_len])
    assert len(text) == sof_to_crc
    assert text[0] == "0" and int(text[1:12], 2) == 0x123 and text[12:15] == "000" and int(text[15:19], 2) == 2
    assert int(text[19:35], 2) == 0xDEAD and int(text[35:50], 2) == 0x0B6E
    assert fb.wire[stuffed_len:] == "101" + "1" * 7  # CRC delimiter, ACK (acknowledged), ACK delimiter, EOF


def _destuff_string(wire: str) -> str:
    out, run_bit, run, skip = "", "", 0, False
    for c in wire:
        if skip:
            skip = False
            run_bit, run = c, 1
            continue
        out += c
        run = run + 1 if c == run_bit else 1
        run_bit = c
        if run == 5:
            skip = True
    return out


def test_remote_frames():
    rtr = frame_bits(msg(0x181, remote=True, dlc=4))
    assert rtr.total_unstuffed == 34 + 13  # no data field, whatever the DLC
    assert frame_bits(msg(0x181, bytes(4))).total_unstuffed == 34 + 32 + 13
    text = _destuff_string(rtr.wire[:34 + rtr.stuff_bits])
    assert text[12] == "1" and int(text[15:19], 2) == 4  # RTR recessive, DLC as requested
    assert rtr.crc == crc([int(c) for c in text[:19]], CRC15_POLY, 15)
    with pytest.raises(HilError, match="DLC"):
        frame_bits(msg(0x181, bytes(3), dlc=5))


# --- CAN FD lengths ------------------------------------------------------------------------------------


def _fd_unstuffed(n, ext):
    """From the ISO 11898-1:2015 FD format, field by field, IFS included."""
    arb = 1 + 11 + 1 + 1 + 1 + 1 + 1 if not ext else 1 + 11 + 1 + 1 + 18 + 1 + 1 + 1 + 1  # .. BRS
    crc_w = 17 if n <= 16 else 21
    fixed = 6 if crc_w == 17 else 7
    data_phase = 1 + 4 + 8 * n + 4 + crc_w + fixed + 1  # ESI, DLC, data, stuff count, CRC, fixed stuff, CRC del
    return arb, data_phase, 9 + 3


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(FD_LENGTHS), st.booleans(), st.booleans(), st.data())
def test_fd_length_structure(n, ext, brs, data):
    ident = data.draw(st.integers(0, 0x1FFFFFFF if ext else 0x7FF))
    payload = data.draw(st.binary(min_size=n, max_size=n))
    fb = frame_bits(msg(ident, payload, ext=ext, fd=True, brs=brs))
    arb, dphase, tail = _fd_unstuffed(n, ext)
    assert fb.total_unstuffed == arb + dphase + tail
    assert fb.crc_width == (17 if n <= 16 else 21)
    # dynamic stuffing over SOF .. end of data only, brute-forced on the destuffed bits
    assert fb.stuff_bits <= (arb + 5 + 8 * n - 1) // 4
    assert fb.stuff_count == fb.stuff_bits % 8
    assert fb.fixed_stuff_bits in ((6, 5) if n <= 16 else (7, 6))
    worst = bl.frame_bits(n, extended=ext, fd=True, brs=brs)
    assert fb.total_unstuffed == worst.total_unstuffed and fb.total <= worst.total
    assert len(fb.wire) == fb.eof_bits
    if brs:
        # the nominal phase: SOF .. BRS with its stuff bits, then ACK, ACK delimiter, EOF
        assert fb.arbitration_bits - 9 - arb in range(0, (arb - 1) // 4 + 1)
    else:
        assert fb.data_phase_bits == 0


# the Linux kernel's maximum frame lengths without bit stuffing, intermission included (include/linux/can/
# length.h, "can: length: refactor frame lengths definition to add size in bits", V. Mailhol, 2023)
@pytest.mark.parametrize("fd, ext, n, bits", [(False, False, 8, 111), (False, True, 8, 131), (True, False, 64, 579),
                                              (True, True, 64, 598)])
def test_unstuffed_lengths_match_the_kernel_table(fd, ext, n, bits):
    fb = frame_bits(msg(0x1ABCDEF if ext else 0x5A5, bytes(range(n)), ext=ext, fd=fd))
    assert fb.total_unstuffed == bits


@pytest.mark.parametrize("n", [12, 16, 20, 24, 32, 48, 64])
def test_fd_lengths_without_dynamic_stuffing(n):
    """0x555 and 0x55 bytes alternate: no dynamic stuff bit; every length follows from the format by hand."""
    fb = frame_bits(msg(0x555, b"\x55" * n, fd=True))
    assert fb.stuff_bits == 0 and fb.fixed_stuff_bits == (6 if n <= 16 else 7)
    crc_w = 17 if n <= 16 else 21
    assert fb.arbitration_bits == 17 + 9
    assert fb.data_phase_bits == 5 + 8 * n + 4 + crc_w + (6 if n <= 16 else 7) + 1
    eof, total = frame_times_ns(fb, 1_000_000, 5_000_000)
    assert eof == 26 * 1000 + fb.data_phase_bits * 200 and total == eof + 3000
    expected = {12: 158, 16: 190, 20: 227, 24: 259, 32: 323, 48: 451, 64: 579}  # 64 B: the kernel's 579
    assert fb.total == expected[n]


# (bytes, fill, a dynamic stuff bit right after the last data bit?): 0xF0 after DLC 1001 cascades, a stuff
# bit every 4 bits, the last one after the last data bit
@pytest.mark.parametrize("n, fill, after_last", [(12, 0xF0, True), (16, 0x0F, True), (24, 0x00, False),
                                                 (20, 0xFF, False), (8, 0x55, False), (64, 0x00, False)])
def test_fd_fixed_stuff_bits_and_stuff_count_on_the_wire(n, fill, after_last):
    fb = frame_bits(msg(0x181, bytes([fill]) * n, fd=True))
    crc_w = 17 if n <= 16 else 21
    nominal_fixed = 6 if crc_w == 17 else 7
    wire = fb.wire
    stuffed_region = 17 + 5 + 8 * n + fb.stuff_bits
    crc_field = wire[stuffed_region:stuffed_region + 4 + crc_w + fb.fixed_stuff_bits]
    # with a dynamic stuff bit after the last data bit, that bit stands in for the first fixed stuff bit
    destuffed = _destuff_string(wire[:stuffed_region])
    assert len(destuffed) == 17 + 5 + 8 * n
    assert stuff(destuffed)[2] == after_last
    first_fixed = 0 if after_last else 1
    assert fb.fixed_stuff_bits == nominal_fixed - after_last
    pos = 0
    bits = []
    for i in range(4 + crc_w):
        if i % 4 == 0 and not (i == 0 and not first_fixed):
            prev = crc_field[pos - 1] if pos else wire[stuffed_region - 1]
            assert crc_field[pos] != prev  # fixed stuff bit = complement of the previous bit
            pos += 1
        bits.append(crc_field[pos])
        pos += 1
    groups = "".join(bits)
    gray = int(groups[:3], 2)
    assert groups[3] == str(bin(gray).count("1") & 1)  # even parity
    count = next(c for c in range(8) if c ^ (c >> 1) == gray)
    assert count == fb.stuff_bits % 8
    assert int(groups[4:], 2) == fb.crc
    # the documented rule: CRC over SOF .. data with the dynamic stuff bits, then the stuff count; register
    # initialised to 1 followed by zeros
    covered = [int(c) for c in wire[:stuffed_region] + groups[:4]]
    poly = CRC17_POLY if crc_w == 17 else CRC21_POLY
    assert fb.crc == _crc_by_division(covered, poly, crc_w, 1 << (crc_w - 1))
    assert wire[stuffed_region + len(crc_field):] == "1" + "0" + "1" + "1" * 7


def test_fd_brs_split_and_rounding():
    m = msg(0x181, bytes(range(64)), fd=True)
    fb = frame_bits(m)
    off = frame_bits(msg(0x181, bytes(range(64)), fd=True, brs=False))
    assert off.data_phase_bits == 0 and off.total_unstuffed == fb.total_unstuffed
    assert frame_times_ns(off, 1_000_000, 5_000_000) == (off.eof_bits * 1000, off.total * 1000)  # all nominal
    eof, total = frame_times_ns(fb, 1_000_000, 3_000_000)  # 333.33 ns data bits: rounded up
    exact = Fraction(fb.arbitration_bits * 10**9, 10**6) + Fraction(fb.data_phase_bits * 10**9, 3 * 10**6)
    assert eof == math.ceil(exact) and total == math.ceil(exact + 3000)
    assert frame_duration_ns(m, 1_000_000, 3_000_000) == total
    assert frame_times_ns(fb, 1_000_000) == (fb.eof_bits * 1000, fb.total * 1000)


@pytest.mark.parametrize("bad, match", [
    (msg(0x800, b""), "11-bit"),
    (msg(0x2000_0000, b"", ext=True), "29-bit"),
    (msg(0x1, bytes(9), fd=True), "not a valid CAN FD length"),
    (msg(0x1, fd=True, remote=True), "no remote frames"),
])
def test_invalid_frames_name_the_frame(bad, match):
    with pytest.raises(HilError, match=match):
        frame_bits(bad)
    with pytest.raises(HilError, match="frame 0x"):
        frame_bits(bad)


def test_invalid_rates():
    with pytest.raises(HilError, match="bitrate"):
        CanBusModel(0)
    with pytest.raises(HilError, match="data_bitrate"):
        frame_times_ns(msg(1, b""), 1_000_000, -5)
    with pytest.raises(HilError, match="queue"):
        CanBusModel(queue="lifo")


# --- arbitration ---------------------------------------------------------------------------------------


def _winner(*frames):
    bus = CanBusModel()
    for node, m in enumerate(frames):
        bus.submit(0, node, m)
    bus.run_until(10**9)
    return [d.node for d in bus.deliveries()]


def test_arbitration_rules():
    std, ext = msg(0x123, b"\x01"), msg(0x123 << 18, b"\x01", ext=True)  # same base identifier
    assert _winner(ext, std) == [1, 0]  # standard data frame beats extended (SRR, IDE recessive)
    assert _winner(msg(0x123 << 18, ext=True, remote=True), msg(0x123, remote=True)) == [1, 0]
    assert _winner(msg(0x123, remote=True, dlc=1), msg(0x123, b"\x01")) == [1, 0]  # data beats remote
    assert _winner(msg(0x124, b""), msg(0x123 << 18 | 0x3FFFF, b"", ext=True)) == [1, 0]  # base id first
    with pytest.raises(HilError, match="same arbitration field"):
        _winner(msg(0x181, b"\x00"), msg(0x181, b"\x01"))
    with pytest.raises(HilError, match="same arbitration field"):
        _winner(msg(0x181, bytes(8)), msg(0x181, bytes(8), fd=True))  # RRS = RTR = 0: tie


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.integers(0, 0x1FFFFFFF)), min_size=2, max_size=6, unique=True))
def test_arbitration_order_matches_identifier_order(ids):
    """Brute force: the ISO priority order is (base id, standard before extended, extension)."""
    frames = [msg(i, b"", ext=True) if ext else msg(i & 0x7FF, b"") for ext, i in ids]
    keys = {(f.arbitration_id, f.is_extended_id) for f in frames}
    if len(keys) < len(frames):
        return
    order = _winner(*frames)

    def prio(f):
        base = f.arbitration_id >> 18 if f.is_extended_id else f.arbitration_id
        return (base, f.is_extended_id, f.arbitration_id & 0x3FFFF if f.is_extended_id else 0)

    assert order == sorted(range(len(frames)), key=lambda k: prio(frames[k]))
    assert sorted(arbitration_field(f) for f in frames) == [arbitration_field(frames[k]) for k in order]


def test_three_tpdos_answer_one_sync_in_id_order_and_rpdos_queue_behind():
    lo = Layout.build(3, "cia402")
    bus = CanBusModel(1_000_000)
    bus.submit(0, "fw", lo.encode_sync(7))
    got = bus.run_until(bus.next_delivery_ns())  # end of the SYNC's EOF
    assert [d.msg.arbitration_id for d in got] == [0x080]
    t_sync = got[0].delivery_ns
    sync_bits = frame_bits(lo.encode_sync(7))
    assert t_sync == sync_bits.eof_bits * 1000 and got[0].start_ns == 0
    tpdos = lo.encode_feedback([1000, -2000, 3000], [10, -20, 30])
    for m in reversed(tpdos):  # drive 3 answers first: arbitration, not submission order, decides
        bus.submit(t_sync, f"drive{m.arbitration_id - 0x180}", m)
    rpdos = lo.encode_command([5, -6, 7])
    for m in rpdos:
        bus.submit(t_sync + 1, "fw", m)  # computed meanwhile: queued behind the TPDOs on the wire
    got = bus.run_until(10**6)
    assert [d.msg.arbitration_id for d in got] == [0x181, 0x182, 0x183, 0x201, 0x202, 0x203]
    # back to back: each frame starts at the end of the previous one's intermission
    t = sync_bits.total * 1000
    for d, m in zip(got, tpdos + rpdos):
        fb = frame_bits(m)
        assert d.start_ns == t and d.delivery_ns == t + fb.eof_bits * 1000
        assert bytes(d.msg.data) == bytes(m.data)
        t += fb.total * 1000
    assert bus.busy_ns(0, t) == t  # no gap


@pytest.mark.parametrize("queue, order", [("fifo", [0x203, 0x202, 0x201]), ("priority", [0x201, 0x202, 0x203])])
def test_node_queue_policy(queue, order):
    lo = Layout.build(3, "cia402")
    bus = CanBusModel(queue=queue)
    for m in reversed(lo.encode_command([1, 2, 3])):
        bus.submit(0, "fw", m)
    bus.run_until(10**6)
    assert [d.msg.arbitration_id for d in bus.deliveries()] == order


def test_no_preemption_by_a_later_lower_identifier():
    bus = CanBusModel()
    high = msg(0x300, bytes(8))
    bus.submit(0, "a", high)
    bus.submit(1, "b", msg(0x100, bytes(8)))  # one ns after SOF of 0x300: too late
    got = bus.run_until(10**6)
    assert [d.node for d in got] == ["a", "b"]
    assert got[1].start_ns == frame_duration_ns(high, 1_000_000)


def test_hand_computed_fd_example():
    """Two FD frames without dynamic stuff bits (alternating bits) at 1/5 Mbit/s, both queued at t = 0.
    0x2AA, 8 bytes: nominal SOF..BRS 17 + ACK, ACK del, EOF 9 = 26 bits = 26 us; data phase ESI 1 + DLC 4
    + 64 + stuff count 4 + CRC-17 17 + 6 fixed stuff + CRC del 1 = 97 bits = 19.4 us; EOF at 45.4 us, IFS to
    48.4 us. 0x555, 12 bytes: data phase 129 bits = 25.8 us; SOF at 48.4 us, EOF at 48.4 + 51.8 = 100.2 us."""
    bus = CanBusModel(1_000_000, 5_000_000)
    bus.submit(0, "A", msg(0x555, b"\x55" * 12, fd=True))
    bus.submit(0, "B", msg(0x2AA, b"\x55" * 8, fd=True))
    assert bus.next_delivery_ns() == 45_400
    assert bus.run_until(45_399) == []
    (first,) = bus.run_until(45_400)
    assert (first.node, first.start_ns, first.delivery_ns) == ("B", 0, 45_400)
    assert bus.next_delivery_ns() == 100_200
    (second,) = bus.run_until(200_000)
    assert (second.node, second.start_ns, second.delivery_ns) == ("A", 48_400, 100_200)
    assert bus.busy_ns(0, 200_000) == 48_400 + 54_800
    assert bus.next_delivery_ns() is None


def test_periodic_load_equals_sum_of_durations_over_period():
    lo = Layout.build(3, "cia402")
    period, periods = 1_000_000, 20
    bus = CanBusModel(1_000_000)
    expected = 0
    for k in range(periods):
        t = k * period
        frames = [("fw", lo.encode_sync(k % 256))] + \
                 [(f"d{m.arbitration_id}", m) for m in lo.encode_feedback([k, 2 * k, -k], [1, 2, 3])] + \
                 [("fw", m) for m in lo.encode_command([k, -k, 3 * k])]
        busy = 0
        for node, m in frames:
            bus.submit(t, node, m)
            busy += frame_duration_ns(m, 1_000_000)
        bus.run_until(t + period)
        assert bus.busy_ns(t, t + period) == busy
        expected += busy
    assert bus.busy_fraction(0, periods * period) == expected / (periods * period)
    # the same as the mean of the per-frame bit counts of the frames actually sent
    bits = sum(tx.bits.total for tx in bus.transmissions())
    assert expected == bits * 1000


def test_busy_window_partial_overlap_and_errors():
    bus = CanBusModel()
    m = msg(0x10, bytes(8))
    bus.submit(0, "a", m)
    bus.run_until(10**6)
    d = frame_duration_ns(m, 1_000_000)
    assert bus.busy_ns(10, 20) == 10 and bus.busy_ns(d - 5, d + 5) == 5 and bus.busy_ns(d, d + 100) == 0
    with pytest.raises(HilError, match="run_until"):
        bus.busy_ns(0, 2 * 10**6)
    with pytest.raises(HilError, match="before"):
        bus.submit(10, "a", m)
    with pytest.raises(HilError, match="goes back"):
        bus.run_until(5)


def test_forget_until_keeps_later_windows_exact():
    lo = Layout.build(3, "cia402")
    period = 1_000_000
    full, short = CanBusModel(), CanBusModel()
    for k in range(10):
        for bus in (full, short):
            bus.submit(k * period, "fw", lo.encode_sync(k))
            for m in lo.encode_feedback([k, 1, 2], [3, 4, 5]):
                bus.submit(k * period + 100_000, f"d{m.arbitration_id}", m)
            bus.run_until((k + 1) * period)
        if k == 4:
            assert short.forget_until(5 * period) == 20
    assert short.busy_ns(5 * period, 10 * period) == full.busy_ns(5 * period, 10 * period) > 0
    def key(ds):
        return [(d.delivery_ns, d.start_ns, d.node, d.msg.arbitration_id, bytes(d.msg.data)) for d in ds]

    assert key(short.deliveries()) == key(full.deliveries())[20:]
    with pytest.raises(HilError, match="forgotten"):
        short.busy_ns(0, period)


def _script(seed_offset=0):
    lo = Layout.build(3, "fd")
    calls = []
    for k in range(50):
        t = k * 500_000 + (k * 7919 + seed_offset) % 3000
        calls.append((t, "fw", lo.encode_sync(k % 256)))
        calls += [(t + 60_000, "drive", m) for m in lo.encode_feedback([k, -k, 2 * k], [3, 4, 5])]
        calls += [(t + 61_000 + k % 5, "fw", m) for m in lo.encode_command([k, k, -k])]
    return sorted(calls, key=lambda c: c[0])


def _run(calls, step):
    bus = CanBusModel(1_000_000, 5_000_000, loss=LossModel({0x181: 0.2}, seed=3))
    out = []
    i = 0
    horizon = 0
    while i < len(calls) or bus.pending():
        horizon += step
        while i < len(calls) and calls[i][0] < horizon:
            bus.submit(*calls[i])
            i += 1
        out += bus.run_until(horizon)
    out += bus.run_until(horizon + 10**7)
    return [(d.delivery_ns, d.start_ns, d.node, d.msg.arbitration_id, bytes(d.msg.data)) for d in out], bus


def test_deterministic_and_independent_of_the_run_until_steps():
    a, bus_a = _run(_script(), 1_000)
    b, _ = _run(_script(), 1_000)
    c, bus_c = _run(_script(), 250_000)
    assert a == b == c
    assert [tuple(d[:3]) for d in a] == [(d.delivery_ns, d.start_ns, d.node) for d in bus_a.deliveries()]
    assert bus_a.frame_counts() == bus_c.frame_counts()
    assert 0 < bus_a.frame_counts()[0x181][1] < 50  # some TPDOs lost


def test_reused_messages_are_snapshotted():
    lo = Layout.build(1, "cia402", reuse=True)
    bus = CanBusModel()
    bus.submit(0, "d", lo.encode_feedback([1], [2])[0])
    bus.submit(0, "d", lo.encode_feedback([3], [4])[0])  # same object, new data
    bus.run_until(10**6)
    assert [lo.decode(d.msg).values for d in bus.deliveries()] == [{"pos_1": 1, "vel_1": 2}, {"pos_1": 3, "vel_1": 4}]


# --- loss ----------------------------------------------------------------------------------------------


def test_lost_frame_occupies_the_wire_and_is_not_delivered():
    lo = Layout.build(3, "cia402")
    fb = lo.encode_feedback([1, 2, 3], [4, 5, 6])

    def run(loss):
        bus = CanBusModel(loss=loss)
        for m in fb:
            bus.submit(0, f"d{m.arbitration_id}", m)
        bus.run_until(10**6)
        return bus

    lossless, lossy = run(None), run(LossModel({0x182: Schedule([0])}))
    assert [d.msg.arbitration_id for d in lossy.deliveries()] == [0x181, 0x183]
    assert [(t.start_ns, t.end_ns) for t in lossy.transmissions()] == \
           [(t.start_ns, t.end_ns) for t in lossless.transmissions()]
    assert [t.lost for t in lossy.transmissions()] == [False, True, False]
    assert lossy.busy_ns(0, 10**6) == lossless.busy_ns(0, 10**6)
    assert lossy.loss.counts() == {0x181: (1, 0), 0x182: (1, 1), 0x183: (1, 0)}
    assert lossy.frame_counts() == {0x181: (1, 0), 0x182: (1, 1), 0x183: (1, 0)}


def test_probability_loss_rate_and_seeding():
    p, n = 0.1, 20_000
    lm = LossModel({0x181: p}, seed=42)
    lost = [lm.decide(0x181)[1] for _ in range(n)]
    k = sum(lost)
    assert abs(k - p * n) < 5 * math.sqrt(n * p * (1 - p))
    again = LossModel({0x181: p}, seed=42)
    assert [again.decide(0x181)[1] for _ in range(n)] == lost
    other = LossModel({0x181: p}, seed=43)
    assert [other.decide(0x181)[1] for _ in range(n)] != lost
    # interleaving other identifiers does not change 0x181's pattern
    mixed = LossModel({0x181: p, 0x182: 0.5}, default=0.3, seed=42)
    pattern = []
    for _ in range(n):
        mixed.decide(0x182)
        mixed.decide(0x7FF)
        pattern.append(mixed.decide(0x181)[1])
    assert pattern == lost
    assert mixed.counts()[0x181] == (n, k)
    assert LossModel({1: 0.0}).decide(1) == (0, False) and LossModel({1: 1.0}).decide(1) == (0, True)


def test_gilbert_elliott():
    # deterministic corner: always switch state, lose exactly in the bad state
    lm = LossModel({5: GilbertElliott(1.0, 1.0)})
    assert [lm.decide(5)[1] for _ in range(6)] == [False, True, False, True, False, True]
    lm = LossModel({5: GilbertElliott(1.0, 1.0, start_bad=True)})
    assert [lm.decide(5)[1] for _ in range(4)] == [True, False, True, False]
    # statistics: share of bad frames p_gb / (p_gb + p_bg), mean burst length 1 / p_bg
    ge = GilbertElliott(0.02, 0.25)
    lm = LossModel({5: ge}, seed=1)
    seq = [lm.decide(5)[1] for _ in range(100_000)]
    share = sum(seq) / len(seq)
    assert abs(share - 0.02 / 0.27) < 0.01
    bursts = [len(list(g)) for lost, g in itertools.groupby(seq) if lost]
    assert abs(sum(bursts) / len(bursts) - 4.0) < 0.25
    assert lm.describe()["rules"]["0x5"]["gilbert_elliott"]["p_bad_to_good"] == 0.25


def test_schedule_and_invalid_rules():
    lm = LossModel({0x80: Schedule([1, 3])})
    assert [lm.decide(0x80) for _ in range(5)] == [(0, False), (1, True), (2, False), (3, True), (4, False)]
    assert lm.describe() == {"seed": 0, "default": None, "rules": {"0x80": {"schedule": [1, 3]}}}
    with pytest.raises(HilError, match="probability"):
        LossModel({1: 1.5})
    with pytest.raises(HilError, match="probability"):
        GilbertElliott(0.1, -0.1)
    with pytest.raises(HilError, match=">= 0"):
        Schedule([-1])


# --- the shipped layouts against busload.py -----------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["cia402", "packed", "fd"]), st.integers(1, 6), st.data())
def test_layout_frames_between_unstuffed_and_worst_case(name, n, data):
    lo = Layout.build(n, name)
    pos = data.draw(st.lists(st.integers(-2**31, 2**31 - 1), min_size=n, max_size=n))
    vel = data.draw(st.lists(st.integers(-2**31, 2**31 - 1), min_size=n, max_size=n))
    tq = data.draw(st.lists(st.integers(-2**15, 2**15 - 1), min_size=n, max_size=n))
    for m in [lo.encode_sync(0), *lo.encode_feedback(pos, vel), *lo.encode_command(tq)]:
        fb = frame_bits(m)
        worst = bl.frame_bits(len(m.data), fd=m.is_fd, brs=m.is_fd)
        assert worst.total_unstuffed == fb.total_unstuffed <= fb.total <= worst.total
        exact_ns = frame_times_ns(fb, 1_000_000, 5_000_000)[1]
        assert exact_ns <= bl.frame_time_ns(worst, 1_000_000, 5_000_000)


# --- bus invariants on random schedules ----------------------------------------------------------------


def _prio(m):
    """ISO priority as numbers (not the bit string the model compares): base id, standard before extended,
    extension, data before remote."""
    base = m.arbitration_id >> 18 if m.is_extended_id else m.arbitration_id
    ext = m.arbitration_id & 0x3FFFF if m.is_extended_id else -1
    return (base, m.is_extended_id, ext, m.is_remote_frame)


@st.composite
def schedules(draw):
    n = draw(st.integers(1, 14))
    idents = draw(st.lists(st.tuples(st.booleans(), st.integers(0, 0x1FFFFFFF)), min_size=n, max_size=n,
                           unique_by=lambda x: (x[0], x[1] if x[0] else x[1] & 0x7FF)))
    out = []
    for ext, i in idents:
        fd = draw(st.booleans())
        length = draw(st.sampled_from(FD_LENGTHS if fd else range(9)))
        m = msg(i if ext else i & 0x7FF, bytes(draw(st.binary(min_size=length, max_size=length))), ext=ext,
                fd=fd, brs=draw(st.booleans()) if fd else False)
        out.append((draw(st.integers(0, 1_500_000)), draw(st.integers(0, 3)), m))
    return sorted(out, key=lambda x: x[0])


@settings(max_examples=60, deadline=None)
@given(schedules(), st.sampled_from(["fifo", "priority"]), st.integers(1, 400_000))
def test_bus_invariants(calls, queue, step):
    """Checked on the result, independently of how the model gets there: every frame once, one at a time,
    exact durations, work conserving, per-node FIFO order, and the winner of every arbitration beats every
    frame offered at that instant by the numeric ISO priority."""
    bus = CanBusModel(500_000, 2_000_000, queue=queue)
    horizon, i = 0, 0
    while i < len(calls):
        horizon += step
        while i < len(calls) and calls[i][0] < horizon:
            t, node, m = calls[i]
            bus.submit(t, node, m)
            i += 1
        bus.run_until(horizon)
    bus.run_until(horizon + 10**8)
    txs = list(bus.transmissions())
    assert len(txs) == len(calls) and bus.pending() == 0
    order = {(node, m.arbitration_id, m.is_extended_id): k for k, (_t, node, m) in enumerate(calls)}

    def seq(tx):  # submission order
        return order[(tx.node, tx.msg.arbitration_id, tx.msg.is_extended_id)]

    prev_end = 0
    for k, tx in enumerate(txs):
        eof, total = frame_times_ns(frame_bits(tx.msg), 500_000, 2_000_000)
        assert (tx.delivery_ns - tx.start_ns, tx.end_ns - tx.start_ns) == (eof, total)
        assert tx.start_ns >= prev_end and tx.start_ns >= tx.submit_ns
        waiting = [o for o in txs[k + 1:] if o.submit_ns <= tx.start_ns]  # pending at this start, sent later
        assert tx.start_ns == max(prev_end, min([tx.submit_ns] + [o.submit_ns for o in waiting]))
        if queue == "fifo":
            offered = [o for o in waiting if all(seq(o) < seq(p) for p in waiting + [tx]
                                                 if p.node == o.node and p is not o)]
            assert all(seq(o) > seq(tx) for o in waiting if o.node == tx.node)
        else:
            offered = waiting
        assert all(_prio(o.msg) > _prio(tx.msg) for o in offered)
        prev_end = tx.end_ns
    assert [tuple(d) for d in bus.deliveries()] == [(t.delivery_ns, t.start_ns, t.node, t.msg) for t in txs]
