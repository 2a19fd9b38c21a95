"""hil twin: a real-time run rerun in virtual time with the timing recorded in its trace.

The golden traces tests/data/twin_<example>.mcap are ~1 s real-time runs of ch5_fig5_4 and ch6_case_ii
on the local bus, recorded on the (shared, loaded) 2-vCPU development VM with
`hil run tests/data/twin_<example>.yaml --mode realtime` (see the header of each yaml); regenerate them
when the simulation's numbers change on purpose."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from hil import config
from hil.cli import main
from hil.errors import HilError
from hil.simulate import simulate
from hil.twin import load_recorded, twin

DATA = Path(__file__).resolve().parents[1] / "data"
GOLDEN_SIM = Path(__file__).resolve().parents[1] / "trace" / "data" / "golden.mcap"  # a simulate trace


@pytest.mark.parametrize("name", ["ch5_fig5_4", "ch6_case_ii"])
def test_twin_reproduces_the_real_time_run(name, tmp_path):
    src = DATA / f"twin_{name}.mcap"
    s, written = twin(src, tmp_path / "twin")
    t = s["twin"]
    real = t["real"]
    # the targets: max ||e|| within 5 %, total variation of u within 15 % of the real-time run
    assert abs(t["twin"]["max_error_norm"] - real["max_error_norm"]) <= 0.05 * real["max_error_norm"]
    assert abs(t["twin"]["total_variation_sum"] - real["total_variation_sum"]) <= 0.15 * real["total_variation_sum"]
    # and in fact more: the same calls at the same instants give the same torque sequence, bit for bit
    assert t["twin_vs_real"]["same_torque_sequence"] and t["events_unmatched"] == 0
    assert s["torque_sequence_sha256"] == real["torque_sequence_sha256"]
    # these recorded runs had real timing trouble (the loaded VM): it is in the twin's timing section
    rec = load_recorded(src)
    missed = sum(1 for r in rec.rows if r.get("missed_feedback"))
    assert s["timing"]["lower"]["missed_feedback"] == missed > 0
    names = {p.name for p in written}
    assert {"summary.json", "timeseries.npz", "trace.mcap", "config.resolved.yaml"} <= names
    assert json.loads((tmp_path / "twin" / "summary.json").read_text())["twin"]["written"] == "twin"


def test_ideal_is_the_config_without_timing_and_the_explained_share_follows(tmp_path):
    src = DATA / "twin_ch6_case_ii.mcap"
    s, _ = twin(src, tmp_path / "ideal", ideal=True)
    t = s["twin"]
    assert t["written"] == "ideal"
    sim, _ = simulate(config.load(DATA / "twin_ch6_case_ii.yaml"), None)
    assert t["ideal"]["max_error_norm"] == sim["max_error_norm"] == s["max_error_norm"]
    assert t["ideal"]["torque_sequence_sha256"] == sim["torque_sequence_sha256"]
    for key in ("max_error_norm", "max_error_velocity_norm", "total_variation_sum"):
        r, w, i = t["real"][key], t["twin"][key], t["ideal"][key]
        assert t["explained_by_timing"][key] == pytest.approx((w - i) / (r - i))
    # the real-time violation of case (ii) comes from the host's timing, not from the control law
    assert t["real"]["max_error_velocity_norm"] > 5 * t["ideal"]["max_error_velocity_norm"]
    assert t["explained_by_timing"]["max_error_velocity_norm"] == pytest.approx(1.0, abs=0.05)


def test_cli_json_is_one_document_and_bad_sources_are_one_line(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    shutil.copyfile(DATA / "twin_ch5_fig5_4.mcap", run_dir / "trace.mcap")
    assert main(["twin", str(run_dir), "--out", str(tmp_path / "o"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["twin"]["twin_vs_real"]["same_torque_sequence"] is True
    assert main(["twin", str(tmp_path / "nope")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such trace" in err[0]
    with pytest.raises(HilError, match="no such trace"):
        load_recorded(tmp_path / "nope")
    with pytest.raises(HilError, match="a simulate run; hil twin reruns real-time runs"):
        load_recorded(GOLDEN_SIM)


@pytest.fixture
def _bus(bus_dir):
    # hubs of these runs live in the session's own socket directory (tests/conftest.py)
    return bus_dir


@pytest.mark.realtime
@pytest.mark.parametrize("name, duration", [("ch5_fig5_4", 0.4), ("ch6_case_ii", 0.3)])
def test_twin_of_a_fresh_real_time_run(name, duration, tmp_path, _bus):
    """A run recorded now by `hil run --mode realtime` (the nodes stream /timing/firmware live, without the
    plant's instants; the launcher adds /plant/instants): the twin replays it bit for bit. ch5_fig5_4 runs the
    cia402 layout with the emulated CiA 402 drives, ch6_case_ii the fd layout (the plain PDO path)."""
    import yaml

    from hil.runtime import launcher
    from hil.twin import PLANT_INSTANTS

    doc = yaml.safe_load((Path(__file__).resolve().parents[2] / "hil" / "examples" / f"{name}.yaml").read_text())
    doc["duration_s"] = duration
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc))
    cfg = config.load(p)
    run = launcher.run(cfg, "realtime", "local", tmp_path / "run")
    rec = load_recorded(tmp_path / "run")
    assert len(rec.rows) == run["run"]["ticks_executed"] > 0
    assert all("sample_ns" in r for r in rec.rows)  # every executed tick has the plant's sample instant
    from hil.recording.reader import read_trace

    tr = read_trace(tmp_path / "run" / "trace.mcap", topics={PLANT_INSTANTS, "/timing/firmware"})
    assert len(tr.topic(PLANT_INSTANTS)) == len(tr.topic("/timing/firmware")) == len(rec.rows)
    s, _ = twin(tmp_path / "run", None)
    t = s["twin"]
    assert t["events_unmatched"] == 0 and t["limits"]["ticks_without_plant_instants"] == 0
    assert s["torque_sequence_sha256"] == run["torque_sequence_sha256"]
    assert t["twin"]["max_error_norm"] == run["max_error_norm"]
