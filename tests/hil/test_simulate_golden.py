"""Golden digests of two short `hil simulate` runs: the speed work on the plant, the controllers and the
trajectory must not change a single number (bit-identity is the contract, see README).

The digests were taken with the code before any of that work (commit 054d768). They cover the torque-count
sequence (`torque_sequence_sha256`) and every array of the time series (plant ground truth at every
integrator step, firmware samples and internals), so a change of rounding anywhere on the closed loop
shows. They depend on the platform's libm (sin, cos) being the one of the development machine
(glibc, x86-64): on another libm a mismatch is not necessarily a regression.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import yaml

from hil import config as cfgmod
from hil import simulate as sim
from hil.results import timeseries, torque_digest

GOLDEN = {
    "ch5_fig5_4": ("2118b6fa05fd88c469e4cde71d2c92e353de36c540401eeb7640ba808d42d643",
                   "2d49c6d01602c2bc264962f3ff1d3f74b389717e7c64023cd95da08b6f7db55a"),
    "ch6_case_ii": ("8482a95a859c48dc2700c4634f6347d698a6ad6d11ebd94fd569d6fd50092ffc",
                    "967f01ab5354e3de97b5f42edfaacec251231c6e698ef622666c6c81dbe72bbf"),
}  # fmt: skip


def _short(name: str, duration_s: float) -> cfgmod.RunConfig:
    path = cfgmod.resolve_path(name)
    doc = yaml.safe_load(path.read_text())
    doc["duration_s"] = duration_s
    return cfgmod.from_mapping(doc, str(path))


# arrays the time series gained after the golden digests were taken (they add, they change no number)
ADDED_SINCE = ("fw_k",)


def _timeseries_digest(ts: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(k for k in ts if k not in ADDED_SINCE):
        h.update(key.encode())
        h.update(np.ascontiguousarray(ts[key]).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_short_run_is_bit_identical_to_golden(name):
    cfg = _short(name, 0.5)
    plant, fw, _design = sim.run_virtual(cfg)
    P, F = sim.logs_of(plant, fw, cfg.ticks)
    ts = timeseries(cfg, P, F)
    torque, series = GOLDEN[name]
    assert torque_digest(fw.log_cmd) == torque
    assert _timeseries_digest(ts) == series
