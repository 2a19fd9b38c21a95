"""Channels of a trace and their JSON Schemas (MCAP schema encoding ``jsonschema``, message encoding ``json``).

This is the trace format: the recorder, `write_simulation_trace` and every `hil trace` tool use these
topics and payload shapes and nothing else. Conventions (MCAP well-known encodings, Foxglove custom
schema encodings):

- every schema is a JSON Schema object (``"type": "object"``); binary data is a base64 string with
  ``"contentEncoding": "base64"``; time stamps are ``{"sec", "nsec"}`` objects (Foxglove's ``time``);
- per-joint quantities are arrays indexed by joint (``theta[0]`` is joint 1), so Foxglove's Plot panel
  plots ``/plant/truth.theta[0]``;
- the schemas stay within what Foxglove's JSON Schema reader accepts: one type per property (no type
  lists, no null), every object with ``properties``, arrays of a single item type. A field that does
  not apply to a run, or is not finite, is left out of the message (JSON has no NaN; the writer drops
  None values from objects);
- every MCAP message's ``log_time`` is when the event happened: virtual ns since t = 0 in `hil simulate`
  and lockstep runs, CLOCK_MONOTONIC ns since the run start in real-time runs (metadata ``run.time_base``
  says which); ``publish_time`` = ``log_time``.

Topics
------
/can/frames             hil.can.Frame: one raw frame as seen on the bus (modelled on ROS can_msgs/Frame)
/can/decoded/<kind>     hil.can.Decoded.<kind>: the frame decoded through the codec (kind = sync, time,
                        feedback, command, heartbeat, emcy), values in SI units + raw counts
/plant/truth            hil.plant.Truth: theta, dtheta, the torque actually applied (+ reference, errors)
/firmware/internals     hil.firmware.Internals: controller internals at each lower-loop sample
/timing/<loop>          hil.timing.Cycle: per-cycle scheduling telemetry of one loop (firmware, plant...)
/plant/instants         real-time bus runs: per executed tick k, the plant time it sampled that SYNC at and the
                        time the tick's torque took effect, with their numbers in the plant's events
                        (sample_ns, sample_seq, applied_ns, applied_seq) and the SYNC -> actuation latency
                        (latency_ns): written by the launcher at the end (what `hil twin` replays)
/run/summary            hil.run.Summary: the run's summary metrics (one message, at the end)
/run/event              hil.run.Event: notes, faults, warnings (free text + fields)
"""

from __future__ import annotations

import base64
import binascii
import math
from typing import Any

from ..protocol import Layout
from ..protocol.codec import KINDS, POS, TORQUE, VEL

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"

FRAMES = "/can/frames"
DECODED_PREFIX = "/can/decoded/"
TRUTH = "/plant/truth"
INTERNALS = "/firmware/internals"
TIMING_PREFIX = "/timing/"
PLANT_INSTANTS = "/plant/instants"
SUMMARY = "/run/summary"
EVENT = "/run/event"


def decoded_topic(kind: str) -> str:
    return DECODED_PREFIX + kind


def timing_topic(loop: str) -> str:
    return TIMING_PREFIX + loop


# --- schema building blocks ---------------------------------------------------------------------------

TIME_SCHEMA = {
    "type": "object",
    "title": "time",
    "description": "Foxglove time: seconds and nanoseconds",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0,
                                                                      "maximum": 999_999_999}},
    "required": ["sec", "nsec"],
}


def _num(desc: str) -> dict[str, Any]:
    return {"type": "number", "description": desc}


def _vec(desc: str) -> dict[str, Any]:
    return {"type": "array", "items": {"type": "number"}, "description": desc}


