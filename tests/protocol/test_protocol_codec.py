"""Codec properties: round trips over each field's full range, loud errors, unknown ids."""

from __future__ import annotations

import copy

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.protocol import (
    COMMAND,
    FEEDBACK,
    CodecError,
    Collector,
    Layout,
    Scaling,
    UnknownFrameError,
    pick_widths,
    signed_bits,
)
from hil.protocol.codec import FD_LENGTHS, NMT_OPERATIONAL


def ints(bits: int, signed: bool = True):
    if signed:
        return st.integers(-(1 << (bits - 1)), (1 << (bits - 1)) - 1)
    return st.integers(0, (1 << bits) - 1)


@st.composite
def layouts(draw, reuse=None):
    name = draw(st.sampled_from(["cia402", "packed", "fd"]))
    n = draw(st.integers(1, 7))
    if name == "packed":
        w = {k: draw(st.integers(2, 64)) for k in ("pos_bits", "vel_bits", "torque_bits")}
    else:
        w = {"pos_bits": draw(st.sampled_from([32, 64])), "vel_bits": draw(st.sampled_from([32, 64])),
             "torque_bits": draw(st.sampled_from([16, 32]))}
    r = draw(st.booleans()) if reuse is None else reuse
    return Layout.build(n, name, reuse=r, **w)


@st.composite
def layout_and_sample(draw):
    lo = draw(layouts())
    n = lo.n_joints
    pos = draw(st.lists(ints(lo.pos_bits), min_size=n, max_size=n))
    vel = draw(st.lists(ints(lo.vel_bits), min_size=n, max_size=n))
    tq = draw(st.lists(ints(lo.torque_bits), min_size=n, max_size=n))
    return lo, pos, vel, tq


SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(layout_and_sample())
def test_feedback_and_command_round_trip(case):
    lo, pos, vel, tq = case
    fb = lo.encode_feedback(pos, vel)
    assert len(fb) == len(lo.feedback_frames)
    assert lo.decode_feedback(reversed(list(fb))) == (tuple(pos), tuple(vel))
    cmd = lo.encode_command(tq)
    assert lo.decode_command(cmd) == tuple(tq)
    for m in fb + cmd:
        spec = lo.by_id[m.arbitration_id]
        assert not m.is_extended_id and m.is_fd == spec.fd and m.bitrate_switch == spec.fd
        assert m.dlc == len(m.data) == spec.length
        if m.is_fd:
            assert len(m.data) in FD_LENGTHS
        else:
            assert len(m.data) <= 8
        rec = lo.decode(m)
        assert rec.kind in (FEEDBACK, COMMAND) and rec.node == spec.node and rec.spec is spec
        for quantity, joint, value in rec.joint_values():
            assert value == {"pos": pos, "vel": vel, "torque": tq}[quantity][joint]


@SETTINGS
@given(layouts(), ints(8, False), ints(64, False))
def test_sync_and_time_round_trip(lo, counter, t_ns):
    rec = lo.decode(lo.encode_sync(counter))
    assert (rec.kind, rec.node, rec.values) == ("sync", 0, {"counter": counter})
    m = lo.encode_time(t_ns)
    assert m.arbitration_id == 0x100 and len(m.data) == 8
    assert lo.decode(m).values == {"t_ns": t_ns}


@SETTINGS
@given(layouts(reuse=False), st.data())
def test_heartbeat_and_emcy_round_trip(lo, data):
    node = data.draw(st.sampled_from(lo.nodes))
    state = data.draw(ints(8, False))
    hb = lo.encode_heartbeat(node, state)
    assert hb.arbitration_id == 0x700 + node
    assert lo.decode(hb) == lo.decode(hb) and lo.decode(hb).values == {"nmt_state": state}
    code, reg, vendor = data.draw(ints(16, False)), data.draw(ints(8, False)), data.draw(ints(40, False))
    em = lo.encode_emcy(node, code, reg, vendor)
    assert em.arbitration_id == 0x80 + node and len(em.data) == 8
    rec = lo.decode(em)
    assert rec.kind == "emcy" and rec.node == node
    assert rec.values == {"error_code": code, "error_register": reg, "vendor": vendor}
    assert em.data[:2] == code.to_bytes(2, "little") and em.data[2] == reg


