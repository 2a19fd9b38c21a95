"""The emulated drive in virtual time: EDS vs layout, NMT, SDO server, CiA 402 state machine, PDOs, watchdogs."""

from __future__ import annotations

import canopen
import pytest
from canopen.objectdictionary import datatypes
from canopen.profiles.p402 import State402
from hypothesis import given, settings
from hypothesis import strategies as st
from sdo_client import (
    LAYOUT,
    Aborted,
    download,
    frame,
    nmt,
    read_u,
    upload,
    write_u,
    zero_torque_after_last_sync,
)

from hil.drive import (
    EDS_PATH,
    FAULT,
    FAULT_REACTION_ACTIVE,
    MODE_CST,
    OPERATION_ENABLED,
    QUICK_STOP_ACTIVE,
    READY_TO_SWITCH_ON,
    SWITCH_ON_DISABLED,
    SWITCHED_ON,
    Drive,
)
from hil.errors import ConfigError, HilError
from hil.protocol import (
    COMMAND,
    EMCY,
    FEEDBACK,
    HEARTBEAT,
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
)
from hil.protocol.dbc import load_database

MS = 1_000_000
OBJ = {"pos": 0x6064, "vel": 0x606C, "torque": 0x6071}


def booted(node: int = 2) -> Drive:
    d = Drive(node, layout=LAYOUT)
    d.power_on(0)
    return d


def enabled(node: int = 2) -> Drive:
    d = booted(node)
    nmt(d, 1)
    for cw in (0x06, 0x07, 0x0F):
        write_u(d, 1, 0x6040, 0, cw, 2)
    assert d.state == OPERATION_ENABLED
    return d


def kinds(msgs):
    return [LAYOUT.decode(m) for m in msgs]


def sw_state(statusword: int) -> str:
    """The 402 state a stock master (python-canopen) reads from the statusword."""
    return next(s for s, (mask, bits) in State402.SW_MASK.items() if statusword & mask == bits)


# --- EDS: the object dictionary and the protocol agree ---------------------------------------------


def test_eds_has_the_required_objects_with_their_types():
    od = canopen.objectdictionary.import_od(str(EDS_PATH), 1)
    want = {0x1000: datatypes.UNSIGNED32, 0x1017: datatypes.UNSIGNED16, 0x603F: datatypes.UNSIGNED16,
            0x6040: datatypes.UNSIGNED16, 0x6041: datatypes.UNSIGNED16, 0x6060: datatypes.INTEGER8,
            0x6061: datatypes.INTEGER8, 0x6064: datatypes.INTEGER32, 0x606C: datatypes.INTEGER32,
            0x6071: datatypes.INTEGER16, 0x6072: datatypes.UNSIGNED16, 0x6076: datatypes.UNSIGNED32,
            0x6077: datatypes.INTEGER16}
    for index, dtype in want.items():
        assert od[index].data_type == dtype, hex(index)
    assert od[0x1000].default == 0x00020192  # CiA 402 servo drive
    for index in (0x1016, 0x1018, 0x1400, 0x1600, 0x1800, 0x1A00, 0x608F):
        assert index in od
    assert od[0x6060].default == 10 and od[0x6502].default & 0x200  # CST, and it is advertised as supported
    assert not od[0x6041].writable and od[0x6040].writable and od[0x6071].pdo_mappable


@pytest.mark.parametrize("node", [1, 2, 3])
def test_default_pdo_mappings_are_the_cia402_layout(node):
    """TPDO1/RPDO1 of the EDS (read by canopen, not by hil.drive) = the layout's frames and the DBC."""
    od = canopen.objectdictionary.import_od(str(EDS_PATH), node)
    db = load_database(LAYOUT)
    for comm, mapping, kind in ((0x1800, 0x1A00, FEEDBACK), (0x1400, 0x1600, COMMAND)):
        (spec,) = [f for f in LAYOUT.frames if f.kind == kind and f.node == node]
        assert od[comm][1].default == spec.cob_id  # valid (bit 31 clear), 11-bit
        if kind == FEEDBACK:
            assert od[comm][2].default == 1  # synchronous, every SYNC
        entries = [od[mapping][s].default for s in range(1, od[mapping][0].default + 1)]
        mapped = [(e >> 16, (e >> 8) & 0xFF, e & 0xFF) for e in entries]
        assert mapped == [(OBJ[f.quantity], 0, f.bits) for f in spec.fields]
        starts = [sum(b for *_, b in mapped[:k]) for k in range(len(mapped))]
        assert starts == [f.start for f in spec.fields]
        for (index, _sub, bits), f in zip(mapped, spec.fields):
            var = od[index]
            assert len(var) == bits and var.pdo_mappable
            assert (var.data_type in datatypes.SIGNED_TYPES) == f.signed
        msg = db.get_message_by_frame_id(spec.cob_id)
        assert msg.length * 8 == sum(b for *_, b in mapped)
    # the other PDOs are disabled by default
    assert od[0x1401][1].default & 0x8000_0000 and od[0x1801][1].default & 0x8000_0000


