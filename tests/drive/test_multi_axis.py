"""The CiA 402 multi-axis drive of the packed / fd layouts: its generated EDS against the codec and the DBC,
SDO, the 402 state machine per axis, PDO bytes = the layout's frames, fault reactions on every axis, the
firmware master's bring-up, and (lockstep, exact) a killed firmware on ch6_case_ii."""

from __future__ import annotations

import canopen
import numpy as np
import pytest
from canopen.objectdictionary import datatypes
from canopen.profiles.p402 import State402
from hypothesis import given, settings
from hypothesis import strategies as st
from sdo_client import Aborted, nmt, read_u, upload, write_u, zero_torque_after_last_sync

from hil import config
from hil.drive import (
    FAULT,
    FAULT_REACTION_ACTIVE,
    OPERATION_ENABLED,
    QUICK_STOP_ACTIVE,
    SWITCH_ON_DISABLED,
    Drive,
    DriveSet,
    can_emulate,
    master,
    multi_axis_eds,
)
from hil.drive.eds import import_multi_axis_od
from hil.errors import ConfigError
from hil.protocol import COMMAND, EMCY, FEEDBACK, Layout
from hil.protocol.dbc import load_database

MS = 1_000_000
FD3 = Layout.build(3, "fd", torque_bits=32)  # ch6_case_ii's layout (3 joints, torque INT32 in 0x2071)
FD3_16 = Layout.build(3, "fd")  # torque INT16 in 0x6071
PACKED = Layout.build(3, "packed", pos_bits=20, vel_bits=21, torque_bits=12)  # bit-packed, 2 TPDOs
FD5 = Layout.build(5, "fd")  # padded FD lengths: TPDO 40 -> 48 bytes, RPDO 10 -> 12 bytes
LAYOUTS = [FD3, FD3_16, PACKED, FD5]
BASE = {"pos": 0x6064, "vel": 0x606C}
CW = (0x06, 0x07, 0x0F)


def booted(layout: Layout, values=None) -> Drive:
    d = Drive(1, layout=layout, values=values)
    d.power_on(0)
    return d


def enabled(layout: Layout, axes=None, values=None) -> Drive:
    d = booted(layout, values)
    nmt(d, 1)
    for a in range(layout.n_joints) if axes is None else axes:
        write_u(d, 1, 0x6060 + 0x800 * a, 0, 10, 1)
        for cw in CW:
            write_u(d, 1, 0x6040 + 0x800 * a, 0, cw, 2)
    return d


def emcy_codes(layout: Layout, msgs) -> list[int]:
    return [r.values["error_code"] for r in (layout.decode(m) for m in msgs) if r.kind == EMCY]


def sw_state(statusword: int) -> str:
    return next(s for s, (mask, bits) in State402.SW_MASK.items() if statusword & mask == bits)


# --- the generated EDS and the protocol agree ------------------------------------------------------


@pytest.mark.parametrize("layout", LAYOUTS, ids=repr)
def test_generated_eds_default_pdos_are_the_layouts_frames_and_the_dbc(layout):
    """Read by canopen's EDS import (not by hil.drive): every PDO of the layout is a default PDO of node 1
    whose mapping describes the same bits as the codec's FrameSpec and the DBC's signals."""
    od = import_multi_axis_od(layout)
    db = load_database(layout)
    used = {FEEDBACK: set(), COMMAND: set()}
    for spec in layout.feedback_frames + layout.command_frames:
        rx = spec.kind == COMMAND
        base = 0x1400 if rx else 0x1800
        (number,) = [k for k in range(4) if od[base + k][1].default == spec.cob_id]  # valid: bit 31 clear
        used[spec.kind].add(number)
        entries = [od[base + 0x200 + number][s].default for s in range(1, od[base + 0x200 + number][0].default + 1)]
        mapped = [(e >> 16, (e >> 8) & 0xFF, e & 0xFF) for e in entries]
        assert [b for *_, b in mapped] == [f.bits for f in spec.fields]
        starts = [sum(b for *_, b in mapped[:k]) for k in range(len(mapped))]
        assert starts == [f.start for f in spec.fields]
        msg = db.get_message_by_frame_id(spec.cob_id)
        signals = {s.name: s for s in msg.signals}
        for (index, sub, bits), f, start in zip(mapped, spec.fields, starts):
            want = BASE.get(f.quantity) or (0x2071 if layout.torque_bits > 16 else 0x6071)
            assert index == want + 0x800 * f.joint and sub == 0  # the joint's axis: 0x6000 + 0x800 * joint
            var = od[index]
            assert var.pdo_mappable and bits <= len(var) and (var.data_type in datatypes.SIGNED_TYPES) == f.signed
            s = signals[f.name]
            assert (s.start, s.length, s.is_signed) == (start, bits, True)
        assert msg.length == spec.length and msg.is_fd == spec.fd
        n_bytes = -(-(starts[-1] + mapped[-1][2]) // 8)
        fd_lengths = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)  # ISO 11898-1 DLC 0..15
        assert spec.length == (min(n for n in fd_lengths if n >= n_bytes) if spec.fd else n_bytes)
    for rx, kind in ((True, COMMAND), (False, FEEDBACK)):  # the other PDOs are disabled
        base = 0x1400 if rx else 0x1800
        for k in set(range(4)) - used[kind]:
            assert od[base + k][1].default & 0x8000_0000


