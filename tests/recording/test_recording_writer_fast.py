"""The writer's per-message fast path against the public mcap path and the plain json encoding.

TraceWriter appends Message records straight into mcap's open chunk, FrameRecorder encodes /can/frames
without a dict, encode_json may use orjson: each must give what the straightforward path gives (the same
file bytes, the same JSON bytes, the same decoded values)."""

from __future__ import annotations

import json
import math

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.recording import TraceWriter, read_trace
from hil.recording import schemas as sc
from hil.recording.frames import FrameRecorder, frame_payload
from hil.recording.writer import _drop_none, _dumps_json, _finite, encode_json, encode_json_rows
from hil.transports.localbus import wire
from hil.transports.localbus.bus import _flags_of

TOPICS = (sc.TRUTH, sc.INTERNALS, sc.FRAMES, sc.EVENT, "/custom/topic", "/timing/firmware")

_message = st.tuples(
    st.sampled_from(TOPICS),
    st.integers(-1000, 10**12),  # log time, negative ones clamp to 0
    st.binary(min_size=0, max_size=300),
    st.booleans(),  # flush after this message
)


def _write(path, messages, fast: bool, chunk_size: int) -> TraceWriter:
    with TraceWriter(path, chunk_size=chunk_size, fast_path=fast) as w:
        assert (w._append is not None) == fast  # the path under test is the one taken
        w.metadata("run", {"mode": "test", "n": 3})
        for topic, t, data, flush in messages:
            w.write_encoded(topic, t, b'{"x":' + json.dumps(data.hex()).encode() + b"}")
            if flush:
                w.flush()
    return w


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(messages=st.lists(_message, max_size=120), chunk_size=st.sampled_from([64, 1000, 256 * 1024]))
def test_fast_path_writes_the_bytes_mcap_add_message_writes(tmp_path, messages, chunk_size):
    a, b = tmp_path / "fast.mcap", tmp_path / "public.mcap"
    wa = _write(a, messages, True, chunk_size)
    wb = _write(b, messages, False, chunk_size)
    assert a.read_bytes() == b.read_bytes()
    assert wa.counts == wb.counts
    # and the file reads back, message by message, in log-time order per topic
    tr = read_trace(a)
    assert tr.complete
    for topic in TOPICS:
        want = sorted((max(0, t), bytes.hex(d)) for tp, t, d, _f in messages if tp == topic)
        assert sorted((t, p["x"]) for t, p in tr.topic(topic)) == want


_bool = st.booleans()


@settings(max_examples=300, deadline=None)
@given(
    arb=st.integers(0, 2**29 - 1), ext=_bool, rtr=_bool, err=_bool, fd=_bool, brs=_bool, esi=_bool,
    data=st.binary(max_size=64), stamp=st.integers(-10**6, 10**15),
    frame_id=st.sampled_from(["can0", "virtual", "vcan0", "hil0", "bus \"x\"", "caf\u00e9"]),
)  # fmt: skip
def test_frame_json_is_the_json_of_frame_payload(arb, ext, rtr, err, fd, brs, esi, data, stamp, frame_id):
    """The /can/frames JSON of a frame kind's compiled encoder, for any id, flags, data, stamp and frame id."""
    msg = can.Message(arbitration_id=arb, is_extended_id=ext, is_remote_frame=rtr, is_error_frame=err, is_fd=fd,
                      bitrate_switch=brs, error_state_indicator=esi, data=data, check=False)  # fmt: skip
    want = _dumps_json(frame_payload(msg, stamp, frame_id))  # the standard library, byte for byte
    rec = FrameRecorder(None, None, None, frame_id)
    assert rec.encoded(msg, stamp) == ((sc.FRAMES, want),)
    assert rec.encoded_many([(msg, stamp)]) == [((sc.FRAMES, want),)]
    # the local bus's raw form of the frame (LocalBus.recv_raw), the same message, echo flag or not
    for echo in (0, wire.F_ECHO):
        assert rec.encoded_wire([(msg.arbitration_id, _flags_of(msg) | echo, bytes(msg.data), stamp)]) == [((sc.FRAMES, want),)]


def _reference_encode(payload) -> bytes:
    """encode_json as it was before the fast path: json.dumps, then the slow path on any null."""
    try:
        data = json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        data = b"null"
    if b"null" in data:
        data = json.dumps(_drop_none(_finite(payload)), separators=(",", ":"), allow_nan=False).encode()
    return data


_leaf = (st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.text(max_size=6)
         | st.floats(allow_nan=True, allow_infinity=True))  # fmt: skip