def test_bad_construction_is_a_one_line_config_error():
    with pytest.raises(ConfigError, match=r"^drive: node id 0 "):
        Drive(0)
    with pytest.raises(ConfigError, match=r"^drive 1: object 0x6078:0 is not in the EDS"):
        Drive(1, values={0x6078: 1})
    with pytest.raises(ConfigError, match=r"^drive 1: value -1 does not fit object 0x6076:0"):
        Drive(1, values={0x6076: -1})
    from hil.protocol import Layout

    with pytest.raises(ConfigError, match=r"^drive 1: the emulated drives speak the cia402 layout"):
        Drive(1, layout=Layout.build(1, "cia402", pos_bits=64))
    # the packed / fd layouts are one multi-axis drive (tests/drive/test_multi_axis.py), within its limits
    with pytest.raises(ConfigError, match=r"^drive 1: a CiA 402 multi-axis drive has at most 8 axes"):
        Drive(1, layout=Layout.build(9, "fd"))
    with pytest.raises(ConfigError, match=r"^drive 1: the multi-axis drive maps .* fields of at most 32 bits"):
        Drive(1, layout=Layout.build(1, "packed", pos_bits=40, vel_bits=20, torque_bits=16))


def test_wide_torque_layout_maps_the_int32_target_torque():
    """torque_bits 32 (the documented wider integer): RPDO1 maps 0x2071 INT32; the value reaches the plant
    unlimited by 0x6072 (the actuator limits it)."""
    from hil.protocol import Layout

    lay = Layout.build(2, "cia402", torque_bits=32)
    d = Drive(2, layout=lay)
    assert d.pdo_mapping(rx=True) == (0x202, True, 255, [(0x2071, 0, 32)])
    d.power_on(0)
    d.on_frame(0, lay.encode_nmt(NMT_START, 2))
    for cw in (6, 7, 15):
        write_u(d, 2, 0x6040, 0, cw, 2)
    write_u(d, 2, 0x6060, 0, MODE_CST, 1)
    assert d.state == OPERATION_ENABLED
    big = 3 * 32767 + 5
    d.on_frame(1, lay.encode_command([0, big])[1])
    assert d.target_torque_counts == big
    d.on_frame(2, lay.encode_command([0, -big])[1])
    assert d.target_torque_counts == -big


# --- NMT -----------------------------------------------------------------------------------------


def test_boot_up_heartbeats_and_nmt_states():
    d = Drive(3, layout=LAYOUT, values={0x1017: 50})
    (boot,) = d.power_on(0)
    assert (boot.arbitration_id, bytes(boot.data)) == (0x703, b"\x00")
    assert d.on_time(50 * MS - 1) == []
    (hb,) = d.on_time(50 * MS)
    assert LAYOUT.decode(hb).values == {"nmt_state": 0x7F}
    assert d.on_frame(51 * MS, LAYOUT.encode_sync(0)) == []  # no PDOs in pre-operational
    nmt(d, 60 * MS)
    (hb,) = d.on_time(100 * MS)
    assert bytes(hb.data) == b"\x05"
    assert [m.arbitration_id for m in d.on_frame(101 * MS, LAYOUT.encode_sync(1))] == [0x183]
    nmt(d, 110 * MS, NMT_STOP)
    assert d.on_frame(111 * MS, LAYOUT.encode_sync(2)) == []
    assert d.on_frame(112 * MS, frame(0x603, [0x40, 0, 0x10, 0, 0, 0, 0, 0])) == []  # no SDO in stopped
    assert bytes(d.on_time(150 * MS)[0].data) == b"\x04"  # heartbeat goes on in stopped
    nmt(d, 160 * MS, NMT_ENTER_PRE_OPERATIONAL)
    assert read_u(d, 161 * MS, 0x1000) == 0x00020192
    # NMT to another node is not ours; to all nodes (0) is
    d.on_frame(170 * MS, LAYOUT.encode_nmt(0x01, 2))
    assert d.nmt_state == 0x7F
    d.on_frame(171 * MS, LAYOUT.encode_nmt(0x01, 0))
    assert d.nmt_state == 0x05