def test_eds_text_is_a_file_a_stock_master_loads(tmp_path):
    p = tmp_path / "drive.eds"
    p.write_text(multi_axis_eds(FD3))
    od = canopen.objectdictionary.import_od(str(p), 1)
    assert od[0x1000].default == 0x00020192
    for a in range(3):
        o = 0x800 * a
        for index, dtype in ((0x6040, datatypes.UNSIGNED16), (0x6041, datatypes.UNSIGNED16),
                             (0x6060, datatypes.INTEGER8), (0x6064, datatypes.INTEGER32),
                             (0x606C, datatypes.INTEGER32), (0x6071, datatypes.INTEGER16),
                             (0x6077, datatypes.INTEGER16), (0x2071, datatypes.INTEGER32)):
            assert od[index + o].data_type == dtype, hex(index + o)
    assert od["Controlword"].index == 0x6040 and od["Controlword axis 3"].index == 0x7040
    assert 0x7840 not in od  # three axes only


def test_layouts_one_drive_cannot_carry_are_refused_or_plain():
    many = Layout.build(9, "fd")
    assert not can_emulate(many) and can_emulate(FD3) and can_emulate(PACKED)
    with pytest.raises(ConfigError, match=r"^drive 1: a CiA 402 multi-axis drive has at most 8 axes"):
        multi_axis_eds(many)
    wide = Layout.build(2, "fd", pos_bits=64)
    with pytest.raises(ConfigError, match=r"^drive 1: the multi-axis drive maps"):
        Drive(1, layout=wide)
    with pytest.raises(ConfigError, match=r"^drive 1: object 0x7840:0 is not in the EDS"):
        Drive(1, layout=FD3, values={0x7840: 1})


# --- SDO, NMT --------------------------------------------------------------------------------------


def test_sdo_reads_of_device_type_identity_and_per_axis_objects():
    d = booted(FD3, {0x6876: 4321})
    assert read_u(d, 1, 0x1000) == 0x00020192
    assert read_u(d, 1, 0x1018, 2) == 0x402 and read_u(d, 1, 0x1018, 4) == 0x48490000 + 1
    assert read_u(d, 1, 0x6876) == 4321 and read_u(d, 1, 0x6076) != 4321  # axis 2's rated torque only
    assert upload(d, 1, 0x1008).startswith(b"hil-emulator")  # segmented
    for a in range(3):
        assert sw_state(read_u(d, 1, 0x6041 + 0x800 * a)) == SWITCH_ON_DISABLED
    with pytest.raises(Aborted) as e:
        read_u(d, 1, 0x7840)
    assert e.value.code == 0x06020000
    with pytest.raises(Aborted) as e:
        write_u(d, 1, 0x6841, 0, 0, 2)  # statusword: read-only
    assert e.value.code == 0x06010002


# --- the 402 state machine per axis ----------------------------------------------------------------


