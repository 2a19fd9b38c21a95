"""Bad configs give one line naming the file and the key, exit status 2, no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from hil import config
from hil.cli import main
from hil.errors import ConfigError

EXAMPLES = Path(__file__).resolve().parents[2] / "hil" / "examples"


def load_example(name: str) -> dict:
    return yaml.safe_load((EXAMPLES / f"{name}.yaml").read_text())


def write(tmp_path: Path, doc: dict) -> Path:
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def mutate(doc: dict, path: str, value=None, delete: bool = False) -> dict:
    node = doc
    parts = path.split(".")
    for part in parts[:-1]:
        node = node[part]
    if delete:
        del node[parts[-1]]
    else:
        node[parts[-1]] = value
    return doc


CASES = [
    # (example, key path, value or DELETE, expected key named in the message, expected phrase)
    ("ch5_fig5_4", "firmware.bogus", 1, "firmware.bogus", "unknown key"),
    ("ch5_fig5_4", "plant.integrator", "rk45", "plant.integrator", "expected one of"),
    ("ch5_fig5_4", "duration_s", "six", "duration_s", "expected a number"),
    ("ch5_fig5_4", "firmware.period_s", -1.0, "firmware.period_s", "must be > 0"),
    ("ch5_fig5_4", "firmware.w", None, "firmware.w", "missing required field"),
    ("ch5_fig5_4", "arm.parameters.m2", {"real": 8.0, "nominal": 6.0, "range": [5.0, 7.0]}, "arm.parameters.m2.real", "outside range"),
    ("ch5_fig5_4", "arm.parameters.m9", 1.0, "arm.parameters.m9", "unknown parameter"),
    ("ch5_fig5_4", "trajectory.offset", [0.0], "trajectory.offset", "expected 2 values"),
    ("ch5_fig5_4", "sensors.encoder_counts_per_rev", 1.5, "sensors.encoder_counts_per_rev", "positive integer"),
    ("ch5_fig5_4", "firmware.omega_d", 0.03, "firmware.omega_d", "eps_min"),
    ("ch6_case_ii", "firmware.upper_period_s", 0.0077, "firmware.upper_period_s", "not a whole multiple"),
    ("ch6_case_ii", "firmware.eps", None, "firmware.eps", "missing required field"),
]


@pytest.mark.parametrize("example,key,value,named,phrase", CASES, ids=[c[1] + "=" + str(c[2])[:12] for c in CASES])
def test_bad_config_is_one_line_naming_file_and_key(tmp_path, capsys, example, key, value, named, phrase):
    doc = load_example(example)
    mutate(doc, key, value, delete=value is None)
    p = write(tmp_path, doc)
    rc = main(["design", str(p)]) if phrase == "eps_min" else main(["simulate", str(p), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert str(p) in lines[0] and named in lines[0] and phrase in lines[0], lines[0]
    assert "Traceback" not in err


def test_yaml_syntax_error_names_line(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("name: x\narm: [1, 2\n")
    with pytest.raises(ConfigError, match=r"broken.yaml:\d+:\d+: YAML syntax error"):
        config.load(p)


def test_missing_file_is_one_line(capsys):
    assert main(["simulate", "/nonexistent/cfg.yaml"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such file" in err


def test_cli_subprocess_has_no_traceback(tmp_path):
    doc = mutate(load_example("ch5_fig5_4"), "plant.substep_s", "fast")
    p = write(tmp_path, doc)
    r = subprocess.run([sys.executable, "-m", "hil", "simulate", str(p)], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "plant.substep_s" in r.stderr


def test_shipped_examples_resolve_by_name():
    for name in config.shipped_examples():
        cfg = config.load(name[:-5])
        assert cfg.n in (2, 3)


def test_times_are_integer_ns():
    cfg = config.load("ch6_case_ii")
    assert cfg.lower_period_ns == 500_000 and cfg.upper_ratio == 16 and cfg.plant.substep_ns == 100_000
    assert isinstance(cfg.duration_ns, int)