FRAME_SCHEMA = {
    "type": "object",
    "title": "hil.can.Frame",
    "description": "One CAN frame as seen on the bus; fields as ROS can_msgs/Frame, plus the CAN FD flags",
    "properties": {
        "header": {
            "type": "object",
            "properties": {
                "stamp": {**TIME_SCHEMA, "description": "bus receive time stamp (the interface's, CLOCK_REALTIME on "
                                                        "SocketCAN; virtual time in hil simulate)"},
                "frame_id": {"type": "string", "description": "bus channel the frame was seen on"},
            },
            "required": ["stamp", "frame_id"],
        },
        "id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF, "description": "arbitration id"},
        "is_rtr": {"type": "boolean"},
        "is_extended": {"type": "boolean"},
        "is_error": {"type": "boolean"},
        "is_fd": {"type": "boolean"},
        "bitrate_switch": {"type": "boolean"},
        "error_state_indicator": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64, "description": "payload length in bytes"},
        "data": {"type": "string", "contentEncoding": "base64", "description": "payload bytes"},
    },
    "required": ["header", "id", "is_rtr", "is_extended", "is_error", "is_fd", "bitrate_switch",
                 "error_state_indicator", "dlc", "data"],
    "additionalProperties": False,
}

_UNITS = {POS: "rad", VEL: "rad/s", TORQUE: "N m"}


def decoded_schema(kind: str, layout: Layout | None) -> dict[str, Any]:
    """Schema of /can/decoded/<kind>: every signal of the layout's frames of that kind, SI units at the top
    level (rad, rad/s, N m; other signals unchanged), raw integer counts under ``raw``."""
    signals: dict[str, dict[str, Any]] = {}
    raw: dict[str, dict[str, Any]] = {}
    frames = [f for f in layout.frames if f.kind == kind] if layout is not None else []
    for f in frames:
        for s in f.fields:
            unit = _UNITS.get(s.quantity, s.unit)
            kind_of = "number" if s.quantity in _UNITS else "integer"
            signals[s.name] = {"type": kind_of, "description": f"{s.comment} [{unit}]" if unit else s.comment}
            raw[s.name] = {"type": "integer", "minimum": s.minimum, "maximum": s.maximum,
                           "description": f"{s.type_name} [{s.unit}]" if s.unit else s.type_name}
    props: dict[str, Any] = {
        "frame": {"type": "string", "description": "frame name in the layout / DBC (e.g. TPDO1_2)"},
        "cob_id": {"type": "integer", "minimum": 0, "maximum": 0x7FF},
        "node": {"type": "integer", "minimum": 0, "maximum": 127, "description": "CANopen node id (0: firmware)"},
        **signals,
        "raw": {"type": "object", "properties": raw, "additionalProperties": {"type": "integer"},
                "description": "raw integer values by signal name"},
    }
    return {
        "type": "object",
        "title": f"hil.can.Decoded.{kind}",
        "description": f"{kind} frames decoded through the hil codec ({layout!r})" if layout is not None else
                       f"{kind} frames decoded through the hil codec",
        "properties": props,
        "required": ["frame", "cob_id", "node", "raw"],
        "additionalProperties": {"type": "number"},
    }


TRUTH_SCHEMA = {
    "type": "object",
    "title": "hil.plant.Truth",
    "description": "plant ground truth at the integrator's (sub-)steps (decimation: metadata run.truth_decimation)",
    "properties": {
        "theta": _vec("joint angles [rad]"),
        "dtheta": _vec("joint velocities [rad/s]"),
        "tau": _vec("torque actually applied at the joints [N m]"),
        "theta_d": _vec("reference joint angles [rad]"),
        "dtheta_d": _vec("reference joint velocities [rad/s]"),
        "error_norm": _num("||e(t)|| as defined by the design bound (summary error_norm_definition)"),
        "error_velocity_norm": _num("||dtheta - dtheta_d|| [rad/s]"),
    },
    "required": ["theta", "dtheta", "tau"],
    "additionalProperties": False,
}

INTERNALS_SCHEMA = {
    "type": "object",
    "title": "hil.firmware.Internals",
    "description": "controller internals at each lower-loop sample (log_time = the sample instant)",
    "properties": {
        "k": {"type": "integer", "minimum": 0, "description": "lower-loop sample index"},
        "e": _vec("tracking error e (Ch.5: against the model state x_M) [rad]"),
        "de": _vec("velocity error [rad/s]"),
        "s": _vec("extended error s (Ch.2, Ch.6) or s~ (Ch.5)"),
        "switching_gain": _num("switching gain of the robust term"),
        "weight": _num("weighting z(e) (Ch.5) or W(s) (Ch.6); 1 for Ch.2"),
        "u_L": _vec("linearizing input u_L [N m]"),
        "u_R": _vec("robust input u_R [N m]"),
        "u": _vec("controller output u [N m]"),
        "torque_counts": {"type": "array", "items": {"type": "integer"},
                          "description": "torque command sent (torque counts)"},
        "error_bound": _num("the design bound the run is held to (summary error_bound)"),
        "velocity_bound": _num("the velocity bound, if the scheme has one"),
    },
    "required": ["k", "e", "s", "switching_gain", "weight", "u_L", "u_R", "u"],
}

