"""`hil design`: the text fits 100 columns for every shipped example and ends with the verdict line,
which is the one in the single JSON document of --json; a failing design says which check fails
and what that means for the bound, with exit status 1."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from hil.cli import main

EXAMPLES = Path(__file__).resolve().parents[2] / "hil" / "examples"
NAMES = sorted(p.stem for p in EXAMPLES.glob("*.yaml"))
WIDTH = 100


def copy(tmp_path: Path, name: str, samples: int = 1000, **design) -> Path:
    """The shipped example with fewer worst-case samples (the layout does not depend on them) and
    `design` keys replaced."""
    doc = yaml.safe_load((EXAMPLES / f"{name}.yaml").read_text())
    doc.setdefault("design", {}).update(samples=samples, **design)
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(["design", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_every_shipped_example_is_listed():
    assert len(NAMES) >= 9 and "ch6_case_ii" in NAMES and "ch5_fig5_4" in NAMES


@pytest.mark.parametrize("name", NAMES)
def test_text_fits_100_columns_and_ends_with_the_verdict(tmp_path, capsys, name):
    rc, out, _ = run(capsys, str(copy(tmp_path, name)))
    lines = out.rstrip("\n").splitlines()
    verdict = lines[-1]
    assert verdict.startswith("design: ")
    too_wide = [ln for ln in lines[:-1] if len(ln) > WIDTH]
    assert not too_wide, too_wide
    assert ("guarantees nothing" in verdict) == (rc == 1)
    assert rc in (0, 1)


def test_failing_design_verdict_and_json(tmp_path, capsys):
    # case (ii) held to the literal Omega_p x Omega_d: g_max ~ 80, gamma > eps lam (6.44)
    p = copy(tmp_path, "ch6_case_ii", state_set="mechanical")
    rc, out, _ = run(capsys, str(p))
    assert rc == 1
    verdict = out.rstrip("\n").splitlines()[-1]
    assert verdict.startswith("design: (6.44) eps lam > gamma")
    assert "under the mechanical reading" in verdict
    assert "Theorem 6.1 guarantees nothing for eps = 0.0045" in verdict
    assert "held to eps as a target only" in verdict
    # the table shows both readings, the tube one passing
    assert "state sets, both readings (design.state_set = mechanical)" in out
    rc_j, out_j, _ = run(capsys, str(p), "--json")
    assert rc_j == 1
    doc = json.loads(out_j)  # exactly one JSON document on stdout
    v = doc["verdict"]
    assert v["text"] == verdict
    assert v["ok"] is False and v["guaranteed"] is False and v["state_set"] == "mechanical"
    assert "(6.44) eps lam > gamma" in v["failed"]
    rows = {r["quantity"]: r for r in doc["readings"]["rows"]}
    assert rows["(6.44) eps lam > gamma"] == {"quantity": "(6.44) eps lam > gamma", "mechanical": False, "tube": True}
    g = rows["g_max computed (6.28)"]
    assert g["tube"] < g["mechanical"]
    assert doc["state_set"] == "mechanical"


def test_passing_design_verdict_and_json(tmp_path, capsys):
    p = copy(tmp_path, "ch6_case_ii", state_set="tube")
    rc, out, _ = run(capsys, str(p))
    assert rc == 0
    verdict = out.rstrip("\n").splitlines()[-1]
    assert verdict.startswith("design: all ")
    assert "checks pass under the tube reading: Theorem 6.1 guarantees ||e(t)|| < eps = 0.0045" in verdict
    assert "[ok] tube conditions (proof of Theorem 6.1)" in out
    doc = json.loads(run(capsys, str(p), "--json")[1])
    assert doc["verdict"] == {"ok": True, "failed": [], "guaranteed": True, "state_set": "tube", "text": verdict}


def test_initial_error_outside_the_tube_is_named(tmp_path, capsys):
    doc = yaml.safe_load((EXAMPLES / "ch6_case_ii.yaml").read_text())
    doc["arm"]["initial_error"] = [0.01, 0.0, 0.0]  # > eps = 0.0045
    doc["design"].update(samples=1000, state_set="tube")
    p = tmp_path / "outside.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    rc, out, _ = run(capsys, str(p))
    assert rc == 1
    assert "[FAIL] tube conditions (proof of Theorem 6.1): initial error ||e(0)|| = 0.01 is not < eps" in out
    verdict = out.rstrip("\n").splitlines()[-1]
    assert verdict.startswith("design: tube conditions (proof of Theorem 6.1) fails under the tube reading")


def test_unknown_state_set_is_one_line(tmp_path, capsys):
    p = copy(tmp_path, "ch6_case_ii", state_set="ball")
    rc, _, err = run(capsys, str(p))
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "design.state_set" in lines[0] and "Traceback" not in err
