"""A tiny base config (Fig. 5.4 at 0.1 s, design.samples 200) next to the sweep files of a test."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

EXAMPLES = Path(__file__).resolve().parents[2] / "hil" / "examples"


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    doc = yaml.safe_load((EXAMPLES / "ch5_fig5_4.yaml").read_text())
    doc["duration_s"] = 0.1
    doc["design"]["samples"] = 200
    p = tmp_path / "tiny.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p

