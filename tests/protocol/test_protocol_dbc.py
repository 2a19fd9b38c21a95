"""The shipped DBC is the generated one, and cantools (an independent decoder) agrees with our codec."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.cli.dbc import main
from hil.protocol import Layout
from hil.protocol.dbc import DBC_PATH, DEFAULT_LAYOUT, dbc_text, default_layout, load_database

LAYOUTS = {
    "cia402": Layout.build(3, "cia402"),
    "cia402-wide": Layout.build(2, "cia402", pos_bits=64, vel_bits=64, torque_bits=32),
    "packed": Layout.build(3, "packed", pos_bits=25, vel_bits=27, torque_bits=11),
    "packed-odd": Layout.build(5, "packed", pos_bits=13, vel_bits=7, torque_bits=3),
    "fd": Layout.build(3, "fd"),
    "fd-wide": Layout.build(9, "fd", pos_bits=64, vel_bits=32, torque_bits=32),
}
DBS = {k: load_database(v) for k, v in LAYOUTS.items()}


def test_shipped_dbc_is_the_generated_one():
    assert DBC_PATH.read_text() == dbc_text(default_layout()), (
        "hil/protocol/hil.dbc is stale: regenerate with `.venv/bin/hil dbc --write`")
    assert default_layout().config() == DEFAULT_LAYOUT


def test_shipped_dbc_loads_in_cantools():
    import cantools

    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    names = {m.name for m in db.messages}
    assert {"SYNC", "TIME", "TPDO1_1", "TPDO1_3", "RPDO1_2", "HB_1", "EMCY_3"} <= names


@pytest.mark.parametrize("key", sorted(LAYOUTS))
def test_dbc_describes_the_same_frames(key):
    lo, db = LAYOUTS[key], DBS[key]
    assert sorted(m.frame_id for m in db.messages) == sorted(lo.by_id)
    for spec in lo.frames:
        m = db.get_message_by_frame_id(spec.cob_id)
        assert (m.name, m.length, m.is_fd, m.is_extended_frame) == (spec.name, spec.length, spec.fd, False)
        assert m.senders == [spec.sender]
        got = {s.name: (s.start, s.length, s.is_signed, s.byte_order, s.scale, s.offset) for s in m.signals}
        want = {f.name: (f.start, f.bits, f.signed, "little_endian", 1, 0) for f in spec.fields}
        assert got == want
    if any(s.fd for s in lo.frames):
        assert db.dbc.attributes["BusType"].value == "CAN FD"


def _values(lo, draw):
    def r(bits):
        return draw(st.integers(-(1 << (bits - 1)), (1 << (bits - 1)) - 1))

    n = lo.n_joints
    return ([r(lo.pos_bits) for _ in range(n)], [r(lo.vel_bits) for _ in range(n)], [r(lo.torque_bits) for _ in range(n)])


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(LAYOUTS)), st.data())
def test_cantools_decodes_our_frames_to_the_same_values(key, data):
    lo, db = LAYOUTS[key], DBS[key]
    pos, vel, tq = _values(lo, data.draw)
    node = data.draw(st.sampled_from(lo.nodes))
    u8, u16 = st.integers(0, 255), st.integers(0, 0xFFFF)
    msgs = [*lo.encode_feedback(pos, vel), *lo.encode_command(tq), lo.encode_sync(data.draw(u8)),
            lo.encode_time(data.draw(st.integers(0, (1 << 64) - 1))), lo.encode_heartbeat(node, data.draw(u8)),
            lo.encode_emcy(node, data.draw(u16), data.draw(u8), data.draw(st.integers(0, (1 << 40) - 1)))]
    for msg in msgs:
        ours = lo.decode(msg).values
        theirs = db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
        assert theirs == ours
        # and the other way round: cantools' encoding of our values is byte-identical to ours
        assert db.encode_message(msg.arbitration_id, ours, padding=False) == bytes(msg.data)


def test_heartbeat_state_names_in_dbc():
    db = DBS["cia402"]
    sig = db.get_message_by_name("HB_2").get_signal_by_name("nmt_state")
    assert sig.choices[5] == "Operational" and sig.choices[0x7F] == "Pre-operational"


def test_dbc_cli_writes_other_layouts(tmp_path, capsys):
    out = tmp_path / "fd.dbc"
    assert main(["--layout", "fd", "--joints", "2", "-o", str(out)]) == 0
    assert out.read_text() == dbc_text(Layout.build(2, "fd"))
    capsys.readouterr()
    assert main(["--layout", "cia402", "--pos-bits", "24"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hil: error: --layout cia402: protocol.pos_bits: 24 is not allowed") and err.count("\n") == 1