def test_each_axis_has_its_own_state_machine_and_torque():
    d = booted(FD3_16)
    nmt(d, 1)
    for a in (0, 2):
        write_u(d, 1, 0x6060 + 0x800 * a, 0, 0, 1)  # no mode (the EDS default is 10)
    for cw in CW:
        write_u(d, 1, 0x6840, 0, cw, 2)  # only axis 2 enabled
    assert d.axis_states == (SWITCH_ON_DISABLED, OPERATION_ENABLED, SWITCH_ON_DISABLED)
    (rpdo,) = FD3_16.encode_command([100, 200, 300])
    d.on_frame(2, rpdo)
    assert d.target_torques == (0, 200, 0) and d.axis_torque_enabled == (False, True, False)
    for a in (0, 2):
        for cw in CW:
            write_u(d, 3, 0x6040 + 0x800 * a, 0, cw, 2)
    assert d.target_torques == (0, 200, 0)  # modes of operation of axes 1 and 3 are still 0 (no mode)
    write_u(d, 4, 0x6060, 0, 10, 1)
    write_u(d, 4, 0x7060, 0, 10, 1)
    assert d.target_torques == (100, 200, 300)
    write_u(d, 5, 0x6872, 0, 150, 2)  # axis 2's max torque
    assert d.target_torques == (100, 150, 300)
    write_u(d, 6, 0x6840, 0, 0x02, 2)  # quick stop on axis 2 only (braking torque 0: off at once)
    assert d.axis_states == (OPERATION_ENABLED, SWITCH_ON_DISABLED, OPERATION_ENABLED)
    assert d.target_torques == (100, 0, 300)
    assert sw_state(read_u(d, 7, 0x6841)) == SWITCH_ON_DISABLED and sw_state(read_u(d, 7, 0x7041)) == OPERATION_ENABLED


@settings(max_examples=40, deadline=None)
@given(st.lists(st.lists(st.sampled_from([0x00, 0x02, 0x06, 0x07, 0x0F, 0x80]), max_size=6), min_size=3, max_size=3))
def test_per_axis_controlwords_match_independent_single_axis_drives(cws):
    """Brute-force cross-check: axis a of the multi-axis drive behaves as a one-axis cia402 drive given the
    same controlwords (state, statusword, torque)."""
    from hil.protocol import Layout as L

    d = enabled(FD3_16, axes=[])
    singles = []
    lay1 = L.build(3)
    for a in range(3):
        s = Drive(a + 1, layout=lay1)
        s.power_on(0)
        s.on_frame(0, lay1.encode_nmt(0x01, a + 1))
        write_u(s, 1, 0x6060, 0, 10, 1)
        write_u(d, 1, 0x6060 + 0x800 * a, 0, 10, 1)
        singles.append(s)
    for a, seq in enumerate(cws):
        for cw in seq:
            write_u(d, 2, 0x6040 + 0x800 * a, 0, cw, 2)
            write_u(singles[a], 2, 0x6040, 0, cw, 2)
    tq = [111, -222, 333]
    d.on_frame(3, FD3_16.encode_command(tq)[0])
    for a, s in enumerate(singles):
        s.on_frame(3, lay1.encode_command(tq)[a])
        assert d.axis_states[a] == s.state
        assert read_u(d, 4, 0x6041 + 0x800 * a) == s.statusword
        assert d.target_torques[a] == s.target_torque_counts


# --- PDOs: the drive's bytes are the codec's -------------------------------------------------------


@pytest.mark.parametrize("layout", LAYOUTS, ids=repr)
def test_tpdos_are_the_layouts_feedback_frames_and_rpdos_its_commands(layout):
    lim = {q: (1 << (b - 1)) - 1 for q, b in (("pos", layout.pos_bits), ("vel", layout.vel_bits),
                                               ("torque", min(layout.torque_bits, 15)))}
    d = enabled(layout)
    n = layout.n_joints

    @settings(max_examples=25, deadline=None)
    @given(st.lists(st.integers(-lim["pos"], lim["pos"]), min_size=n, max_size=n),
           st.lists(st.integers(-lim["vel"], lim["vel"]), min_size=n, max_size=n),
           st.lists(st.integers(-lim["torque"], lim["torque"]), min_size=n, max_size=n))
    def check(pos, vel, tq):
        d.set_axes_actuals(pos, vel, [0] * n)
        out = d.on_frame(10, layout.encode_sync(0))
        want = layout.encode_feedback(pos, vel)
        assert [(m.arbitration_id, bytes(m.data), m.is_fd) for m in out] == \
            [(m.arbitration_id, bytes(m.data), m.is_fd) for m in want]
        assert layout.decode_feedback(out) == (tuple(pos), tuple(vel))
        for m in layout.encode_command(tq):
            assert emcy_codes(layout, d.on_frame(11, m)) == []
        assert d.target_torques == tuple(tq)

    check()