def _overflow(bits: int):
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return st.one_of(st.integers(hi + 1, hi + (1 << 70)), st.integers(lo - (1 << 70), lo - 1))


@SETTINGS
@given(layout_and_sample(), st.data())
def test_out_of_range_raises_naming_the_field(case, data):
    lo, pos, vel, tq = case
    j = data.draw(st.integers(0, lo.n_joints - 1))
    which = data.draw(st.sampled_from(["pos", "vel", "torque"]))
    bad = data.draw(_overflow({"pos": lo.pos_bits, "vel": lo.vel_bits, "torque": lo.torque_bits}[which]))
    seq = {"pos": pos, "vel": vel, "torque": tq}[which]
    seq[j] = bad
    with pytest.raises(CodecError) as exc:
        if which == "torque":
            lo.encode_command(tq)
        else:
            lo.encode_feedback(pos, vel)
    text = str(exc.value)
    assert f"{which}_{j + 1} = {bad}" in text and "outside INT" in text and "\n" not in text


@SETTINGS
@given(layouts(), st.one_of(st.integers(256, 1 << 40), st.integers(-(1 << 40), -1)))
def test_sync_counter_out_of_range(lo, counter):
    with pytest.raises(CodecError, match="counter"):
        lo.encode_sync(counter)


@pytest.mark.parametrize("t_ns", [-1, 1 << 64])
def test_time_out_of_range(t_ns):
    with pytest.raises(CodecError, match="t_ns"):
        Layout.build(2).encode_time(t_ns)


@pytest.mark.parametrize("name", ["cia402", "packed", "fd"])
def test_floats_are_refused_not_rounded(name):
    lo = Layout.build(2, name, pos_bits=32, vel_bits=32, torque_bits=16)
    with pytest.raises(CodecError, match="not an integer"):
        lo.encode_command([1.0, 2])
    with pytest.raises(CodecError, match="not an integer"):
        lo.encode_feedback([1, 2], [3, 4.5])


def test_wrong_number_of_joints():
    lo = Layout.build(3)
    with pytest.raises(CodecError, match="3 joints"):
        lo.encode_command([1, 2])
    with pytest.raises(CodecError, match="3 joints"):
        lo.encode_feedback([1, 2, 3, 4], [1, 2, 3])


@SETTINGS
@given(layouts(), st.integers(0, 0x7FF), st.booleans())
def test_unknown_ids_are_reported(lo, arb, extended):
    msg = can.Message(arbitration_id=arb, is_extended_id=extended, data=b"\x00" * 8)
    if not extended and arb in lo.by_id:
        return
    with pytest.raises(UnknownFrameError, match="unknown frame") as exc:
        lo.decode(msg)
    assert (f"0x{arb:08X} (extended)" if extended else f"0x{arb:03X}") in str(exc.value)
    assert lo.try_decode(msg) is None and not lo.is_known(msg)


def test_wrong_length_is_reported():
    lo = Layout.build(2)
    m = lo.encode_feedback([1, 2], [3, 4])[0]
    m.data = m.data[:5]
    with pytest.raises(CodecError, match=r"TPDO1_1 \(0x181\): 5 data bytes, expected 8"):
        lo.decode(m)


def test_error_and_remote_frames_are_not_ours():
    lo = Layout.build(2)
    with pytest.raises(UnknownFrameError, match="error frame"):
        lo.decode(can.Message(arbitration_id=0x181, is_extended_id=False, is_error_frame=True, data=bytes(8)))
    with pytest.raises(UnknownFrameError, match="remote frame"):
        lo.decode(can.Message(arbitration_id=0x181, is_extended_id=False, is_remote_frame=True, dlc=8))


def test_reuse_returns_same_objects_and_default_does_not():
    lo = Layout.build(2, reuse=True)
    a = lo.encode_feedback([1, 2], [3, 4])
    keep = [copy.copy(m) for m in a]
    b = lo.encode_feedback([5, 6], [7, 8])
    assert a is b and a[0] is b[0]
    assert lo.decode_feedback(b) == ((5, 6), (7, 8))
    assert lo.decode_feedback(keep) == ((1, 2), (3, 4))
    assert lo.encode_sync(1) is lo.encode_sync(2)
    fresh = Layout.build(2)
    assert fresh.encode_feedback([1, 2], [3, 4])[0] is not fresh.encode_feedback([1, 2], [3, 4])[0]


