"""The wire-accurate local bus in real time (`bus.wire_accurate: true`): a real-time smoke test, no timing
thresholds. Case (ii) at T = 0.5 ms on 1 Mbit/s: with the cia402 layout the SYNC and the three TPDOs alone
take longer on the wire (~455 us) than the firmware's feedback timeout (0.8 T = 400 us), so on a bus that
delivers no frame before its end of frame no tick gets its feedback in time (saturation: the firmware sends
no command at all); the fd layout (1 / 5 Mbit/s) carries the same exchange in a fraction of the period."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from hil import config
from hil.runtime import launcher

EXAMPLES = Path(__file__).resolve().parents[2] / "hil" / "examples"


@pytest.fixture(autouse=True)
def _private_bus_dir(bus_dir):
    return bus_dir


def _cfg(tmp_path: Path, layout: str, data_bitrate) -> config.RunConfig:
    doc = copy.deepcopy(yaml.safe_load((EXAMPLES / "ch6_case_ii.yaml").read_text()))
    doc["duration_s"] = 0.3
    doc["bus"].update(layout=layout, bitrate=1_000_000, data_bitrate=data_bitrate, wire_accurate=True)
    p = tmp_path / f"{layout}.yaml"
    p.write_text(yaml.safe_dump(doc))
    return config.load(p)


@pytest.mark.realtime
def test_wire_accurate_bus_saturates_cia402_not_fd(tmp_path):
    runs = {}
    for layout, dbr in (("cia402", None), ("fd", 5_000_000)):
        cfg = _cfg(tmp_path, layout, dbr)
        s = launcher.run(cfg, "realtime", "local", tmp_path / layout)
        w = s["bus"]["wire_accurate"]
        assert w["bitrate"] == 1_000_000 and w["frames"] > 0 and w["unmodelled_frames"] == 0
        per_id = w["queueing_delay_us_per_id"]
        assert per_id["0x080"]["count"] == s["run"]["ticks_executed"]  # every SYNC went over the modelled wire
        runs[layout] = (cfg, s, w)
    _, s, w = runs["cia402"]
    # the modelled wire time of SYNC + the TPDO set exceeds the feedback timeout: a tick's own answers can never
    # complete in time (a set completes only where a SYNC went unanswered, e.g. before the plant's time origin,
    # so that the previous tick's late answers fill it): most ticks miss their feedback and send no command
    n = s["run"]["ticks_executed"]
    assert s["timing"]["lower"]["missed_feedback"] > n / 2
    assert w["queueing_delay_us_per_id"].get("0x201", {"count": 0})["count"] < n / 2
    _, fd, fw = runs["fd"]
    assert fd["timing"]["lower"]["missed_feedback"] < s["timing"]["lower"]["missed_feedback"]
    assert fw["queueing_delay_us_per_id"]["0x201"]["count"] > 0  # commands went over the modelled wire
    # per SYNC, the cia402 exchange keeps the wire busy longer than fd's
    assert w["busy_ns"] / w["queueing_delay_us_per_id"]["0x080"]["count"] > \
        fw["busy_ns"] / fw["queueing_delay_us_per_id"]["0x080"]["count"]