def test_wrong_length_rpdo_is_ignored_with_emcy_8210():
    d = enabled(FD5)
    (good,) = FD5.encode_command([1, 2, 3, 4, 5])
    d.on_frame(1, good)
    short = good.__class__(arbitration_id=good.arbitration_id, data=bytes(good.data)[:8], is_fd=True,
                           is_extended_id=False)
    assert emcy_codes(FD5, d.on_frame(2, short)) == [0x8210]
    assert d.target_torques == (1, 2, 3, 4, 5) and d.axis_states == (OPERATION_ENABLED,) * 5


def test_remap_over_sdo_and_the_encoding_follows():
    """Swap axis 1 and 2 in RPDO1 over SDO (pre-operational): the torques land on the swapped axes."""
    d = booted(FD3_16)
    write_u(d, 1, 0x1400, 1, 0x8000_0201, 4)
    write_u(d, 1, 0x1600, 0, 0, 1)
    write_u(d, 1, 0x1600, 1, 0x6871_0010, 4)
    write_u(d, 1, 0x1600, 2, 0x6071_0010, 4)
    write_u(d, 1, 0x1600, 0, 2, 1)  # axis 3 no longer mapped
    write_u(d, 1, 0x1400, 1, 0x201, 4)
    nmt(d, 2)
    for a in range(3):
        write_u(d, 3, 0x6060 + 0x800 * a, 0, 10, 1)
        for cw in CW:
            write_u(d, 3, 0x6040 + 0x800 * a, 0, cw, 2)
    msg = FD3_16.encode_command([7, 9, 0])[0]
    msg.data = bytearray(bytes(msg.data)[:4])
    msg.dlc = 4
    d.on_frame(4, msg)
    assert d.target_torques == (9, 7, 0)


def test_classic_pdo_mapping_is_limited_to_8_bytes_an_fd_one_is_not():
    d = booted(PACKED)
    write_u(d, 1, 0x1800, 1, 0x8000_0181, 4)
    write_u(d, 1, 0x1A00, 0, 0, 1)
    for s, e in enumerate([0x6064_0014, 0x6864_0014, 0x7064_0014, 0x606C_0014], 1):  # 4 x 20 bits = 80 > 64
        write_u(d, 1, 0x1A00, s, e, 4)
    with pytest.raises(Aborted) as e:
        write_u(d, 1, 0x1A00, 0, 4, 1)
    assert e.value.code == 0x06040042
    write_u(d, 1, 0x1A00, 0, 3, 1)  # 60 bits: fits
    with pytest.raises(Aborted) as e:
        write_u(d, 1, 0x1A00, 4, 0x6041_0010, 4)  # entries change only while the count is 0
    assert e.value.code == 0x08000022
    write_u(d, 1, 0x1A00, 0, 0, 1)
    with pytest.raises(Aborted) as e:
        write_u(d, 1, 0x1A00, 4, 0x6041_0011, 4)  # more bits than the object has
    assert e.value.code == 0x06040041
    d = booted(FD3)  # CAN FD: 8 x 32 bits = 32 bytes in one TPDO
    write_u(d, 1, 0x1800, 1, 0x8000_0181, 4)
    write_u(d, 1, 0x1A00, 0, 0, 1)
    entries = [0x6064_0020, 0x606C_0020, 0x6864_0020, 0x686C_0020, 0x7064_0020, 0x706C_0020, 0x6077_0010,
               0x6041_0010]
    for s, e in enumerate(entries, 1):
        write_u(d, 1, 0x1A00, s, e, 4)
    write_u(d, 1, 0x1A00, 0, len(entries), 1)
    write_u(d, 1, 0x1800, 1, 0x181, 4)
    nmt(d, 2)
    d.set_axes_actuals([1, 2, 3], [-1, -2, -3], [7, 0, 0])
    (tpdo,) = [m for m in d.on_frame(3, FD3.encode_sync(0)) if m.arbitration_id == 0x181]
    assert tpdo.is_fd and len(tpdo.data) == 32  # 28 bytes, padded to the FD length 32
    data = bytes(tpdo.data)
    vals = [int.from_bytes(data[4 * k:4 * k + 4], "little", signed=True) for k in range(6)]
    assert vals == [1, -1, 2, -2, 3, -3] and data[24:26] == (7).to_bytes(2, "little") and data[28:] == bytes(4)


# --- fault reactions: every axis ---------------------------------------------------------------------


