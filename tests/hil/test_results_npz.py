"""results.save_npz (timeseries.npz written from views a chunk at a time) against np.savez: the same
members, byte for byte, for every kind of column a time series holds and the ones it falls back on."""

from __future__ import annotations

import zipfile

import numpy as np

from hil import results


def test_save_npz_writes_the_members_np_savez_writes(tmp_path, monkeypatch):
    monkeypatch.setattr(results, "NPZ_WRITE_CHUNK", 1000)  # several chunks per array, and a cut inside a row
    rng = np.random.default_rng(7)
    q = rng.normal(size=(2_345, 3))
    arrays = {"t_ns": np.arange(2_345, dtype=np.int64) * 100_000, "q": q, "u": q[:, 1], "qT": q.T,
              "flag": rng.random(77) > 0.5, "i32": rng.integers(-9, 9, (5, 4)).astype(np.int32),
              "scalar": np.asarray(3.5), "empty": np.zeros((0, 2)), "text": np.asarray(["a", "bc"]),
              "c": np.asarray([1 + 2j]), "big_endian": np.arange(5, dtype=">i8"), "list": [1.0, 2.0]}  # fmt: skip
    results.save_npz(tmp_path / "a.npz", arrays)
    np.savez(tmp_path / "b.npz", **arrays)
    with zipfile.ZipFile(tmp_path / "a.npz") as a, zipfile.ZipFile(tmp_path / "b.npz") as b:
        assert a.namelist() == b.namelist() == [k + ".npy" for k in arrays]
        for name in a.namelist():
            assert a.read(name) == b.read(name), name
    with np.load(tmp_path / "a.npz") as z:
        assert np.array_equal(z["q"], q) and np.array_equal(z["qT"], q.T)