def test_reset_node_restores_defaults_and_stored_values():
    d = Drive(2, layout=LAYOUT, values={0x6072: 500})
    d.power_on(0)
    write_u(d, 1, 0x6072, 0, 700, 2)
    write_u(d, 1, 0x1017, 0, 20, 2)
    write_u(d, 1, 0x6040, 0, 0x06, 2)
    assert d.state == READY_TO_SWITCH_ON
    out = nmt(d, 2, NMT_RESET_COMMUNICATION)
    assert [(m.arbitration_id, bytes(m.data)) for m in out] == [(0x702, b"\x00")]
    assert read_u(d, 3, 0x1017) == 100 and read_u(d, 3, 0x6072) == 700 and d.state == READY_TO_SWITCH_ON
    out = nmt(d, 4, NMT_RESET_NODE)
    assert [(m.arbitration_id, bytes(m.data)) for m in out] == [(0x702, b"\x00")]
    assert read_u(d, 5, 0x6072) == 500 and d.state == SWITCH_ON_DISABLED and d.nmt_state == 0x7F


# --- SDO server ------------------------------------------------------------------------------------


def test_expedited_uploads_and_abort_codes():
    d = booted(3)
    assert read_u(d, 1, 0x1000) == 0x00020192
    assert read_u(d, 1, 0x1018, 0) == 4
    assert read_u(d, 1, 0x1018, 4) == 0x48490003  # serial number carries the node id
    assert read_u(d, 1, 0x6041) == d.statusword
    cases = [
        (lambda: upload(d, 1, 0x5000), 0x06020000),  # object does not exist
        (lambda: upload(d, 1, 0x1018, 9), 0x06090011),  # subindex does not exist
        (lambda: write_u(d, 1, 0x1000, 0, 1, 4), 0x06010002),  # read-only
        (lambda: write_u(d, 1, 0x6041, 0, 1, 2), 0x06010002),
        (lambda: write_u(d, 1, 0x1017, 0, 1, 4), 0x06070010),  # 4 bytes into UNSIGNED16
        (lambda: write_u(d, 1, 0x6060, 0, 1, 1), 0x06090030),  # profile position: not supported
        (lambda: write_u(d, 1, 0x1A00, 1, 0x60760020, 4), 0x08000022),  # mapping of an enabled PDO
        (lambda: download(d, 1, 0x1000, 0, b"\x01", segmented=False), 0x06010002),
    ]
    for call, code in cases:
        with pytest.raises(Aborted) as e:
            call()
        assert e.value.code == code
    resp = d.on_frame(1, frame(0x603, [0xC0, 0, 0x10, 0, 0, 0, 0, 0]))  # block upload: not supported
    assert bytes(resp[0].data)[0] == 0x80 and int.from_bytes(bytes(resp[0].data)[4:], "little") == 0x05040001


def test_segmented_upload_of_the_device_name_and_toggle_check():
    d = booted(1)
    assert upload(d, 1, 0x1008) == b"hil-emulator CiA 402 torque drive"
    with pytest.raises(Aborted) as e:
        upload(d, 1, 0x1008, bad_toggle=True)
    assert e.value.code == 0x05030000
    # after an abort the server is idle again: a segment request without a transfer is refused
    with pytest.raises(Aborted) as e:
        download(d, 1, 0x1008, 0, b"x" * 10, segmented=True)
    assert e.value.code == 0x06010002


