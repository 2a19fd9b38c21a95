"""The trace format: schemas and messages, MCAP conventions, metadata, truncation, bad files."""

from __future__ import annotations

import json
import math

import pytest
import yaml
from mcap.reader import make_reader

from hil.cli import main
from hil.recording import TraceError, TraceWriter, read_trace
from hil.recording import schemas as sc
from hil.recording.schemas import validate


def test_every_message_validates_against_its_channel_schema(sim_trace):
    trace = read_trace(sim_trace)
    assert trace.complete and trace.note is None
    for topic in sc.standard_topics():
        assert topic in trace.channels, topic
    checked = 0
    for topic, ch in trace.channels.items():
        assert ch.schema_encoding == "jsonschema" and ch.message_encoding == "json", topic
        assert ch.schema is not None and ch.schema["type"] == "object", topic
        assert validate({}, {"type": "object"}) == []
        for _t, payload in trace.topic(topic):
            errors = validate(payload, ch.schema)
            assert errors == [], f"{topic}: {errors[:3]}"
            checked += 1
    assert checked == trace.message_count > 300


def foxglove_errors(schema: dict, where: str = "$") -> list[str]:
    """What Foxglove's JSON Schema reader (foxglove/studio packages/mcap-support parseJsonSchema.ts)
    refuses: a non-object root, objects without properties, type lists or null, contentEncoding other
    than base64 on strings, arrays of anything but boolean / string / number / integer / object."""
    errors = []
    if schema.get("type") != "object":
        return [f"{where}: expected type object, got {schema.get('type')!r}"]
    props = schema.get("properties")
    if not isinstance(props, dict):
        return [f"{where}: object without properties"]
    for name, f in props.items():
        t = f.get("type")
        at = f"{where}.{name}"
        if t == "string":
            if f.get("contentEncoding") not in (None, "base64"):
                errors.append(f"{at}: contentEncoding {f['contentEncoding']!r}")
        elif t == "object":
            errors += foxglove_errors(f, at)
        elif t == "array":
            it = f.get("items", {}).get("type")
            if it == "object":
                errors += foxglove_errors(f["items"], at + "[]")
            elif it not in ("boolean", "string", "number", "integer"):
                errors.append(f"{at}: array items of type {it!r}")
            elif it == "string" and "contentEncoding" in f["items"]:
                errors.append(f"{at}: contentEncoding on array items")
        elif t not in ("boolean", "number", "integer"):
            errors.append(f"{at}: unsupported type {t!r}")
    return errors


def test_every_schema_is_readable_by_foxglove(sim_trace):
    from hil.protocol import LAYOUTS, Layout

    trace = read_trace(sim_trace)
    for topic, ch in trace.channels.items():
        assert foxglove_errors(ch.schema) == [], topic
    for name in LAYOUTS:
        lay = Layout.build(3, name) if name != "packed" else Layout.build(3, name, pos_bits=20, vel_bits=20,
                                                                           torque_bits=12)  # fmt: skip
        for kind in ("sync", "time", "feedback", "command", "heartbeat", "emcy"):
            assert foxglove_errors(sc.decoded_schema(kind, lay)) == [], (name, kind)
    for topic in ("/timing/plant", "/something/else"):
        assert foxglove_errors(sc.schema_for(topic)) == [], topic


def test_validator_reports_violations():
    s = sc.FRAME_SCHEMA
    good = {"header": {"stamp": {"sec": 0, "nsec": 5}, "frame_id": "vcan0"}, "id": 0x181, "is_rtr": False,
            "is_extended": False, "is_error": False, "is_fd": False, "bitrate_switch": False,
            "error_state_indicator": False, "dlc": 1, "data": "AA=="}  # fmt: skip
    assert validate(good, s) == []
    assert any("missing required property 'dlc'" in e for e in validate({k: v for k, v in good.items() if k != "dlc"}, s))
    assert any("not of type integer" in e for e in validate({**good, "id": "0x181"}, s))
    assert any("maximum" in e for e in validate({**good, "header": {"stamp": {"sec": 0, "nsec": 10**9},
                                                                    "frame_id": ""}}, s))  # fmt: skip
    assert any("base64" in e for e in validate({**good, "data": "not base64!"}, s))
    assert any("unexpected property" in e for e in validate({**good, "extra": 1}, s))
    assert any("not of type number" in e for e in validate({"theta": [math.nan], "dtheta": [], "tau": []},
                                                           sc.TRUTH_SCHEMA))  # fmt: skip
    assert validate(1, {"type": "integer", "format": "x"})[0].endswith("unsupported keywords ['format']")


