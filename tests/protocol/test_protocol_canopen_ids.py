"""NMT, heartbeat, EMCY, SDO frames: owned by the layout, in the DBC, decoded by `layout.decode`."""

from __future__ import annotations

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.protocol import (
    COB_HEARTBEAT_BASE,
    COB_NMT,
    COB_SDO_RX_BASE,
    COB_SDO_TX_BASE,
    EMCY,
    HEARTBEAT,
    NMT,
    NMT_BOOT_UP,
    NMT_COMMAND_NAMES,
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    NMT_STOPPED,
    SDO,
    CodecError,
    Layout,
)
from hil.protocol.dbc import load_database

LAYOUTS = [Layout.build(3, "cia402"), Layout.build(5, "packed", pos_bits=13, vel_bits=7, torque_bits=3),
           Layout.build(9, "fd", pos_bits=64, vel_bits=32, torque_bits=32)]


def test_cia301_values_of_the_constants():
    # CiA 301 7.2.8.3: NMT command specifiers and the heartbeat's NMT states
    assert (NMT_START, NMT_STOP, NMT_ENTER_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION) == (
        0x01, 0x02, 0x80, 0x81, 0x82)
    assert (NMT_BOOT_UP, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL) == (0x00, 0x04, 0x05, 0x7F)
    assert (COB_NMT, COB_HEARTBEAT_BASE, COB_SDO_TX_BASE, COB_SDO_RX_BASE) == (0x000, 0x700, 0x580, 0x600)


def test_golden_bytes_of_nmt_and_heartbeat():
    lo = Layout.build(3)
    m = lo.encode_nmt(NMT_START)
    assert (m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id) == (0x000, b"\x01\x00", 2, False)
    m = lo.encode_nmt(NMT_STOP, 2)
    assert (m.arbitration_id, bytes(m.data)) == (0x000, b"\x02\x02")
    m = lo.encode_nmt(NMT_RESET_COMMUNICATION, 127)
    assert bytes(m.data) == b"\x82\x7f"
    m = lo.encode_heartbeat(3, NMT_PRE_OPERATIONAL)
    assert (m.arbitration_id, bytes(m.data)) == (0x703, b"\x7f")
    m = lo.encode_heartbeat(1, NMT_BOOT_UP)
    assert (m.arbitration_id, bytes(m.data)) == (0x701, b"\x00")


def test_nmt_encoder_rejects_bad_input_with_one_line():
    lo = Layout.build(3)
    for cmd in (0x03, 0x100, -1, None):
        with pytest.raises(CodecError, match=r"^frame NMT \(0x000\): command"):
            lo.encode_nmt(cmd)
    for node in (128, -1, True, 1.0):
        with pytest.raises(CodecError, match=r"^frame NMT \(0x000\): node"):
            lo.encode_nmt(NMT_START, node)


@pytest.mark.parametrize("lo", LAYOUTS, ids=lambda lo: lo.name)
def test_every_node_has_heartbeat_emcy_and_both_sdo_channels(lo):
    kinds = {(f.kind, f.cob_id) for f in lo.frames}
    assert (NMT, 0x000) in kinds
    for n in lo.nodes:
        assert {(HEARTBEAT, 0x700 + n), (EMCY, 0x080 + n), (SDO, 0x580 + n), (SDO, 0x600 + n)} <= kinds
    assert lo.by_id[0x600 + lo.nodes[0]].sender == "FIRMWARE"
    assert lo.by_id[0x580 + lo.nodes[0]].sender == f"DRIVE_{lo.nodes[0]}"


def test_decode_of_a_real_sdo_upload_exchange():
    # the bytes python-canopen sends for `node.sdo[0x1018][1].raw` and a server's expedited answer (4 bytes)
    lo = Layout.build(2)
    req = can.Message(arbitration_id=0x602, data=bytes([0x40, 0x18, 0x10, 0x01, 0, 0, 0, 0]), is_extended_id=False)
    rec = lo.decode(req)
    assert (rec.kind, rec.node, rec.name) == (SDO, 2, "SDORX_2")
    assert rec.values == {"cs": 0x40, "index": 0x1018, "subindex": 1, "data": 0}
    resp = can.Message(arbitration_id=0x582, data=bytes([0x43, 0x18, 0x10, 0x01, 0x78, 0x56, 0x34, 0x12]),
                       is_extended_id=False)
    assert lo.decode(resp).values == {"cs": 0x43, "index": 0x1018, "subindex": 1, "data": 0x12345678}
    nmt = lo.decode(lo.encode_nmt(NMT_ENTER_PRE_OPERATIONAL, 1))
    assert (nmt.kind, nmt.node, nmt.values) == (NMT, 0, {"command": 0x80, "node": 1})


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(range(len(LAYOUTS))), st.data())
def test_cantools_agrees_on_nmt_and_sdo(i, data):
    lo = LAYOUTS[i]
    db = _db(i)
    node = data.draw(st.sampled_from(lo.nodes))
    cmd = data.draw(st.sampled_from(sorted(NMT_COMMAND_NAMES)))
    payload = data.draw(st.binary(min_size=8, max_size=8))
    msgs = [lo.encode_nmt(cmd, data.draw(st.integers(0, 127))),
            can.Message(arbitration_id=0x600 + node, data=payload, is_extended_id=False),
            can.Message(arbitration_id=0x580 + node, data=payload, is_extended_id=False)]
    for msg in msgs:
        ours = lo.decode(msg).values
        theirs = db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
        assert theirs == ours
        assert db.encode_message(msg.arbitration_id, ours, padding=False) == bytes(msg.data)
    # SDO fields are the little-endian split of the 8 bytes
    v = lo.decode(msgs[1]).values
    assert v["cs"] == payload[0] and v["index"] == int.from_bytes(payload[1:3], "little")
    assert v["subindex"] == payload[3] and v["data"] == int.from_bytes(payload[4:], "little")


_DBS: dict[int, object] = {}


def _db(i):
    if i not in _DBS:
        _DBS[i] = load_database(LAYOUTS[i])
    return _DBS[i]


def test_nmt_command_names_in_dbc():
    sig = _db(0).get_message_by_name("NMT").get_signal_by_name("command")
    assert sig.choices[0x01] == "Start remote node" and sig.choices[0x82] == "Reset communication"
    assert sorted(_db(0).get_message_by_name("NMT").receivers) == ["DRIVE_1", "DRIVE_2", "DRIVE_3"]
    assert _db(0).get_message_by_name("SDORX_2").receivers == {"DRIVE_2"}


def test_golden_bytes_of_the_master_heartbeat():
    from hil.protocol import MASTER_NODE_ID, encode_master_heartbeat

    m = encode_master_heartbeat(NMT_OPERATIONAL)
    assert MASTER_NODE_ID == 127  # CiA 301 node ids are 1..127; the drives are 1..n
    assert (m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id) == (0x77F, b"\x05", 1, False)
    assert bytes(encode_master_heartbeat(NMT_PRE_OPERATIONAL).data) == b"\x7f"
    for state in (0x01, 0x100, None):
        with pytest.raises(CodecError, match=r"^master heartbeat \(0x77F\): state"):
            encode_master_heartbeat(state)