_json = st.recursive(_leaf, lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=4), kids, max_size=4),
                     max_leaves=20)  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(rows=st.lists(st.dictionaries(st.text(max_size=5), _json | st.sampled_from(["},{", "{}", "},", "null"]), max_size=5),
                     max_size=8))  # fmt: skip
def test_encode_json_rows_is_encode_json_of_each_row(rows):
    """Rows encoded together (one orjson call, split between the rows) give each row's own bytes: nested
    objects, strings that look like a row boundary, nulls and non-finite numbers included."""
    assert encode_json_rows(rows) == [encode_json(r) for r in rows]


@settings(max_examples=500, deadline=None)
@given(payload=st.dictionaries(st.text(max_size=5), _json, max_size=6))
def test_encode_json_gives_the_values_of_the_plain_encoding(payload):
    got = encode_json(payload)
    assert json.loads(got) == json.loads(_reference_encode(payload))
    json.loads(got, parse_constant=_no_constant)  # strict JSON: no NaN / Infinity


def _no_constant(name: str):
    raise AssertionError(f"{name} in the JSON")


def test_top_level_none_members_are_dropped_nested_nulls_in_lists_stay():
    p = {"a": None, "b": [1.0, math.nan, None], "c": {"d": None, "e": math.inf}, "f": 2}
    assert json.loads(encode_json(p)) == {"b": [1.0, None, None], "c": {}, "f": 2}
    assert json.loads(encode_json({"a": None, "k": 1})) == {"k": 1}



@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(messages=st.lists(_message, max_size=300), chunk_size=st.sampled_from([64, 1000, 256 * 1024]))
def test_write_many_writes_the_bytes_of_one_message_at_a_time(tmp_path, messages, chunk_size):
    """Batches (split where `flush` is set, so flushes fall between batches) against write_encoded one by one
    through mcap's public path; "/custom/topic" registers its channel in the middle of a batch."""
    batches, cur = [], []
    for topic, t, data, flush in messages:
        cur.append((topic, t, b'{"x":' + json.dumps(data.hex()).encode() + b"}"))
        if flush:
            batches.append(cur)
            cur = []
    batches.append(cur)
    a, b = tmp_path / "many.mcap", tmp_path / "public.mcap"
    with TraceWriter(a, chunk_size=chunk_size) as wa:
        assert wa._appender is not None  # the batched path is the one taken
        wa.metadata("run", {"mode": "test", "n": 3})
        for batch in batches:
            wa.write_many(iter(batch))
            wa.flush()
    with TraceWriter(b, chunk_size=chunk_size, fast_path=False) as wb:
        wb.metadata("run", {"mode": "test", "n": 3})
        for batch in batches:
            for topic, t, data in batch:
                wb.write_encoded(topic, t, data)
            wb.flush()
    assert a.read_bytes() == b.read_bytes()
    assert wa.counts == wb.counts
    # lists (shorter than _BATCH_MIN: one by one) on a writer with a flush interval (the recorder's): the
    # same bytes while no flush falls due
    c = tmp_path / "interval.mcap"
    with TraceWriter(c, chunk_size=chunk_size, flush_interval_s=1e9) as wc:
        wc.metadata("run", {"mode": "test", "n": 3})
        for batch in batches:
            wc.write_many(list(batch))
            wc.flush()
    assert c.read_bytes() == b.read_bytes()


class _Sink:
    """A writer with only write() (FrameRecorder's plain path) or also write_encoded() (its fast path)."""

    def __init__(self) -> None:
        self.got: list[tuple[str, int, bytes]] = []

    def write(self, topic, t, payload) -> None:
        self.got.append((topic, t, encode_json(payload)))


class _EncodedSink(_Sink):
    def write_encoded(self, topic, t, data) -> None:
        self.got.append((topic, t, data))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(layout_name=st.sampled_from(["cia402", "packed", "fd"]),
       frames=st.lists(st.tuples(st.integers(0, 5), st.lists(st.integers(-2**20, 2**20), min_size=6, max_size=6),
                                 st.integers(0, 255), _bool, st.integers(0, 2**40)),
                       min_size=1, max_size=40))  # fmt: skip