def test_collector_assembles_and_rejects_duplicates_and_other_kinds():
    lo = Layout.build(3, "packed", pos_bits=20, vel_bits=21, torque_bits=16)
    c = Collector(lo, FEEDBACK)
    msgs = lo.encode_feedback([1, 2, 3], [-1, -2, -3])
    assert len(msgs) == 2
    assert c.add(msgs[1]) is False and c.missing() == ["TPDO1_1"]
    with pytest.raises(CodecError, match="second TPDO2_1"):
        c.add(msgs[1])
    assert c.add(msgs[0]) is True and c.complete
    assert (c.pos, c.vel) == ((1, 2, 3), (-1, -2, -3))
    c.reset()
    assert not c.complete
    with pytest.raises(CodecError, match="got sync frame SYNC"):
        c.add(lo.encode_sync(1))
    with pytest.raises(UnknownFrameError):
        c.add(can.Message(arbitration_id=0x555, is_extended_id=False, data=b""))
    with pytest.raises(CodecError, match="missing frames"):
        lo.decode_feedback(msgs[:1])


def test_cia402_byte_layout_is_the_documented_one():
    lo = Layout.build(2)
    fb = lo.encode_feedback([0x01020304, -2], [-1, 0x7FFFFFFF])
    assert [m.arbitration_id for m in fb] == [0x181, 0x182]
    assert bytes(fb[0].data) == bytes.fromhex("04030201ffffffff")
    assert bytes(fb[1].data) == bytes.fromhex("feffffffffffff7f")
    cmd = lo.encode_command([1000, -1000])
    assert [m.arbitration_id for m in cmd] == [0x201, 0x202]
    assert [bytes(m.data) for m in cmd] == [bytes.fromhex("e803"), bytes.fromhex("18fc")]
    assert bytes(lo.encode_sync(7).data) == b"\x07" and lo.encode_sync(7).arbitration_id == 0x080
    assert bytes(lo.encode_time(1).data) == bytes.fromhex("0100000000000000")
    assert bytes(lo.encode_heartbeat(2).data) == bytes([NMT_OPERATIONAL])


def test_wider_fields_move_velocity_to_tpdo2_and_torque_to_int32():
    lo = Layout.build(2, pos_bits=64, vel_bits=32, torque_bits=32)
    names = [f.name for f in lo.feedback_frames]
    assert names == ["TPDO1_1", "TPDO1_2", "TPDO2_1", "TPDO2_2"]
    assert [f.cob_id for f in lo.feedback_frames] == [0x181, 0x182, 0x281, 0x282]
    assert all(f.length == 4 for f in lo.command_frames)
    assert lo.decode_feedback(lo.encode_feedback([1 << 40, -(1 << 62)], [5, -5])) == ((1 << 40, -(1 << 62)), (5, -5))


def test_fd_layout_is_one_frame_per_direction():
    lo = Layout.build(3, "fd")
    assert [(f.name, f.cob_id, f.length, f.fd) for f in lo.feedback_frames + lo.command_frames] == [
        ("TPDO1_1", 0x181, 24, True), ("RPDO1_1", 0x201, 6, True)]
    assert not lo.sync_frame.fd and not lo.time_frame.fd
    big = Layout.build(9, "fd")  # 9 x 8 bytes = 72 > 64
    assert [f.length for f in big.feedback_frames] == [64, 8] and big.feedback_frames[1].cob_id == 0x281


def test_packed_layout_continues_on_node_2_after_four_pdos():
    lo = Layout.build(10, "packed", pos_bits=32, vel_bits=32, torque_bits=16)
    assert {f.cob_id for f in lo.feedback_frames} == {0x181, 0x281, 0x381, 0x481, 0x182, 0x282, 0x382, 0x482,
                                                      0x183, 0x283}
    assert lo.nodes == (1, 2, 3)
    assert [f.cob_id for f in lo.command_frames] == [0x201, 0x301, 0x401]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"layout": "can9"}, "unknown layout 'can9'"),
        ({"pos_bits": 24}, "pos_bits: 24 is not allowed in the cia402 layout"),
        ({"torque_bits": 64}, "torque_bits: 64 is not allowed"),
        ({"layout": "packed", "vel_bits": 65}, "vel_bits: 65 is outside 2..64"),
        ({"layout": "fd", "pos_bits": 16}, "pos_bits: 16 is not allowed in the fd layout"),
    ],
)
def test_bad_build_arguments(kwargs, match):
    with pytest.raises(CodecError, match=match):
        Layout.build(2, **kwargs)