def test_segmented_download_writes_the_value():
    d = booted(1)
    download(d, 1, 0x1006, 0, (1000).to_bytes(4, "little"), segmented=True)
    assert read_u(d, 2, 0x1006) == 1000
    with pytest.raises(Aborted) as e:  # 3 bytes into UNSIGNED32
        download(d, 3, 0x1006, 0, b"\x01\x02\x03", segmented=True)
    assert e.value.code == 0x06070010


# --- CiA 402 power state machine --------------------------------------------------------------------

_ENTERABLE = {  # how to reach each state from SWITCH ON DISABLED with the controlword
    SWITCH_ON_DISABLED: [], READY_TO_SWITCH_ON: [0x06], SWITCHED_ON: [0x06, 0x07],
    OPERATION_ENABLED: [0x06, 0x07, 0x0F], QUICK_STOP_ACTIVE: [0x06, 0x07, 0x0F, 0x02],
}


@pytest.mark.parametrize("transition", sorted(k for k, cw in State402.TRANSITIONTABLE.items()
                                              if k[0] not in ("START", "NOT READY TO SWITCH ON",
                                                              "FAULT REACTION ACTIVE")))
def test_every_transition_of_the_canopen_table(transition):
    """Each (from, to) of python-canopen's CiA 402 transition table, with its controlword, lands where it says."""
    src, dst = transition
    d = Drive(1, layout=LAYOUT, values={0x2001: 100})  # a braking quick stop, so QUICK STOP ACTIVE persists
    d.power_on(0)
    nmt(d, 1)
    d.set_actuals(0, 500, 0)
    if src == FAULT:
        write_u(d, 1, 0x1016, 1, (127 << 16) | 10, 4)
        d.on_frame(2, frame(0x77F, [0x05]))
        d.on_time(2 + 11 * MS)
        d.set_actuals(0, -1, 0)  # the braking reaction stopped the joint
    else:
        for cw in _ENTERABLE[src]:
            write_u(d, 1, 0x6040, 0, cw, 2)
    assert d.state == src and sw_state(d.statusword) == src
    write_u(d, 20 * MS, 0x6040, 0, State402.TRANSITIONTABLE[transition], 2)
    assert d.state == dst and sw_state(d.statusword) == dst


@settings(max_examples=150, deadline=None)
@given(st.lists(st.sampled_from([0x00, 0x02, 0x06, 0x07, 0x0F, 0x80, 0x8F, 0x0B, 0x03]), max_size=12),
       st.integers(-2000, 2000))
def test_torque_only_in_operation_enabled_and_statusword_always_decodes(cws, torque):
    d = booted(2)
    nmt(d, 1)
    d.on_frame(2, LAYOUT.encode_command([0, torque, 0])[1])
    for cw in cws:
        write_u(d, 3, 0x6040, 0, cw, 2)
        assert sw_state(d.statusword) == d.state
        assert d.statusword & 0x0200  # remote
        want = torque if d.state == OPERATION_ENABLED else 0
        assert d.target_torque_counts == want
        assert d.torque_enabled == (d.state == OPERATION_ENABLED)  # no braking torque configured


def test_max_torque_limits_and_mode_gates_the_torque():
    d = enabled(2)
    write_u(d, 2, 0x6072, 0, 300, 2)
    d.on_frame(3, LAYOUT.encode_command([0, 1000, 0])[1])
    assert d.target_torque_counts == 300
    d.on_frame(4, LAYOUT.encode_command([0, -1000, 0])[1])
    assert d.target_torque_counts == -300
    write_u(d, 5, 0x6060, 0, 0, 1)  # no mode
    assert d.target_torque_counts == 0 and read_u(d, 5, 0x6061) == 0


def test_quick_stop_with_braking_torque_then_switch_on_disabled():
    d = Drive(2, layout=LAYOUT, values={0x2001: 250})
    d.power_on(0)
    nmt(d, 1)
    for cw in (0x06, 0x07, 0x0F):
        write_u(d, 1, 0x6040, 0, cw, 2)
    d.on_frame(2, LAYOUT.encode_command([0, 900, 0])[1])
    d.set_actuals(10, 400, 900)
    write_u(d, 3, 0x6040, 0, 0x02, 2)
    assert d.state == QUICK_STOP_ACTIVE and d.target_torque_counts == -250 and d.torque_enabled
    d.set_actuals(20, 100, -250)
    assert d.state == QUICK_STOP_ACTIVE
    d.set_actuals(21, -3, -250)  # velocity changed sign: stopped
    assert d.state == SWITCH_ON_DISABLED and d.target_torque_counts == 0


