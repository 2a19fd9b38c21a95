"""The simulated trace's frames made a frame slot at a time (no can.Message per frame) against the
frame-by-frame path (LockstepFrames.tick -> can.Message -> FrameRecorder): the same bytes everywhere."""

from __future__ import annotations

import base64

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from hil.protocol import CodecError, Layout

WIDTHS = [(16, 16, 16), (32, 32, 16), (20, 18, 12), (24, 24, 24), (32, 32, 32), (64, 64, 16), (64, 32, 32)]


@settings(max_examples=150, deadline=None)
@given(layout=st.sampled_from(["cia402", "packed", "fd"]), widths=st.sampled_from(WIDTHS),
       n=st.integers(2, 6), data=st.data())  # fmt: skip
def test_pack_many_is_pack_row_by_row_for_every_layout_and_width(layout, widths, n, data):
    """Struct-packed, bit-packed (classic) and bit-packed FD frames: pack_many's bytes are pack's."""
    pos_bits, vel_bits, torque_bits = widths
    try:
        lo = Layout.build(n, layout, pos_bits=pos_bits, vel_bits=vel_bits, torque_bits=torque_bits)
    except CodecError:  # a width the layout does not allow (cia402: the CiA 402 sizes)
        assume(False)
    for spec in lo.frames:
        rows = data.draw(st.lists(st.tuples(*(st.integers(f.minimum, f.maximum) for f in spec.fields)),
                                  min_size=0, max_size=8))  # fmt: skip
        raw = np.array(rows, dtype=np.int64).reshape(len(rows), len(spec.fields)) if all(
            f.maximum < 2**63 for f in spec.fields) else None  # fmt: skip
        if raw is None:  # an unsigned 64-bit field (TIME): values up to 2**63 - 1 as int64
            rows = [tuple(min(v, 2**63 - 1) for v in r) for r in rows]
            raw = np.array(rows, dtype=np.int64).reshape(len(rows), len(spec.fields))
        assert spec.packer.pack_many(raw) == b"".join(spec.packer.pack(r) for r in rows), spec.name


@pytest.mark.parametrize("layout", ["cia402", "packed", "fd"])
def test_pack_many_refuses_a_value_out_of_range_with_packs_error(layout):
    lo = Layout.build(3, layout, **({"pos_bits": 20, "vel_bits": 18, "torque_bits": 12} if layout == "packed" else {}))
    spec = lo.feedback_frames[0]
    f = spec.fields[-1]
    raw = np.zeros((4, len(spec.fields)), dtype=np.int64)
    raw[2, -1] = f.maximum + 1
    with pytest.raises(CodecError) as many:
        spec.packer.pack_many(raw)
    with pytest.raises(CodecError) as one:
        spec.packer.pack(raw[2].tolist())
    assert str(many.value) == str(one.value) and f.name in str(many.value)
    with pytest.raises(CodecError, match="integer array"):
        spec.packer.pack_many(raw.astype(float))


@pytest.mark.parametrize("width", range(65))
def test_b64_rows_is_base64_of_each_row(width):
    from hil.recording.frames import b64_rows

    rng = np.random.default_rng(width)
    data = rng.integers(0, 256, size=7 * width, dtype=np.uint8).tobytes()
    assert b64_rows(data, width, 7) == [base64.b64encode(data[i : i + width]) for i in range(0, 7 * width, width)] \
        if width else b64_rows(data, 0, 7) == [b""] * 7  # fmt: skip


def _reference(cfg, ts, layout, scaling):
    """The frame-by-frame messages: frame_events (LockstepFrames.tick) + FrameRecorder.encoded_many."""
    from hil.recording import from_run
    from hil.recording.frames import FrameRecorder

    fe = list(from_run.frame_events(cfg, ts, layout))
    rec = FrameRecorder(None, layout, scaling, from_run.FRAME_ID)
    out = ([], [], [], [])
    for (t, o, _), pair in zip(fe, rec.encoded_many([(m, t) for t, _, m in fe]), strict=True):
        for topic, data in pair:
            for col, v in zip(out, (t, o, topic, data), strict=True):
                col.append(v)
    return out, (rec.frames, rec.undecoded)