def test_rpdo_timeout_emcy_8250_stops_every_axis():
    d = enabled(FD3_16, values={(0x1400, 5): 10})
    d.on_frame(2 * MS, FD3_16.encode_command([100, -200, 300])[0])
    assert d.target_torques == (100, -200, 300)
    assert emcy_codes(FD3_16, d.on_time(12 * MS)) == []
    out = d.on_time(12 * MS + 1)
    assert emcy_codes(FD3_16, out) == [0x8250]  # one EMCY of the node
    assert d.axis_states == (FAULT,) * 3 and d.target_torques == (0, 0, 0)
    for a in range(3):
        assert read_u(d, 13 * MS, 0x603F + 0x800 * a) == 0x8250
        assert sw_state(read_u(d, 13 * MS, 0x6041 + 0x800 * a)) == FAULT
    # fault reset axis by axis: the error register clears with the last one (EMCY 0x0000 then)
    write_u(d, 14 * MS, 0x6040, 0, 0x80, 2)
    assert read_u(d, 14 * MS, 0x1001) & 0x11 and d.axis_states[0] == SWITCH_ON_DISABLED
    write_u(d, 14 * MS, 0x6840, 0, 0x80, 2)
    out = d.on_frame(14 * MS, __import__("can").Message(arbitration_id=0x601, is_extended_id=False,
                                                        data=bytes([0x2B, 0x40, 0x70, 0, 0x80, 0, 0, 0])))
    assert 0x0000 in emcy_codes(FD3_16, out) and read_u(d, 15 * MS, 0x1001) == 0


def test_braking_fault_reaction_per_axis_ends_with_each_axis_velocity():
    d = enabled(FD3_16, values={0x2001: 50, (0x1400, 5): 10})
    d.on_frame(2 * MS, FD3_16.encode_command([100, -200, 300])[0])
    d.set_axes_actuals([0, 0, 0], [10, -10, 0], [0, 0, 0])
    d.on_time(13 * MS)
    assert d.axis_states == (FAULT_REACTION_ACTIVE, FAULT_REACTION_ACTIVE, FAULT)
    assert d.target_torques == (-50, 50, 0)
    d.set_axes_actuals([0, 0, 0], [0, -3, 0], [0, 0, 0])
    assert d.axis_states == (FAULT, FAULT_REACTION_ACTIVE, FAULT) and d.target_torques == (0, 50, 0)


def test_quick_stop_of_one_axis_with_braking_torque():
    d = enabled(FD3_16, values={0x2001: 40})
    d.on_frame(1, FD3_16.encode_command([10, 20, 30])[0])
    d.set_axes_actuals([0, 0, 0], [5, 5, 5], [0, 0, 0])
    write_u(d, 2, 0x7040, 0, 0x02, 2)
    assert d.axis_states == (OPERATION_ENABLED, OPERATION_ENABLED, QUICK_STOP_ACTIVE)
    assert d.target_torques == (10, 20, -40)