# --- PDOs -----------------------------------------------------------------------------------------


def test_tpdo_on_sync_and_rpdo_torque():
    d = enabled(3)
    d.set_actuals(-123456, 789, 0)
    out = d.on_frame(10, LAYOUT.encode_sync(0))
    (rec,) = kinds(out)
    assert (rec.kind, rec.name, rec.values) == (FEEDBACK, "TPDO1_3", {"pos_3": -123456, "vel_3": 789})
    assert d.on_frame(11, LAYOUT.encode_command([5, 6, -7])[2]) == []
    assert d.target_torque_counts == -7
    assert d.on_frame(12, LAYOUT.encode_command([5, 6, 99])[1]) == []  # drive 2's RPDO: not ours
    assert d.target_torque_counts == -7


def test_wrong_length_rpdo_is_ignored_with_emcy_8210():
    d = enabled(1)
    d.on_frame(1, LAYOUT.encode_command([40, 0, 0])[0])
    out = d.on_frame(2, frame(0x201, [0x10]))
    (rec,) = kinds(out)
    assert (rec.kind, rec.node, rec.values["error_code"]) == (EMCY, 1, 0x8210)
    assert d.target_torque_counts == 40 and d.state == OPERATION_ENABLED
    (rec,) = kinds(d.on_frame(3, frame(0x201, [1, 2, 3])))
    assert rec.values["error_code"] == 0x8220 and d.target_torque_counts == 40


def test_synchronous_rpdo_takes_effect_at_the_next_sync():
    d = booted(1)
    write_u(d, 1, 0x1400, 2, 1, 1)
    nmt(d, 2)
    for cw in (0x06, 0x07, 0x0F):
        write_u(d, 2, 0x6040, 0, cw, 2)
    d.on_frame(3, LAYOUT.encode_command([77, 0, 0])[0])
    assert d.target_torque_counts == 0
    d.on_frame(4, LAYOUT.encode_sync(0))
    assert d.target_torque_counts == 77


def test_synchronous_rpdo_buffer_keeps_the_last_frame_before_the_sync():
    """CiA 301: a synchronous RPDO's data is buffered and taken over at the next SYNC; a newer frame
    overwrites the buffer (the late overrun policy's second command set in one period, or a spoof)."""
    d = booted(1)
    write_u(d, 1, 0x1400, 2, 1, 1)
    nmt(d, 2)
    for cw in (0x06, 0x07, 0x0F):
        write_u(d, 2, 0x6040, 0, cw, 2)
    for t, value in ((3, 77), (5, -12), (6, 40)):
        d.on_frame(t, LAYOUT.encode_command([value, 0, 0])[0])
        assert d.target_torque_counts == 0
    d.on_frame(7, LAYOUT.encode_sync(0))
    assert d.target_torque_counts == 40
    d.on_frame(8, LAYOUT.encode_sync(1))  # nothing new: the buffer was taken, the torque stays
    assert d.target_torque_counts == 40


def test_remap_tpdo_over_sdo_and_the_encoding_follows():
    d = booted(2)
    write_u(d, 1, 0x1800, 1, 0x8000_0182, 4)  # disable
    write_u(d, 1, 0x1A00, 0, 0, 1)
    for sub, entry in enumerate((0x60410010, 0x60770010, 0x60640020), 1):
        write_u(d, 1, 0x1A00, sub, entry, 4)
    # not mappable: not PDOMapping in the EDS, a communication object, a wrong length
    for entry in (0x60760020, 0x10000020, 0x60640010):
        with pytest.raises(Aborted) as e:
            write_u(d, 1, 0x1A00, 4, entry, 4)
        assert e.value.code == 0x06040041
    write_u(d, 1, 0x1A00, 0, 3, 1)
    write_u(d, 1, 0x1800, 2, 2, 1)  # every second SYNC
    write_u(d, 1, 0x1800, 1, 0x0000_0182, 4)  # enable
    assert d.pdo_mapping(False) == (0x182, True, 2, [(0x6041, 0, 16), (0x6077, 0, 16), (0x6064, 0, 32)])
    nmt(d, 2)
    d.set_actuals(-5, 9, -300)
    assert d.on_frame(3, LAYOUT.encode_sync(0)) == []
    (m,) = d.on_frame(4, LAYOUT.encode_sync(1))
    data = bytes(m.data)
    assert m.arbitration_id == 0x182 and len(data) == 8
    assert int.from_bytes(data[0:2], "little") == d.statusword
    assert int.from_bytes(data[2:4], "little", signed=True) == -300
    assert int.from_bytes(data[4:8], "little", signed=True) == -5
    with pytest.raises(Aborted) as e:  # no mapping changes in operational
        write_u(d, 5, 0x1800, 1, 0x8000_0182, 4)
    assert e.value.code == 0x08000022