def test_mcap_library_reads_the_finished_file_with_its_index(sim_trace):
    trace = read_trace(sim_trace)
    with open(sim_trace, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == trace.message_count
        assert summary.chunk_indexes, "chunked and indexed"
        assert {c.topic for c in summary.channels.values()} == set(trace.channels)
        n = sum(1 for _ in reader.iter_messages(topics=[sc.FRAMES]))
    assert n == len(trace.topic(sc.FRAMES))


def test_metadata_and_attachments_describe_the_run(sim, sim_trace):
    from hil.config import dump

    trace = read_trace(sim_trace)
    assert {"protocol", "config", "host", "software", "run"} <= set(trace.metadata)
    assert trace.metadata["run"]["time_base"] == "virtual"
    assert trace.metadata["run"]["mode"] == "simulate"
    assert trace.metadata["config"]["scheme"] == "ch5_digital_robust"
    assert trace.metadata["software"]["hil_emulator"]
    assert yaml.safe_load(trace.attachments["config.resolved.yaml"].data) == yaml.safe_load(dump(sim.cfg))
    assert json.loads(trace.attachments["design.json"].data) == sim.summary["design"]
    assert json.loads(trace.attachments["summary.json"].data)["max_error_norm"] == sim.summary["max_error_norm"]
    assert trace.layout() is not None and trace.scaling() is not None


def test_non_finite_numbers_are_left_out_of_objects(tmp_path):
    p = tmp_path / "t.mcap"
    with TraceWriter(p) as w:
        w.write(sc.EVENT, 5, {"level": "info", "source": "test", "text": "x", "value": math.nan, "v": [math.inf, 1.0]})
    (t, payload), = read_trace(p).topic(sc.EVENT)
    assert t == 5 and "value" not in payload and payload["v"] == [None, 1.0]


def test_a_truncated_trace_is_read_up_to_where_it_stops(sim_trace, tmp_path):
    full = read_trace(sim_trace)
    data = sim_trace.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    last_count = -1
    partial = 0
    for cut in sorted({9, 64, 1000, len(data) // 4, len(data) // 2, 3 * len(data) // 4, len(data) - 40,
                       len(data) - 1}):  # fmt: skip
        cut_path.write_bytes(data[:cut])
        t = read_trace(cut_path)
        assert not t.complete
        assert str(cut_path) in t.note
        if t.message_count < full.message_count:
            assert f"trace truncated at byte {t.truncated_at} of {cut}" in t.note
            assert f"after {t.message_count} messages" in t.note
        else:
            assert "summary section" in t.note
        assert t.message_count >= last_count  # more file, never fewer messages
        partial += 0 < t.message_count < full.message_count
        last_count = t.message_count
        for topic, msgs in t.messages.items():
            assert msgs == full.topic(topic)[: len(msgs)], f"{topic}: not a prefix of the full trace"
    assert last_count == full.message_count
    assert partial >= 3, "cuts inside the data keep the complete chunks before them"


@pytest.mark.parametrize("content", [b"", b"hello", b"not an mcap file at all, just text\n"])
def test_a_file_that_is_not_mcap_is_one_line_naming_it(tmp_path, content, capsys):
    p = tmp_path / "bad.mcap"
    p.write_bytes(content)
    with pytest.raises(TraceError, match=r"^.*bad\.mcap: not an MCAP file"):
        read_trace(p)
    assert main(["trace", "info", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hil: error: ") and "bad.mcap: not an MCAP file" in err and err.count("\n") == 1


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(TraceError, match="nope.mcap: no such file"):
        read_trace(tmp_path / "nope.mcap")
    with pytest.raises(TraceError, match="is a directory"):
        read_trace(tmp_path)