TIMING_SCHEMA = {
    "type": "object",
    "title": "hil.timing.Cycle",
    "description": "scheduling telemetry of one cycle of a loop (log_time = the cycle's deadline / sample instant); "
                   "with timing models (config `timing:`) also the modelled instants of the tick, virtual ns",
    "properties": {
        "k": {"type": "integer", "minimum": 0, "description": "cycle index"},
        "lateness_ns": {"type": "integer", "description": "wake-up time minus the cycle's absolute deadline"},
        "compute_ns": {"type": "integer", "minimum": 0, "description": "computation time of the cycle"},
        "latency_ns": {"type": "integer", "description": "sensor sample -> torque applied (actuation)"},
        "overrun": {"type": "integer", "minimum": 0,
                    "description": "real time: periods skipped before this cycle (late wake-up, not replayed); "
                                   "timing models: 1 if this cycle's computation was not done by the next SYNC"},
        "missed_feedback": {"type": "boolean", "description": "the TPDO set of this cycle was not complete in time"},
        "faults": {"type": "array", "items": {"type": "string"}, "description": "faults injected in this cycle"},
        "sync_ns": {"type": "integer", "description": "model: the SYNC instant on the firmware's clock (queued)"},
        "sync_wire_ns": {"type": "integer", "description": "model: SYNC delivered (end of frame on the wire)"},
        "sample_ns": {"type": "integer", "description": "model: the drives sample (their own clocks); real time: the "
                                                        "plant time the plant sampled this SYNC at (kernel arrival)"},
        "sample_seq": {"type": "integer", "description": "real time: the sample's number in the plant's events"},
        "tpdo_ns": {"type": "integer", "description": "model: the last TPDO of the set delivered"},
        "ready_ns": {"type": "integer", "description": "model: computation done (command ready)"},
        "rpdo_ns": {"type": "integer", "description": "model: the last RPDO of the set delivered"},
        "applied_ns": {"type": "integer", "description": "the torque took effect (model; real time: plant time)"},
        "applied_seq": {"type": "integer", "description": "real time: the application's number in the plant's events"},
        "action": {"type": "string", "description": "model: applied | dropped | aborted | missed_feedback | "
                                                     "command_lost | after_end"},
    },
    "required": ["k", "lateness_ns", "overrun"],
    "additionalProperties": False,
}

SUMMARY_SCHEMA = {
    "type": "object",
    "title": "hil.run.Summary",
    "description": "summary metrics of the run (as summary.json); non-finite numbers are null",
    "properties": {
        "config": {"type": "string"},
        "scheme": {"type": "string"},
        "samples": {"type": "integer"},
        "duration_s": {"type": "number"},
        "max_error_norm": _num("max ||e(t)|| from bound_evaluated_from_s on"),
        "max_error_norm_at_s": _num("when it occurred [s]"),
        "error_bound": _num("the design bound"),
        "bound_holds": {"type": "boolean"},
        "max_error_velocity_norm": _num("max ||dtheta - dtheta_d|| [rad/s]"),
        "velocity_bound": _num("the velocity bound"),
        "velocity_bound_holds": {"type": "boolean"},
        "switching_gain_mean": _num(""),
        "chattering": {"type": "object", "properties": {
            "total_variation_per_s": _vec("sum |u[k+1] - u[k]| / duration per joint [N m/s]"),
            "ripple_amplitude": _vec("mean |u - moving average| per joint [N m]")}},
        "torque_sequence_sha256": {"type": "string"},
    },
}

EVENT_SCHEMA = {
    "type": "object",
    "title": "hil.run.Event",
    "description": "a note, warning or fault of the run",
    "properties": {
        "level": {"type": "string", "enum": ["info", "warning", "error", "fault"]},
        "source": {"type": "string", "description": "who reports it (firmware, plant, recorder, launcher)"},
        "text": {"type": "string"},
    },
    "required": ["level", "source", "text"],
}