def test_mapping_longer_than_8_bytes_is_refused():
    d = booted(2)
    write_u(d, 1, 0x1801, 1, 0x8000_0282, 4)
    for sub, entry in enumerate((0x60640020, 0x606C0020, 0x60410010), 1):
        write_u(d, 1, 0x1A01, sub, entry, 4)
    with pytest.raises(Aborted) as e:
        write_u(d, 1, 0x1A01, 0, 3, 1)
    assert e.value.code == 0x06040042
    with pytest.raises(Aborted) as e:  # an RPDO cannot carry a read-only object
        write_u(d, 1, 0x1601, 1, 0x60410010, 4)
    assert e.value.code == 0x06040041


# --- fault reactions ----------------------------------------------------------------------------------


def _fault_codes(msgs):
    return [r.values["error_code"] for r in kinds(msgs) if r.kind == EMCY]


def test_heartbeat_consumer_killed_master_gives_zero_torque_and_emcy_8130():
    d = enabled(2)
    write_u(d, 2, 0x1016, 1, (127 << 16) | 30, 4)  # master = node 127, 30 ms
    d.on_frame(3, LAYOUT.encode_command([0, 500, 0])[1])
    for k in range(5):
        d.on_frame(10 * MS * k, frame(0x77F, [0x05]))
    last = 40 * MS
    assert _fault_codes(d.on_time(last + 30 * MS)) == [] and d.target_torque_counts == 500
    out = d.on_time(last + 30 * MS + 1)
    assert _fault_codes(out) == [0x8130]
    assert d.state == FAULT and d.target_torque_counts == 0 and not d.torque_enabled
    assert sw_state(d.statusword) == FAULT and read_u(d, 1, 0x603F) == 0x8130 and read_u(d, 1, 0x1001) & 0x11 == 0x11
    assert _fault_codes(d.on_time(last + 100 * MS)) == []  # once
    # fault reset (bit 7 edge) clears it
    write_u(d, 2, 0x6040, 0, 0x80, 2)
    assert d.state == SWITCH_ON_DISABLED and read_u(d, 2, 0x603F) == 0


def test_fault_reset_sends_emcy_error_reset():
    d = enabled(1)
    write_u(d, 1, 0x1016, 1, (100 << 16) | 5, 4)
    d.on_frame(2, frame(0x764, [0x05]))
    d.on_time(2 + 5 * MS + 1)
    assert d.state == FAULT
    out = d.on_frame(3 * MS, frame(0x601, [0x2B, 0x40, 0x60, 0, 0x80, 0, 0, 0]))
    assert _fault_codes([m for m in out if m.arbitration_id == 0x081]) == [0x0000]


def test_sync_watchdog():
    d = enabled(1)
    write_u(d, 1, 0x1006, 0, 1000, 4)  # 1 ms cycle
    write_u(d, 1, 0x2002, 0, 2, 1)  # fault after 2 periods without SYNC
    assert _fault_codes(d.on_time(50 * MS)) == []  # not armed before the first SYNC
    for k in range(3):
        d.on_frame(60 * MS + k * MS, LAYOUT.encode_sync(k))
    last = 62 * MS
    assert _fault_codes(d.on_time(last + 2 * MS)) == [] and d.state == OPERATION_ENABLED
    assert _fault_codes(d.on_time(last + 2 * MS + 1)) == [0x8100]
    assert d.state == FAULT and d.target_torque_counts == 0


