"""A node killed before its log footer (hil.results.recover_spooled, hil.runtime.launcher Supervisor._node_logs):
its log is recovered from its spool, whole equal-length rows per group of fields appended together, and the
run's summary is written from it (run.recovered_logs, a verdict that is not ok)."""

from __future__ import annotations

import dataclasses
import json
import signal
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from realtime_testlib import run_realtime_and

from hil import config, results
from hil.errors import HilError
from hil.recording import read_trace
from hil.recording.live import FIRMWARE_SPOOL, PLANT_SPOOL
from hil.runtime import common, launcher

ROOT = Path(__file__).resolve().parents[2]
T = 1_000_000  # the fault examples' period, ns
N = 2  # joints


@pytest.fixture(autouse=True)
def _private_bus_dir(bus_dir):
    return bus_dir


# --- a spool cut by a killed writer ------------------------------------------------------------------------


_SYNC = "<sync>"  # the end of a chunk in _Recording.ops


class _Recording(results.Spool):
    """A Spool that remembers the order of its writes: (file, bytes) per append and the header text per
    header write, so that the state of its directory at any byte of the write sequence can be rebuilt."""

    def __init__(self, directory, kind):
        self.ops: list[tuple[str, bytes]] = []
        super().__init__(directory, kind)

    def _write_header(self) -> None:
        super()._write_header()
        self.ops.append((results.SPOOL_HEADER, (self.dir / results.SPOOL_HEADER).read_bytes()))

    def sync(self) -> None:
        super().sync()
        self.ops.append((_SYNC, b""))

    def append(self, name, values, dtype) -> None:
        a = np.ascontiguousarray(values, dtype=np.dtype(dtype).newbyteorder("<"))
        super().append(name, values, dtype)
        self.ops.append((f"{name}.bin", a.tobytes()))


def _cut(spool: _Recording, at: int, into: Path) -> None:
    """The spool's directory as a writer killed after `at` bytes of appended data left it: every write before
    complete, the one at `at` cut mid-way, none after; the header is the last one written (os.replace: whole)."""
    into.mkdir()
    files: dict[str, bytearray] = {}
    done = 0
    for name, data in spool.ops:
        if name in (results.SPOOL_HEADER, _SYNC):
            if name == results.SPOOL_HEADER and done <= at:
                (into / name).write_bytes(data)
            continue
        files.setdefault(name, bytearray())
        if done < at:
            files[name] += data[: at - done]
        done += len(data)
    for name, data in files.items():
        (into / name).write_bytes(bytes(data))


def _cut_point(spool: _Recording, op: int, frac: float) -> int:
    """A byte of the write sequence: within the op-th data write (every write as likely as any other, however
    short), frac of the way through it."""
    sizes = [len(d) for name, d in spool.ops if name not in (results.SPOOL_HEADER, _SYNC)]
    op %= len(sizes) + 1  # len(sizes): the end (an uncut spool)
    return sum(sizes[:op]) + (int(frac * sizes[op]) if op < len(sizes) else 0)


def _data_bytes(spool: _Recording) -> int:
    return sum(len(d) for name, d in spool.ops if name != results.SPOOL_HEADER)


def _firmware_chunks(sp: results.Spool, sizes: list[int], realtime: bool, rng: np.random.Generator) -> dict:
    """Chunks in the order FirmwareStream.flush appends them (the node's first flush is empty: it declares the
    fields); returns the whole arrays written."""
    full: dict[str, list] = {}

    def put(name, a, dtype):
        sp.append(name, a, dtype)
        full.setdefault(name, []).append(np.asarray(a, dtype=dtype).reshape((-1, N) if np.ndim(a) == 2 else -1))

    k0 = 0
    for m in [0, *sizes]:
        ks = np.arange(k0, k0 + m)
        k0 += m
        put("k", ks, np.int64)
        put("t_ns", ks * T, np.int64)
        put("pos", rng.integers(-(2**40), 2**40, (m, N)), np.int64)
        put("vel", rng.integers(-(2**20), 2**20, (m, N)), np.int64)
        put("cmd", rng.integers(-(2**31), 2**31, (m, N)), np.int64)
        if m:
            put("telemetry.e", rng.normal(size=(m, N)), float)
            put("telemetry.s", rng.normal(size=(m, N)), float)
        put("tick_k", ks, np.int64)
        put("sync_tx_mono", ks * T + 7, np.int64)
        put("lateness_ns", rng.integers(0, 10**5, m) if realtime else np.zeros(0), np.int64)
        put("computed_k", ks, np.int64)
        put("compute_lower_ns", rng.integers(1, 10**5, m), np.int64)
        put("compute_upper_ns", rng.integers(1, 10**5, (ks % 2 == 0).sum()), np.int64)
        sp.sync()
    return {name: np.concatenate(parts) for name, parts in full.items()}