def test_killed_master_sync_watchdog_zero_torque_within_two_sync_periods():
    period = MS // 2
    d = enabled(FD3, values={0x1006: period // 1000, 0x2002: 1})
    zero_at, last_sync = zero_torque_after_last_sync(d, FD3, [300, -300, 5], period,
                                                     lambda d: d.target_torques == (0, 0, 0))
    assert zero_at == last_sync + period + period // 4


# --- the firmware master's bring-up --------------------------------------------------------------------


@pytest.mark.parametrize("layout", [FD3, PACKED], ids=repr)
def test_master_bring_up_enables_every_axis_with_the_layouts_mapping(layout):
    d = Drive(1, layout=layout)
    d.power_on(0)
    before = {(rx, k): d.pdo_mapping(rx, k) for rx in (True, False) for k in (1, 2, 3, 4)}
    n = layout.n_joints
    reqs = master.mapping_requests(layout, 1) + master.configure_requests(
        layout, 1, sync_period_us=500, sync_watchdog_periods=3, rpdo_timeout_ms=2, axes=n,
        rpdos=len(layout.command_frames))
    sent = [*reqs]
    for req in reqs:
        (resp,) = [m for m in d.on_frame(1, req) if m.arbitration_id == 0x581]
        master.check_sdo_response(resp, req)
    d.on_frame(2, layout.encode_nmt(0x01))
    for req in master.enable_requests(layout, 1, n):
        (resp,) = [m for m in d.on_frame(3, req) if m.arbitration_id == 0x581]
        master.check_sdo_response(resp, req)
        sent.append(req)
    assert d.axis_states == (OPERATION_ENABLED,) * n
    assert all(not m.is_fd and len(m.data) == 8 for m in sent)  # SDO on classic frames, FD layout or not
    after = {(rx, k): d.pdo_mapping(rx, k) for rx in (True, False) for k in (1, 2, 3, 4)}
    assert after == before  # the mapping it wrote is the EDS's default: both are the layout
    assert d.value(0x1400, 5) == 2 and all(d.value(0x6061 + 0x800 * a) == 10 for a in range(n))


def test_drive_set_of_a_multi_axis_layout_is_one_node():
    vals = [{0x6076: 1000 + j, (0x608F, 1): 4096, 0x1017: 50 + j} for j in range(3)]
    ds = DriveSet(FD3, vals)
    (d,) = ds.drives
    assert d.node == 1 and [d.value(0x6076 + 0x800 * j) for j in range(3)] == [1000, 1001, 1002]
    assert d.value(0x1017) == 50  # node-wide objects from joint 1
    out = ds.power_on(0)
    assert [m.arbitration_id for m in out] == [0x701]
    assert ds.target_torque_counts == (0, 0, 0) and ds.torque_enabled == (False,) * 3


# --- lockstep: a killed firmware on ch6_case_ii (fd), exact ----------------------------------------------


def test_ch6_case_ii_killed_firmware_every_axis_torque_zero_within_two_sync_periods(tmp_path, bus_dir):
    from hil.runtime import launcher

    cfg = config.load("hil/examples/ch6_case_ii.yaml").with_overrides({
        "duration_s": 0.06, "bus.channel": "mafd1", "faults.watchdogs.sync_watchdog_periods": 1,
        "faults.inject": [{"kind": "kill", "node": "firmware", "at_s": 0.03}]})
    assert cfg.bus.layout == "fd"
    s = launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    T = cfg.lower_period_ns
    assert s["run"]["ticks_executed"] == 60  # SYNCs at 0 .. 29.5 ms
    last_sync = 59 * T
    ts = np.load(tmp_path / "out" / "timeseries.npz")
    t, u = ts["t_ns"], ts["u_applied"]
    nonzero = np.nonzero(np.any(u != 0.0, axis=1))[0]
    assert nonzero.size and nonzero[-1] + 1 < t.size and np.all(u[nonzero[-1] + 1:] == 0.0)
    t_zero = int(t[nonzero[-1]])
    # SYNC watchdog 0x1006 x 0x2002 = 1 period, read at the first TIME frame after it (T/4 apart)
    assert t_zero == last_sync + T + T // 4 and t_zero - last_sync < 2 * T
    frames = s["bus"]["frames_per_id"]
    assert frames["0x081"] == 1 and frames["0x601"] == frames["0x581"] > 0  # the EMCY; the SDO bring-up


def test_ch6_case_ii_multi_axis_emcy_stops_the_firmware_with_one_line(tmp_path, bus_dir):
    """SYNC loss on the fd layout: the multi-axis drive's SYNC watchdog (EMCY 0x8100 of node 1) stops the
    firmware (one line naming the drive), and every axis's torque is zero from the drive's reaction on."""
    import json

    from hil.runtime import launcher

    cfg = config.load("hil/examples/ch6_case_ii.yaml").with_overrides({
        "duration_s": 0.06, "bus.channel": "mafd2", "faults.watchdogs.sync_watchdog_periods": 2,
        "faults.inject": [{"kind": "sync_loss", "at_s": 0.02, "for_s": 0.005}]})
    with pytest.raises(launcher.ChildFailed) as e:
        launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    msg = str(e.value)
    assert "\n" not in msg and "drive 1: EMCY 0x8100 (SYNC watchdog)" in msg and "NMT stop" in msg
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert "drive 1: EMCY 0x8100" in summary["run"]["failure"]
    T = cfg.lower_period_ns
    ts = np.load(tmp_path / "out" / "timeseries.npz")
    t, u = ts["t_ns"], ts["u_applied"]
    nonzero = np.nonzero(np.any(u != 0.0, axis=1))[0]
    assert nonzero.size and np.all(u[nonzero[-1] + 1:] == 0.0)
    # the last SYNC before the loss at 19.5 ms; the watchdog (2 periods) read on the T/4 TIME grid
    assert int(t[nonzero[-1]]) == 39 * T + 2 * T + T // 4