GENERIC_SCHEMA = {"type": "object", "title": "hil.Generic", "description": "free-form JSON object", "properties": {}}


def schema_for(topic: str, layout: Layout | None = None) -> dict[str, Any]:
    """The schema of a topic (prefix topics: /can/decoded/<kind>, /timing/<loop>; others generic)."""
    if topic == FRAMES:
        return FRAME_SCHEMA
    if topic.startswith(DECODED_PREFIX):
        return decoded_schema(topic[len(DECODED_PREFIX):], layout)
    if topic == TRUTH:
        return TRUTH_SCHEMA
    if topic == INTERNALS:
        return INTERNALS_SCHEMA
    if topic.startswith(TIMING_PREFIX):
        return TIMING_SCHEMA
    if topic == SUMMARY:
        return SUMMARY_SCHEMA
    if topic == EVENT:
        return EVENT_SCHEMA
    return GENERIC_SCHEMA


def standard_topics(timing_loops: tuple[str, ...] = ("firmware",)) -> list[str]:
    """The channels every trace registers up front (others are registered on first use)."""
    return [FRAMES, *(decoded_topic(k) for k in KINDS), TRUTH, INTERNALS,
            *(timing_topic(loop) for loop in timing_loops), SUMMARY, EVENT]


# --- a small JSON Schema validator (the subset used above; `jsonschema` is not a dependency) -------------

_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v),
}
_SUPPORTED = {"type", "title", "description", "properties", "required", "additionalProperties", "items",
              "enum", "minimum", "maximum", "contentEncoding", "minItems", "maxItems"}


def validate(instance: Any, schema: dict[str, Any], path: str = "$") -> list[str]:
    """Errors of `instance` against `schema` (empty list = valid). Supports type (incl. lists of types),
    properties, required, additionalProperties (bool or schema), items, enum, minimum, maximum,
    minItems, maxItems and contentEncoding base64; any other keyword is an error (so nothing is
    silently unchecked)."""
    errors: list[str] = []
    unknown = set(schema) - _SUPPORTED
    if unknown:
        return [f"{path}: schema uses unsupported keywords {sorted(unknown)}"]
    t = schema.get("type")
    if t is not None:
        types = [t] if isinstance(t, str) else list(t)
        if not any(_TYPES[x](instance) for x in types):
            return [f"{path}: {instance!r:.60} is not of type {' | '.join(types)}"]
    if "enum" in schema and instance not in schema["enum"]:
        errors.append(f"{path}: {instance!r} not one of {schema['enum']}")
    if isinstance(instance, int | float) and not isinstance(instance, bool):
        if "minimum" in schema and instance < schema["minimum"]:
            errors.append(f"{path}: {instance} < minimum {schema['minimum']}")
        if "maximum" in schema and instance > schema["maximum"]:
            errors.append(f"{path}: {instance} > maximum {schema['maximum']}")
    if isinstance(instance, str) and schema.get("contentEncoding") == "base64":
        try:
            base64.b64decode(instance, validate=True)
        except (binascii.Error, ValueError):
            errors.append(f"{path}: not valid base64")
    if isinstance(instance, list):
        if "minItems" in schema and len(instance) < schema["minItems"]:
            errors.append(f"{path}: fewer than {schema['minItems']} items")
        if "maxItems" in schema and len(instance) > schema["maxItems"]:
            errors.append(f"{path}: more than {schema['maxItems']} items")
        if "items" in schema:
            for i, v in enumerate(instance):
                errors += validate(v, schema["items"], f"{path}[{i}]")
    if isinstance(instance, dict):
        props = schema.get("properties", {})
        for key in schema.get("required", []):
            if key not in instance:
                errors.append(f"{path}: missing required property {key!r}")
        extra = schema.get("additionalProperties", True)
        for key, v in instance.items():
            if key in props:
                errors += validate(v, props[key], f"{path}.{key}")
            elif extra is False:
                errors.append(f"{path}: unexpected property {key!r}")
            elif isinstance(extra, dict):
                errors += validate(v, extra, f"{path}.{key}")
    return errors