def _plant_chunks(sp: results.Spool, sizes: list[int], rng: np.random.Generator) -> dict:
    full: dict[str, list] = {}

    def put(name, a, dtype):
        sp.append(name, a, dtype)
        full.setdefault(name, []).append(np.asarray(a, dtype=dtype))

    t0 = 0
    for m in [0, *sizes]:
        put("t_ns", np.arange(t0, t0 + m) * 100_000, np.int64)
        t0 += m
        put("q", rng.normal(size=(m, N)), float)
        put("dq", rng.normal(size=(m, N)), float)
        put("u", rng.normal(size=(m, N)), float)
        put("sync_rx_mono", rng.integers(0, 10**9, m // 10 + 1), np.int64)
        put("apply_mono", rng.integers(0, 10**9, m // 10), np.int64)
        sp.sync()
    return {name: np.concatenate(parts) for name, parts in full.items()}


def _is_prefix(got: np.ndarray, full: np.ndarray) -> bool:
    return got.dtype == full.dtype and got.shape[1:] == full.shape[1:] and np.array_equal(got, full[: len(got)])


def _declared(spool: _Recording, at: int) -> bool:
    """Whether the header that declares the fields (the first chunk's sync) came before byte `at`."""
    done = 0
    for i, (name, data) in enumerate(spool.ops):
        if name == results.SPOOL_HEADER and i > 0:
            return done <= at
        if name not in (results.SPOOL_HEADER, _SYNC):
            done += len(data)
    return False


def _rows_synced(sizes: list[int], spool: _Recording, at: int) -> int:
    """Samples of the chunks whose every write (and header) came before byte `at`: all must be recovered."""
    done, rows, chunks = 0, 0, iter([0, *sizes])
    for name, data in spool.ops:
        if name == _SYNC:
            if done > at:
                break
            rows += next(chunks, 0)  # (close() syncs once more)
        elif name != results.SPOOL_HEADER:
            done += len(data)
    return rows


@settings(max_examples=60, deadline=None)
@given(sizes=st.lists(st.integers(0, 7), min_size=1, max_size=5), op=st.integers(0, 10**6), frac=st.floats(0.0, 1.0),
       realtime=st.booleans(), seed=st.integers(0, 2**32 - 1))  # fmt: skip
def test_recovered_firmware_log_is_whole_equal_rows_prefix_of_what_was_written(tmp_path_factory, sizes, op, frac, realtime,
                                                                               seed):  # fmt: skip
    d = tmp_path_factory.mktemp("fw")
    sp = _Recording(d / "w", "FirmwareLog")
    full = _firmware_chunks(sp, sizes, realtime, np.random.default_rng(seed))
    sp.close()
    at = _cut_point(sp, op, frac)
    _cut(sp, at, d / "cut")
    assert _declared(sp, at)  # the declaring chunk writes no bytes: its header is always there
    F = results.recover_spooled(d / "cut", results.FirmwareLog, "realtime" if realtime else "lockstep")
    n = len(F.k)
    for name in ("k", "t_ns", "pos", "vel", "cmd"):
        assert _is_prefix(getattr(F, name), full[name]) and len(getattr(F, name)) == n, name
    for key, a in F.telemetry.items():
        assert _is_prefix(a, full[f"telemetry.{key}"]) and len(a) == n, key
    for name in ("tick_k", "sync_tx_mono", "lateness_ns", "computed_k", "compute_lower_ns", "compute_upper_ns"):
        assert _is_prefix(getattr(F, name), full[name]), name
    assert len(F.computed_k) == len(F.compute_lower_ns)
    assert len(F.compute_upper_ns) <= len(F.computed_k) and len(F.sync_tx_mono) <= len(F.tick_k)
    if realtime:
        assert len(F.tick_k) == len(F.lateness_ns)
    else:
        assert len(F.tick_k) == len(F.sync_tx_mono) and F.lateness_ns.size == 0
    # nothing a finished chunk wrote is lost; and the footer's scalars are the defaults (unknown)
    synced = _rows_synced(sizes, sp, at)
    assert n >= synced and len(F.tick_k) >= synced and len(F.computed_k) >= synced
    assert (F.overruns, F.missed_feedback, F.anomalies, F.ticks_planned) == (0, 0, {}, 0)
    if at == _data_bytes(sp):  # an uncut spool: exactly what load reads with a footer
        for name in ("k", "tick_k", "sync_tx_mono", "lateness_ns", "compute_upper_ns"):
            assert np.array_equal(getattr(F, name), full[name]), name
        assert set(F.telemetry) == ({"e", "s"} if sum(sizes) else set())


@settings(max_examples=40, deadline=None)
@given(sizes=st.lists(st.integers(0, 30), min_size=1, max_size=5), op=st.integers(0, 10**6), frac=st.floats(0.0, 1.0),
       seed=st.integers(0, 2**32 - 1))  # fmt: skip
def test_recovered_plant_log_is_whole_equal_rows_prefix_of_what_was_written(tmp_path_factory, sizes, op, frac, seed):
    d = tmp_path_factory.mktemp("pl")
    sp = _Recording(d / "w", "PlantLog")
    full = _plant_chunks(sp, sizes, np.random.default_rng(seed))
    sp.close()
    at = _cut_point(sp, op, frac)
    _cut(sp, at, d / "cut")
    if not _declared(sp, at):  # killed within its first (declaring) chunk: nothing to recover, one error
        with pytest.raises(HilError, match="the node died before its first chunk"):
            results.recover_spooled(d / "cut", results.PlantLog)
        return
    P = results.recover_spooled(d / "cut", results.PlantLog)
    n = len(P.t_ns)
    for name in ("t_ns", "q", "dq", "u", "sync_rx_mono", "apply_mono"):
        assert _is_prefix(getattr(P, name), full[name]), name
    assert len(P.q) == len(P.dq) == len(P.u) == n >= _rows_synced(sizes, sp, at)
    assert P.sample_t_ns.size == 0 and P.frames_in == 0 and P.anomalies == {}
    if at == _data_bytes(sp):
        for name in full:
            assert np.array_equal(getattr(P, name), full[name]), name


def test_a_spool_cut_mid_row_loses_exactly_the_partial_rows(tmp_path):
    sp = results.Spool(tmp_path / "s", "FirmwareLog")
    sp.append("k", np.arange(4), np.int64)
    for name in ("t_ns", "pos", "vel", "cmd"):
        sp.append(name, np.zeros((4, N) if name != "t_ns" else 4, np.int64), np.int64)
    sp.append("tick_k", np.arange(4), np.int64)
    sp.append("lateness_ns", np.arange(4), np.int64)
    sp.close()
    with (tmp_path / "s" / "vel.bin").open("r+b") as f:
        f.truncate(2 * N * 8 + 5)  # 2 whole rows of vel and 5 bytes of the third
    with (tmp_path / "s" / "lateness_ns.bin").open("r+b") as f:
        f.truncate(8 * 3 - 1)
    F = results.recover_spooled(tmp_path / "s", results.FirmwareLog, "realtime")
    assert F.k.tolist() == [0, 1] and F.vel.shape == (2, N) and F.cmd.shape == (2, N)
    assert F.tick_k.tolist() == F.lateness_ns.tolist() == [0, 1]


def test_an_unreadable_spool_is_one_error_naming_it(tmp_path):
    with pytest.raises(HilError, match="no readable FirmwareLog spool"):
        results.recover_spooled(tmp_path / "none", results.FirmwareLog)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / results.SPOOL_HEADER).write_text("{not json")
    with pytest.raises(HilError, match="bad: no readable"):
        results.recover_spooled(tmp_path / "bad", results.PlantLog)
    results.Spool(tmp_path / "plant", "PlantLog").close()
    with pytest.raises(HilError, match="expected FirmwareLog"):  # another node's spool
        results.recover_spooled(tmp_path / "plant", results.FirmwareLog)
    with pytest.raises(HilError, match=r"no field t_ns, q, dq, u \(the node died before its first chunk\)"):
        results.recover_spooled(tmp_path / "plant", results.PlantLog)


def test_footer_fields_are_the_log_fields_no_spool_holds():
    # the plant instants (one entry per tick each) are spooled: a long run's plant stays flat, and a killed
    # plant's recovered log keeps them
    assert results.footer_fields(results.PlantLog) == ["frames_in", "anomalies", "event_t_ns", "event_kind", "event_cob_id"]
    assert results.footer_fields(results.FirmwareLog) == ["ticks_planned", "overruns", "missed_feedback", "stale_feedback",
                                                          "anomalies", "event_t_ns", "event_kind", "event_cob_id",
                                                          "schedule", "timing_model"]  # fmt: skip


def test_the_supervisor_names_a_log_it_cannot_recover(tmp_path):
    cfg = config.load("examples/faults/firmware_dies_realtime.yaml")
    sp = results.Spool(tmp_path / PLANT_SPOOL, "PlantLog")
    sp.append("t_ns", np.arange(3), np.int64)
    for name in ("q", "dq", "u"):
        sp.append(name, np.ones((3, N)), float)
    sp.close()
    sup = SimpleNamespace(out=tmp_path, mode="realtime", cfg=cfg)
    P, F, recovered, lost = launcher.Supervisor._node_logs(sup)
    assert recovered == ["plant"] and P.t_ns.tolist() == [0, 1, 2] and F is None
    (line,) = lost
    assert line.startswith(f"the firmware log could not be recovered ({tmp_path / common.FIRMWARE_LOG} missing; ")
    assert "\n" not in line and FIRMWARE_SPOOL in line


# --- whole runs ---------------------------------------------------------------------------------------------


def _example(name: str, **overrides) -> config.RunConfig:
    return config.load(f"examples/faults/{name}.yaml").with_overrides(overrides)


def _assert_recovered_summary(out: Path, node: str, spool: str, kind: type) -> dict:
    """summary.json exists, names the recovered log, is not ok, and was computed from what the spool holds."""
    assert not (out / (common.FIRMWARE_LOG if node == "firmware" else common.PLANT_LOG)).exists()
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["recovered_logs"] == [node] and s["verdict"] != "ok"
    assert f"the {node} log recovered from its spool" in s["verdict_reason"]
    assert s["run"]["recovered_unknown"][node] == [f for f in results.footer_fields(kind) if f != "ticks_planned"]
    log = results.recover_spooled(out / spool, kind, s["run"]["mode"])
    if kind is results.FirmwareLog:
        assert s["run"]["ticks_executed"] == log.tick_k.size and s["samples"] == log.k.size
    # the spool's fields are the ones recovery knows (a field added to a node's spool needs its group)
    head = json.loads((out / spool / results.SPOOL_HEADER).read_text())
    spooled = {f for f in head["fields"] if not f.startswith("telemetry.")}
    assert spooled == {f.name for f in dataclasses.fields(kind)} - set(results.footer_fields(kind)) - {"telemetry"}
    summary = read_trace(out / "trace.mcap").summary()  # the trace's summary, as for any failed run
    assert summary is not None and summary["run"]["recovered_logs"] == [node]
    return s


def test_lockstep_killed_plant_has_a_summary_from_its_spool(tmp_path):
    cfg = _example("lossy_feedback", duration_s=0.2, **{"faults.inject": [{"kind": "kill", "node": "plant", "at_s": 0.05}]})
    with pytest.raises(launcher.ChildFailed, match=r"the plant process failed \(killed by SIGKILL\) \(results of what ran"):
        launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    s = _assert_recovered_summary(tmp_path / "out", "plant", PLANT_SPOOL, results.PlantLog)
    assert s["run"]["failure"] == "the plant process failed (killed by SIGKILL)"
    P = results.recover_spooled(tmp_path / "out" / PLANT_SPOOL, results.PlantLog)
    assert 0 < P.t_ns[-1] <= 51 * T  # the truth up to the plant's last flush before its death at 50 ms


def test_lockstep_killed_firmware_already_saves_its_log(tmp_path):
    # lockstep's `kill` silences the firmware on bus time and the node ends normally: its footer, no recovery
    cfg = _example("firmware_dies", duration_s=0.1, **{"faults.inject": [{"kind": "kill", "node": "firmware", "at_s": 0.05}]})
    s = launcher.run(cfg, "lockstep", "local", tmp_path / "out")
    assert (tmp_path / "out" / common.FIRMWARE_LOG).exists() and "recovered_logs" not in s["run"]


def _run_realtime(cfg: config.RunConfig, tmp_path: Path, kill_firmware_at_ns: int | None = None) -> tuple[int, str, Path]:
    """`hil run CFG --mode realtime` as a process; with kill_firmware_at_ns, SIGKILL the firmware process once
    the plant's spool reached that plant time."""
    if kill_firmware_at_ns is None:
        return run_realtime_and(cfg, tmp_path)
    return run_realtime_and(cfg, tmp_path, "firmware", signal.SIGKILL, at_ns=kill_firmware_at_ns)


_LENIENT = {"faults.watchdogs.rpdo_timeout_ms": 0, "faults.watchdogs.sync_watchdog_periods": 50}  # a loaded VM survives


@pytest.mark.realtime
def test_realtime_sigkilled_firmware_has_a_summary_from_its_spool_smoke(tmp_path):
    cfg = _example("firmware_dies_realtime", duration_s=1.5, **_LENIENT, **{"faults.inject": []})
    rc, stderr, out = _run_realtime(cfg, tmp_path, kill_firmware_at_ns=300 * T)
    assert rc == 1 and "the firmware process failed (killed by SIGKILL)" in stderr and "results of what ran" in stderr, stderr
    s = _assert_recovered_summary(out, "firmware", FIRMWARE_SPOOL, results.FirmwareLog)
    assert "killed by SIGKILL" in s["run"]["failure"] and s["run"]["ticks_planned"] == cfg.ticks
    # the ticks up to the kill (the plant had run 300 ms when it was sent; the firmware's last chunk may be lost)
    assert 290 <= s["run"]["ticks_executed"] < cfg.ticks


@pytest.mark.realtime
def test_realtime_injected_kill_has_a_summary_from_its_spool_smoke(tmp_path):
    cfg = _example("firmware_dies_realtime", duration_s=0.6, **_LENIENT,
                   **{"faults.inject": [{"kind": "kill", "node": "firmware", "at_s": 0.3}]})  # fmt: skip
    rc, stderr, out = _run_realtime(cfg, tmp_path)
    assert rc == 1 and "the firmware process failed (killed by SIGKILL)" in stderr, stderr
    s = _assert_recovered_summary(out, "firmware", FIRMWARE_SPOOL, results.FirmwareLog)
    # the node killed itself at its tick 300, after its last flush (FLUSH_NS = 5 ms of schedule time: at
    # most 5 ticks lost; ticks skipped by overruns under load are not executed, so count by tick index)
    F = results.recover_spooled(out / FIRMWARE_SPOOL, results.FirmwareLog, "realtime")
    assert s["run"]["ticks_executed"] == len(F.tick_k) and 294 <= int(F.tick_k[-1]) <= 300
