"""Bus-load numbers: frame lengths from the standard formulas, and the thesis setups."""

from __future__ import annotations

from fractions import Fraction

import pytest

from hil.cli.busload import main
from hil.protocol import Layout, Scaling, pick_widths
from hil.protocol.busload import advise, bus_load, compare, frame_bits, frame_time_ns


@pytest.mark.parametrize("n, worst, plain", [(0, 55, 47), (1, 65, 55), (2, 75, 63), (4, 95, 79), (6, 115, 95),
                                             (8, 135, 111)])
def test_classic_standard_frame_lengths(n, worst, plain):
    b = frame_bits(n)
    assert (b.total, b.total_unstuffed, b.data) == (worst, plain, 0)


def test_classic_extended_frame_length():
    b = frame_bits(8, extended=True)
    assert (b.total, b.total_unstuffed) == (160, 131)


def test_fd_frame_lengths_by_field():
    # 64 bytes, 11-bit id, BRS: arbitration 17 + 4 stuff + 12 tail nominal; data 5 + 512 + 4 + 21 + 1 + 7 fixed
    # + (floor((17 + 5 + 512 - 1) / 4) - 4) = 129 dynamic stuff bits
    b = frame_bits(64, fd=True, brs=True)
    assert (b.nominal, b.nominal_unstuffed) == (33, 29)
    assert (b.data, b.data_unstuffed) == (550 + 129, 550)
    # 8 bytes: CRC-17, 6 fixed stuff bits
    b8 = frame_bits(8, fd=True, brs=True)
    assert b8.data_unstuffed == 5 + 64 + 4 + 17 + 1 + 6
    assert frame_time_ns(b, 1_000_000, 5_000_000) == 33_000 + 679 * 200
    nobrs = frame_bits(64, fd=True, brs=False)
    assert nobrs.data == 0 and nobrs.nominal == b.total
    with pytest.raises(ValueError, match="not a valid CAN FD payload length"):
        frame_bits(9, fd=True)
    with pytest.raises(ValueError, match="0..8"):
        frame_bits(9)


def test_three_dof_half_ms_one_frame_per_joint_does_not_fit_at_1_mbit():
    load = bus_load(Layout.build(3, "cia402"), 500_000, 1_000_000, heartbeat_period_ns=None)
    # SYNC 65 + 3 TPDO x 135 + 3 RPDO(2 B) x 75 = 695 bits = 695 us per 500 us
    assert load.busy_ns == 695_000 and load.busy_ns_unstuffed == (55 + 3 * 111 + 3 * 63) * 1000
    assert not load.fits and load.load > 1.3 and load.load_unstuffed > 1.0
    text = advise(load, compare(3, 500_000, 1_000_000, 5_000_000))
    assert "DOES NOT FIT" in text and "could not carry it" in text and "alternative: fd" in text


def test_three_dof_half_ms_fd_fits_at_1_5_mbit():
    load = bus_load(Layout.build(3, "fd"), 500_000, 1_000_000, 5_000_000)
    assert load.fits and load.load < 0.5


def test_three_dof_half_ms_packed_fits_with_resolution_derived_widths():
    # 2^20 increments/rev, |q| <= 3 rad, |dq| <= 6 rad/s, per mille torque up to the rated torque:
    # 20 + 21 bits per joint, 123 bits of feedback in 2 TPDOs, 3 x 11 bits of torque in one RPDO
    sc = Scaling.per_mille([1 << 20] * 3, [50.0] * 3)
    maxima = sc.max_counts([3.0] * 3, [6.0] * 3, [50.0] * 3)
    w = pick_widths(*maxima, layout="packed")
    assert w == {"pos_bits": 20, "vel_bits": 21, "torque_bits": 11}
    lo = Layout.build(3, "packed", **w)
    assert len(lo.feedback_frames) == 2 and len(lo.command_frames) == 1
    load = bus_load(lo, 500_000, 1_000_000)
    assert load.fits and load.load < 0.95
    # with the CiA sizes kept (32/32/16) packing the torques alone is not enough, nor with a 24-bit encoder
    assert not bus_load(Layout.build(3, "packed"), 500_000).fits
    sc24 = Scaling.per_mille([1 << 24] * 3, [50.0] * 3)
    w24 = pick_widths(*sc24.max_counts([3.0] * 3, [6.0] * 3, [50.0] * 3), layout="packed")
    assert not bus_load(Layout.build(3, "packed", **w24), 500_000).fits


def test_two_link_1_ms_fits_in_every_layout():
    for load in compare(2, 1_000_000, 1_000_000).values():
        assert load.fits and load.load < 0.5


def test_time_frame_and_heartbeats_are_counted():
    lo = Layout.build(2, "cia402")
    base = bus_load(lo, 1_000_000, heartbeat_period_ns=None)
    with_time = bus_load(lo, 1_000_000, time_frame=True, heartbeat_period_ns=None)
    assert with_time.busy_ns - base.busy_ns == 135_000
    hb = bus_load(lo, 1_000_000, heartbeat_period_ns=100_000_000)
    assert hb.busy_ns - base.busy_ns == Fraction(2 * 65_000, 100)


def test_heartbeat_load_of_the_drives_and_the_master():
    from hil.protocol.busload import heartbeat_load

    # a 1-byte classic frame: 34 + 8 + 13 = 55 bits, worst case + floor(41 / 4) = 10 stuff bits -> 65 us at 1 Mbit/s
    worst, unstuffed = heartbeat_load(2, 100_000_000, 1_000_000)
    assert worst == pytest.approx(2 * 65e-6 / 0.1) and unstuffed == pytest.approx(2 * 55e-6 / 0.1)
    assert heartbeat_load(2, 10_000_000, 500_000)[0] == pytest.approx(2 * 130e-6 / 0.01)
    assert heartbeat_load(0, 100_000_000) == (0.0, 0.0)


def test_cli_report(capsys):
    assert main(["--joints", "3", "--period-us", "500", "--data-bitrate", "5000000"]) == 0
    out = capsys.readouterr().out
    assert "cia402" in out and "DOES NOT FIT" in out and out.count("fits") >= 1
    assert main(["--joints", "3", "--period-us", "500", "--layout", "cia402", "--detail"]) == 1
    assert "0x181 TPDO1_1" in capsys.readouterr().out
    assert main(["--joints", "0", "--period-us", "500"]) == 2
    assert "n_joints" in capsys.readouterr().err