def test_late_sync_is_detected_before_it_is_processed():
    d = enabled(1)
    write_u(d, 1, 0x1006, 0, 1000, 4)
    write_u(d, 1, 0x2002, 0, 1, 1)
    d.on_frame(10 * MS, LAYOUT.encode_sync(0))
    out = d.on_frame(12 * MS, LAYOUT.encode_sync(1))
    assert _fault_codes(out) == [0x8100] and d.state == FAULT


def test_rpdo_timeout_with_braking_fault_reaction():
    d = Drive(3, layout=LAYOUT, values={0x2001: 200, (0x1400, 5): 10})
    d.power_on(0)
    nmt(d, 1)
    for cw in (0x06, 0x07, 0x0F):
        write_u(d, 1, 0x6040, 0, cw, 2)
    d.on_frame(2 * MS, LAYOUT.encode_command([0, 0, 800])[2])
    d.set_actuals(0, -700, 800)
    assert _fault_codes(d.on_time(12 * MS)) == []
    assert _fault_codes(d.on_time(12 * MS + 1)) == [0x8250]
    assert d.state == FAULT_REACTION_ACTIVE and d.target_torque_counts == 200 and d.torque_enabled
    assert sw_state(d.statusword) == FAULT_REACTION_ACTIVE
    d.set_actuals(-5, 0, 200)
    assert d.state == FAULT and d.target_torque_counts == 0


@pytest.mark.parametrize("period_ms", [7, 100])
def test_heartbeat_production_keeps_its_period(period_ms):
    d = Drive(1, layout=LAYOUT, values={0x1017: period_ms})
    d.power_on(0)
    stamps = []
    for t in range(0, 1000 * MS + 1, MS // 4):  # polled every 0.25 ms for 1 s
        stamps += [t for m in d.on_time(t) if LAYOUT.decode(m).kind == HEARTBEAT]
    assert stamps == [k * period_ms * MS for k in range(1, 1000 // period_ms + 1)]
    write_u(d, 1000 * MS, 0x1017, 0, 0, 2)  # 0: producer off
    assert d.on_time(2000 * MS) == []


def test_more_bad_input_is_one_line(tmp_path):
    with pytest.raises(ConfigError, match=r"^drive 1: object key '0x1017' is not an index"):
        Drive(1, values={"0x1017": 5})
    with pytest.raises(ConfigError, match=r"^drive 1: cannot read the EDS "):
        Drive(1, eds=tmp_path / "missing.eds")
    eds = tmp_path / "other.eds"
    eds.write_text(EDS_PATH.read_text().replace("DefaultValue=0x606C0020", "DefaultValue=0x60770010"))
    with pytest.raises(ConfigError, match=r"^drive 1: the EDS's default PDO mapping .* does not match the layout's "
                                          r"TPDO1_1"):
        Drive(1, eds=eds)
    d = booted(1)
    with pytest.raises(HilError, match=r"^drive 1: position 2147483648 or velocity 0 counts outside INT32"):
        d.set_actuals(1 << 31, 0, 0)


def test_killed_firmware_zero_torque_within_two_sync_periods():
    """Issue 11's goal in virtual time: SYNC watchdog of 1 period, drive polled every T/4 -> torque 0 before 2 T."""
    period = MS
    d = Drive(1, layout=LAYOUT, values={0x1006: period // 1000, 0x2002: 1})
    d.power_on(0)
    nmt(d, 1)
    for cw in (0x06, 0x07, 0x0F):
        write_u(d, 1, 0x6040, 0, cw, 2)
    zero_at, last_sync = zero_torque_after_last_sync(d, LAYOUT, [300, 0, 0], period, lambda d: d.target_torque_counts == 0)
    assert zero_at == last_sync + period + period // 4 and zero_at - last_sync < 2 * period


def test_leaving_operational_disables_the_power_stage_and_pdos():
    d = enabled(2)
    d.on_frame(2, LAYOUT.encode_command([0, 100, 0])[1])
    assert d.target_torque_counts == 100
    nmt(d, 3, NMT_ENTER_PRE_OPERATIONAL)
    assert d.state == SWITCH_ON_DISABLED and d.target_torque_counts == 0
    d.on_frame(4, LAYOUT.encode_command([0, 55, 0])[1])  # RPDOs are not processed in pre-operational
    assert d.value(0x6071) == 100
    assert d.on_frame(5, LAYOUT.encode_sync(0)) == []