def test_frame_recorder_compiled_encoders_give_the_messages_of_the_plain_path(layout_name, frames):
    """Each frame kind's compiled encoder (FrameRecorder's fast path) gives the messages of building and
    encoding the payload dicts, byte for byte, for every layout and frame (SYNC, TIME, feedback and command
    with independent values per joint, foreign, wrong-length and flagged frames), undecoded ones counted alike."""
    from hil import config
    from hil.recording import frames as frmod
    from hil.recording.layouts import layout_for_config, scaling_for_config

    cfg = config.load("examples/ch6_case_ii.yaml").with_overrides({"bus.layout": layout_name})
    layout, scaling = layout_for_config(cfg), scaling_for_config(cfg)
    n = layout.n_joints
    msgs = []
    for kind, vals, counter, short, t in frames:
        if kind == 0:
            m = layout.encode_sync(counter)
        elif kind == 1:
            m = layout.encode_command(vals[:n])[counter % len(layout.encode_command(vals[:n]))]
        elif kind == 2:
            fb = layout.encode_feedback(vals[:n], vals[n:2 * n])
            m = fb[counter % len(fb)]
        elif kind == 3:
            m = layout.encode_time(t)
        elif kind == 4:  # one of ours with other flags: not decoded
            m = layout.encode_sync(counter)
            m = can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=True)
        else:
            m = can.Message(arbitration_id=0x7E0 + counter % 8, data=bytes([counter]), is_extended_id=False)
        if short and kind in (1, 2):
            m = can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data[:-1]), is_extended_id=False,
                            is_fd=m.is_fd, bitrate_switch=m.bitrate_switch, check=False)  # fmt: skip
        msgs.append(m)
    plain, fast = frmod.FrameRecorder(_Sink(), layout, scaling, "v"), frmod.FrameRecorder(_EncodedSink(), layout, scaling, "v")
    for i, m in enumerate(msgs + msgs):
        plain.record(m, i, 10 * i)
        fast.record(m, i, 10 * i)
    assert fast.writer.got == plain.writer.got
    assert (fast.frames, fast.undecoded) == (plain.frames, plain.undecoded)
    # all frames at once (a simulated trace): a column per frame kind, the same messages
    bulk = frmod.FrameRecorder(None, layout, scaling, "v")
    stamps = [10 * i for i in range(2 * len(msgs))]
    got = [(topic, data) for pair in bulk.encoded_many(list(zip(msgs + msgs, stamps, strict=True))) for topic, data in pair]
    assert got == [(topic, data) for topic, _, data in plain.writer.got]
    assert (bulk.frames, bulk.undecoded) == (plain.frames, plain.undecoded)
    # the same frames in the local bus's raw form (the recorder's bulk path), in bursts of a few
    raw = frmod.FrameRecorder(None, layout, scaling, "v")
    wire_frames = [(m.arbitration_id, _flags_of(m), bytes(m.data), t) for m, t in zip(msgs + msgs, stamps, strict=True)]
    got = [(topic, data) for a in range(0, len(wire_frames), 7) for pair in raw.encoded_wire(wire_frames[a:a + 7])
           for topic, data in pair]  # fmt: skip
    assert got == [(topic, data) for topic, _, data in plain.writer.got]
    assert (raw.frames, raw.undecoded) == (plain.frames, plain.undecoded)
    unscaled = frmod.FrameRecorder(_EncodedSink(), layout, None, "v")  # raw counts only (no scaling)
    ref = frmod.FrameRecorder(_Sink(), layout, None, "v")
    for i, m in enumerate(msgs):
        unscaled.record(m, i, i)
        ref.record(m, i, i)
    assert unscaled.writer.got == ref.writer.got
    bulk = frmod.FrameRecorder(None, layout, None, "v")
    got = [(topic, data) for pair in bulk.encoded_many([(m, i) for i, m in enumerate(msgs)]) for topic, data in pair]
    assert got == [(topic, data) for topic, _, data in ref.writer.got]


@settings(max_examples=200, deadline=None)
@given(pos=st.lists(st.integers(-2**20, 2**20), min_size=2, max_size=2),
       vel=st.lists(st.integers(-2**20, 2**20), min_size=2, max_size=2),
       cmd=st.lists(st.integers(-2**15, 2**15 - 1), min_size=2, max_size=2))  # fmt: skip