def _short_run(example: str, overrides: dict):
    from hil import config
    from hil.results import timeseries
    from hil.simulate import logs_of, run_virtual

    cfg = config.load(config.resolve_path(example)).with_overrides({"duration_s": 0.05, **overrides})
    plant, fw, _design = run_virtual(cfg)
    P, F = logs_of(plant, fw, cfg.ticks)
    return cfg, timeseries(cfg, P, F)


@pytest.mark.parametrize(("example", "overrides"), [
    ("ch6_case_ii", {}), ("ch6_case_ii", {"bus.layout": "packed"}), ("ch6_case_i", {}),  # fd
    ("ch5_fig5_4", {}), ("ch2_robust", {}), ("ch6_case_ii", {"bus.actuation": "next_sync"}),
])  # fmt: skip
def test_frame_messages_are_the_frame_by_frame_messages(example, overrides):
    from hil.recording import from_run
    from hil.recording.frames import FrameRecorder
    from hil.recording.layouts import layout_for_config, scaling_for_config

    cfg, ts = _short_run(example, overrides)
    layout, scaling = layout_for_config(cfg), scaling_for_config(cfg)
    ref, counts = _reference(cfg, ts, layout, scaling)
    rec = FrameRecorder(None, layout, scaling, from_run.FRAME_ID)
    got = from_run.frame_messages(cfg, ts, layout, rec)
    assert got is not None and len(got[0]) == len(ref[0]) >= 100
    for name, a, b in zip(("times", "orders", "topics", "json"), ref, got, strict=True):
        assert a == b, name
    assert (rec.frames, rec.undecoded) == counts
    # without scaling (raw counts only) too
    ref, counts = _reference(cfg, ts, layout, None)
    rec = FrameRecorder(None, layout, None, from_run.FRAME_ID)
    assert from_run.frame_messages(cfg, ts, layout, rec) == ref and (rec.frames, rec.undecoded) == counts


def test_frame_messages_leave_modelled_timing_to_frame_events():
    """With timing models a tick's frames depend on its modelled events: frame_events makes them."""
    from hil.recording import from_run
    from hil.recording.frames import FrameRecorder
    from hil.recording.layouts import layout_for_config

    cfg, ts = _short_run("ch6_case_ii", {"timing": {"computation": {"upper": {"kind": "opcount",
                                                                              "time_per_op_s": 8.0e-6}}}})
    assert "tick_k" in ts
    assert from_run.frame_messages(cfg, ts, layout_for_config(cfg), FrameRecorder(None, None, None)) is None


def test_lockstep_frames_columns_are_tick_in_bus_order():
    from hil.schedule import LockstepFrames, Schedule

    cfg, ts = _short_run("ch6_case_ii", {"firmware.computation_delay_s": 0.0001})
    lo = Layout.build(cfg.n, "packed", pos_bits=24, vel_bits=24, torque_bits=16)
    frames = LockstepFrames(Schedule.of(cfg), lo)
    ks = list(range(0, 40, 3))
    rng = np.random.default_rng(1)
    pos, vel, cmd = (rng.integers(-5000, 5000, size=(len(ks), cfg.n)) for _ in range(3))
    cols = frames.columns(ks, pos, vel, cmd)
    for i, k in enumerate(ks):
        ref = list(frames.tick(k, pos[i].tolist(), vel[i].tolist(), cmd[i].tolist()))
        assert len(ref) == len(cols)
        for (phase, t, m), (c_phase, c_t, spec, raw) in zip(ref, cols, strict=True):
            assert (phase, t, m.arbitration_id) == (c_phase, c_t[i], spec.cob_id)
            assert bytes(m.data) == spec.packer.pack_many(raw[i : i + 1])
            assert m.is_fd == lo.frame_message(spec, bytes(m.data)).is_fd