@pytest.mark.parametrize("n", [0, 128, 2.0, True])
def test_bad_joint_count(n):
    with pytest.raises(CodecError, match="n_joints"):
        Layout.build(n)


def test_from_config():
    lo = Layout.from_config({"layout": "packed", "pos_bits": 20, "vel_bits": 21, "torque_bits": 11}, n_joints=3)
    assert (lo.name, lo.n_joints, lo.pos_bits, lo.vel_bits, lo.torque_bits) == ("packed", 3, 20, 21, 11)
    assert Layout.from_config(lo.config()) == lo
    picked = Layout.from_config({"layout": "cia402", "max_pos_counts": 1 << 31, "max_vel_counts": 1000,
                                 "max_torque_counts": 40000}, n_joints=2)
    assert (picked.pos_bits, picked.vel_bits, picked.torque_bits) == (64, 32, 32)
    assert Layout.from_config({}, n_joints=2) == Layout.build(2)
    with pytest.raises(CodecError, match=r"^bus\.torqe_bits: unknown key"):
        Layout.from_config({"torqe_bits": 16}, n_joints=2, where="bus")
    with pytest.raises(CodecError, match=r"^protocol\.pos_bits: 20 is not allowed"):
        Layout.from_config({"pos_bits": 20}, n_joints=2)
    with pytest.raises(CodecError, match=r"^protocol\.n_joints: 2 but the arm has 3"):
        Layout.from_config({"n_joints": 2}, n_joints=3)
    with pytest.raises(CodecError, match="packed layout needs"):
        Layout.from_config({"layout": "packed"}, n_joints=3)


@given(st.integers(0, (1 << 63) - 1))
def test_signed_bits_is_minimal(m):
    b = signed_bits(m)
    assert -(1 << (b - 1)) <= -m and m <= (1 << (b - 1)) - 1
    if b > 2:
        assert m > (1 << (b - 2)) - 1


def test_pick_widths():
    assert pick_widths(1 << 23, 13_400_000, 1000, "packed") == {"pos_bits": 25, "vel_bits": 25, "torque_bits": 11}
    assert pick_widths(1 << 23, 13_400_000, 1000) == {"pos_bits": 32, "vel_bits": 32, "torque_bits": 16}
    assert pick_widths(1 << 40, 13_400_000, 40_000, "fd") == {"pos_bits": 64, "vel_bits": 32, "torque_bits": 32}
    with pytest.raises(CodecError, match="more than 64"):
        pick_widths(1 << 64, 1, 1)


def test_scaling_engineering_units():
    sc = Scaling.per_mille([4096, 1 << 24], [10.0, 100.0])
    lo = Layout.build(2)
    rec = lo.decode(lo.encode_feedback([1024, -(1 << 23)], [4096, 0])[0])
    si = sc.to_si(rec)
    assert si["pos_1"] == pytest.approx(3.141592653589793 / 2) and si["vel_1"] == pytest.approx(6.283185307179586)
    rec2 = lo.decode(lo.encode_feedback([1024, -(1 << 23)], [4096, 0])[1])
    assert sc.to_si(rec2)["pos_2"] == pytest.approx(-3.141592653589793)
    assert sc.to_si(lo.decode(lo.encode_command([500, -1000])[1]))["torque_2"] == pytest.approx(-100.0)
    assert sc.to_si(lo.decode(lo.encode_time(5)))["t_ns"] == 5
    # ceil(3.2 * 2**24 / 2pi), ceil(10 * 2**24 / 2pi), 100 N*m / 0.1 N*m
    assert sc.max_counts([3.2, 3.2], [10.0, 10.0], [10.0, 100.0]) == (8544566, 26701769, 1000)
    with pytest.raises(CodecError, match="counts_per_rev"):
        Scaling((0,), (1.0,))