def test_scaling_si_of_is_the_arithmetic_of_position_rad_and_torque_nm(pos, vel, cmd):
    """to_si and si_of (the trace's per-frame path) give the floats of counts * 2 pi / counts_per_rev and
    counts * torque_unit_nm, bit for bit (counts * (2 pi / counts_per_rev) would round differently)."""
    from hil import config
    from hil.recording.layouts import layout_for_config, scaling_for_config

    cfg = config.load("examples/ch5_fig5_4.yaml").with_overrides({"sensors.encoder_counts_per_rev": 4099})
    layout, scaling = layout_for_config(cfg), scaling_for_config(cfg)
    for m in [layout.encode_sync(7), layout.encode_time(123456789), *layout.encode_feedback(pos, vel),
              *layout.encode_command(cmd)]:  # fmt: skip
        rec = layout.decode(m)
        by_hand = {f.name: (rec.values[f.name] * (2.0 * math.pi) / scaling.counts_per_rev[f.joint] if f.quantity in ("pos", "vel")
                            else rec.values[f.name] * scaling.torque_unit_nm[f.joint] if f.quantity == "torque"
                            else rec.values[f.name]) for f in rec.spec.fields}  # fmt: skip
        assert scaling.to_si(rec) == by_hand
        assert scaling.si_of(rec.spec)(rec.spec.packer.unpack(bytes(m.data))) == list(by_hand.values())


def test_write_many_of_a_long_run_is_the_public_path_byte_for_byte(tmp_path):
    """Tens of thousands of messages over many chunks, interleaved topics, equal and decreasing log times
    (the sizes and shapes of a real trace): the batched writer and mcap's add_message give the same file."""
    import random

    rng = random.Random(7)
    topics = [sc.FRAMES, sc.TRUTH, sc.INTERNALS, "/can/decoded/sync", "/timing/firmware", "/custom/late"]
    items, t = [], 0
    for i in range(30000):
        t += rng.choice((0, 0, 100, 5000, -50))
        topic = topics[rng.randrange(5 if i < 20000 else 6)]
        items.append((topic, t, b'{"i":%d,"p":"%s"}' % (i, b"x" * rng.randrange(0, 300))))
    a, b = tmp_path / "many.mcap", tmp_path / "public.mcap"
    with TraceWriter(a) as wa:
        wa.write_many(items[:12345])
        wa.write_many(iter(items[12345:]))
    with TraceWriter(b, fast_path=False) as wb:
        for item in items:
            wb.write_encoded(*item)
    assert a.read_bytes() == b.read_bytes()
    assert wa.counts == wb.counts


def test_write_columns_is_write_encoded_one_at_a_time(tmp_path):
    """The columns form (a simulated trace's path) writes what write_encoded writes message by message, a new
    topic's channel registered before the batch."""
    import numpy as np

    items = [(sc.FRAMES if i % 3 else "/custom/x", (i * 7919) % 1000 - 5, b'{"i":%d}' % i) for i in range(5000)]
    a, b = tmp_path / "cols.mcap", tmp_path / "public.mcap"
    with TraceWriter(a, chunk_size=4096) as wa:
        topics, times, datas = zip(*items)
        wa.write_columns(topics, np.array(times), datas)
    with TraceWriter(b, chunk_size=4096, fast_path=False) as wb:
        wb.channel("/custom/x")
        for item in items:
            wb.write_encoded(*item)
    assert a.read_bytes() == b.read_bytes()
    assert wa.counts == wb.counts


def test_flushed_chunk_indexes_are_kept_as_bytes_and_the_file_is_the_same(tmp_path, monkeypatch):
    """A flushing writer (the recorder) keeps each chunk's ChunkIndex as its record bytes: the same file
    as keeping mcap's objects, its summary read back with every chunk, and the indexes held in memory
    at most a third of the objects' size."""
    import tracemalloc

    from mcap.reader import make_reader

    from hil.recording.writer import TraceWriter

    topics = sc.standard_topics(("firmware",))

    def write(path):
        w = TraceWriter(path)
        tracemalloc.start()
        before = tracemalloc.take_snapshot()
        for k in range(200):
            for i in range(12):
                w.write_encoded(topics[(k + i) % len(topics)], 1000 * k + i, b'{"i":%d}' % i)
            w.flush()
        grown = sum(d.size_diff for d in tracemalloc.take_snapshot().compare_to(before, "filename"))
        tracemalloc.stop()
        w.finish()
        return path.read_bytes(), grown

    packed, packed_grown = write(tmp_path / "packed.mcap")
    monkeypatch.setattr(TraceWriter, "_pack_chunk_indexes", lambda self: None)
    plain, plain_grown = write(tmp_path / "plain.mcap")
    assert packed == plain
    assert packed_grown < plain_grown / 3
    with open(tmp_path / "packed.mcap", "rb") as f:
        reader = make_reader(f)
        assert len(reader.get_summary().chunk_indexes) == 200
        got = [(m.log_time, m.data) for _s, _c, m in reader.iter_messages(starting_at=50_000, ending_before=60_000)]
    assert got == [(1000 * k + i, b'{"i":%d}' % i) for k in range(50, 60) for i in range(12)]
