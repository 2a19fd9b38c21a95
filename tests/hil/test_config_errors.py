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


# --- issue 8: every bad input one line (file, key, value), exit 2, before anything runs -----------------------


def one_error_line(capsys, rc: int) -> str:
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def simulate_rc(p: Path, tmp_path: Path, *extra: str) -> int:
    return main(["simulate", str(p), "--out", str(tmp_path / "o"), *extra])


@pytest.mark.parametrize("argv", [["run", "ch5_fig5_4", "--channel", "bad/name"],
                                  ["plant", "ch5_fig5_4", "--transport", "local", "--channel", "bad/name"],
                                  ["firmware", "ch5_fig5_4", "--transport", "local", "--channel", "bad/name"]])  # fmt: skip
def test_bad_channel_name_is_one_line(capsys, argv):
    line = one_error_line(capsys, main(argv))
    assert "--channel" in line and "'bad/name'" in line and "plain name" in line


def test_bad_channel_in_the_config_is_one_line(tmp_path, capsys):
    p = write(tmp_path, mutate(load_example("ch5_fig5_4"), "bus", {"transport": "local", "channel": "a b/c"}))
    line = one_error_line(capsys, simulate_rc(p, tmp_path))
    assert str(p) in line and "bus.channel" in line and "'a b/c'" in line


def test_torque_unit_that_cannot_be_represented_is_refused_up_front(tmp_path, capsys):
    # 100 N m at 1e-30 of 100 N m per count: 1e30 counts, 101 bits: no layout field holds it (the run
    # used to fail with an OverflowError after simulating everything)
    p = write(tmp_path, mutate(load_example("ch5_fig5_4"), "actuators.torque_unit", 1e-30))
    line = one_error_line(capsys, simulate_rc(p, tmp_path))
    assert str(p) in line and "actuators.torque_unit" in line and "1e-30" in line and "101 bits" in line
    assert not (tmp_path / "o" / "summary.json").exists()


@pytest.mark.parametrize("layout,bits", [("cia402", 32), ("fd", 32), ("packed", 64)])
def test_field_width_limit_matches_the_codec(tmp_path, layout, bits):
    """The config's refusal and the codec's width rule agree: max torque counts = 1 / torque_unit here;
    2**(bits-2) counts fit the layout's widest torque field (the layout builds with it), 2**(bits-1) needs
    one bit more and is refused."""
    from hil.protocol.from_config import layout_of

    doc = mutate(load_example("ch5_fig5_4"), "bus", {"layout": layout})
    cfg = config.load(write(tmp_path, mutate(copy_of(doc), "actuators.torque_unit", 2.0 ** -(bits - 2))))
    assert max(cfg.drives.max_torque_counts) == 2 ** (bits - 2) and layout_of(cfg).torque_bits == bits
    bad = write(tmp_path, mutate(copy_of(doc), "actuators.torque_unit", 2.0 ** -(bits - 1)))
    with pytest.raises(ConfigError, match=f"needs {bits + 1} bits: more than the {bits}-bit field of bus.layout {layout}"):
        config.load(bad)


def test_torque_unit_coarser_than_the_max_torque_is_refused(tmp_path):
    p = write(tmp_path, mutate(load_example("ch5_fig5_4"), "actuators.torque_unit", 2.0))
    with pytest.raises(ConfigError, match=r"actuators.torque_unit: 2 of the rated torque per count leaves no torque step"):
        config.load(p)


def test_non_utf8_config_is_one_line(tmp_path, capsys):
    p = tmp_path / "latin1.yaml"
    p.write_bytes((EXAMPLES / "ch5_fig5_4.yaml").read_bytes().replace(b"Thesis", b"Th\xe9sis"))
    line = one_error_line(capsys, simulate_rc(p, tmp_path))
    assert str(p) in line and "not UTF-8" in line


@pytest.mark.parametrize("command", ["simulate", "run"])
def test_unwritable_out_is_one_line_before_running(tmp_path, capsys, command):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    out = blocker / "out"
    line = one_error_line(capsys, main([command, "ch5_fig5_4", "--out", str(out)]))
    assert f"--out {out}" in line and "cannot write" in line


def test_one_ns_period_is_refused_with_the_tick_count(tmp_path, capsys):
    doc = mutate(load_example("ch5_fig5_4"), "firmware.period_s", 1e-9)
    mutate(doc, "plant.substep_s", 1e-9)
    p = write(tmp_path, doc)
    line = one_error_line(capsys, simulate_rc(p, tmp_path))
    # 6 s at 1 ns: 6e9 ticks
    assert str(p) in line and "duration_s" in line and "6e+09 ticks" in line and "run.max_ticks" in line


def test_huge_duration_is_refused_with_the_tick_count(tmp_path, capsys):
    p = write(tmp_path, mutate(load_example("ch5_fig5_4"), "duration_s", 1e9))
    line = one_error_line(capsys, simulate_rc(p, tmp_path))
    assert "1e+12 ticks" in line and "run.max_ticks = 1e+07" in line


def test_run_over_the_memory_limit_is_refused_with_the_estimate(tmp_path):
    doc = mutate(load_example("ch5_fig5_4"), "duration_s", 6000.0)  # 6e6 ticks: under max_ticks
    p = write(tmp_path, doc)
    with pytest.raises(ConfigError, match=r"6e\+06 ticks and 6\.6e\+07 recorded integrator steps.*MB of logs, more than "
                                          r"run.max_log_mb = 4096"):  # fmt: skip
        config.load(p)
    # the estimate scales with what is recorded: at 1000 s (1e6 ticks, 1.1e7 integrator steps: 2.8 + 1.8 GB)
    # decimating the ground truth 100x makes it fit
    mutate(doc, "duration_s", 1000.0)
    with pytest.raises(ConfigError, match="MB of logs"):
        config.load(write(tmp_path, doc))
    mutate(doc, "plant.record_decimation", 100)
    assert config.load(write(tmp_path, doc)).ticks == 1_000_000
    # and the limits are the user's to raise
    doc = mutate(load_example("ch5_fig5_4"), "duration_s", 6000.0)
    mutate(doc, "run", {"max_log_mb": 1e6})
    assert config.load(write(tmp_path, doc)).run.max_log_mb == 1e6


def test_log_estimate_is_near_the_measured_peak():
    """The memory estimate against tracemalloc (tools/bench/bench_log_estimate.py's measurement): what the
    run holds after its loop, and the peak while the time series is built from it (what `hil simulate`
    needs at once), after a warm-up run whose one-time allocations (~9 MB: caches, compiled paths) are
    not the logs'. The logs are held and the collector run before the reading, so what is measured is the
    run's, not garbage earlier tests left. The estimate should be at or a little above the peak and above
    what is held (it refuses runs that would not fit); measured 0.93-1.31x the peak. Bounds: 0.8x-1.6x."""
    from hil import compose
    from tools.bench.bench_log_estimate import measure

    d = compose.design_of(config.load("ch5_fig5_4"))
    measure("ch5_fig5_4", 0.2, 1, d)  # warm-up
    for decimation in (1, 20):
        r = measure("ch5_fig5_4", 1.0, decimation, d)
        held, peak, est = r["held_bytes"], r["peak_bytes"], r["estimate_bytes"]
        assert held < est and 0.8 * peak < est < 1.6 * peak, (decimation, held, peak, est)


@pytest.mark.parametrize("key,value,phrase", [
    ("arm.parameters.m1", -5.0, "arm.parameters.m1: a mass must be > 0, got real -5"),
    ("arm.parameters.l1", 0.0, "arm.parameters.l1: a length must be > 0, got real 0"),
    ("arm.parameters.I1", -0.1, "arm.parameters.I1: an inertia must be > 0, got real -0.1"),
    ("arm.parameters.m2", {"real": 5.0, "nominal": 6.0, "range": [-1.0, 7.0]}, "arm.parameters.m2.range: a mass must be > 0, got range min -1"),
])  # fmt: skip
def test_non_positive_physical_parameters_are_refused(tmp_path, capsys, key, value, phrase):
    p = write(tmp_path, mutate(load_example("ch5_fig5_4"), key, value))
    line = one_error_line(capsys, simulate_rc(p, tmp_path))
    assert str(p) in line and phrase in line


def test_three_dof_parameters_are_checked_too(tmp_path):
    p = write(tmp_path, mutate(load_example("ch6_case_ii"), "arm.parameters.I2x", -0.01))
    with pytest.raises(ConfigError, match="arm.parameters.I2x: an inertia must be > 0"):
        config.load(p)


def test_indefinite_inertia_matrix_is_refused():
    """A model whose M(q) loses definiteness inside the joint range (here at |q1| > 0.5) is refused, one
    found only by sampling the range; the same model restricted to |q1| <= 0.4 passes."""
    from plant_sim.models import get_model

    class Indefinite:
        name, n = "fake", 2
        physical_names = ("m",)

        def phi_from_physical(self, p):
            return (p["m"],)

        def mass_matrix(self, phi, q):
            c = 2.0 * abs(q[0])  # eigenvalues m (1 +- c): indefinite once |q1| > 0.5
            return [[phi[0], phi[0] * c], [phi[0] * c, phi[0]]]

    params = {"m": config.Parameter(1.0, 1.0, 1.0, 1.0)}
    where = lambda key: f"x.yaml: {key}"  # noqa: E731
    with pytest.raises(ConfigError, match=r"x.yaml: arm.parameters: the inertia matrix M\(q\) of fake is not positive definite"):
        config._check_physical(Indefinite(), params, config.Limits((3.0, 3.0), (1.0, 1.0), (1.0, 1.0)), where)
    config._check_physical(Indefinite(), params, config.Limits((0.4, 0.4), (1.0, 1.0), (1.0, 1.0)), where)
    # the real models pass at their shipped parameters (and would at any positive ones: M is a sum of
    # positive masses times squared lever arms)
    for name in ("ch5_fig5_4", "ch6_case_ii"):
        cfg = config.load(name)
        config._check_physical(get_model(cfg.arm.model), dict(cfg.arm.parameters), cfg.arm.limits, where)


def test_duplicate_yaml_key_is_one_line(tmp_path, capsys):
    p = tmp_path / "dup.yaml"
    text = (EXAMPLES / "ch5_fig5_4.yaml").read_text()
    p.write_text(text.replace("duration_s: 6.0\n", "duration_s: 6.0\nduration_s: 60.0\n"))
    line = one_error_line(capsys, simulate_rc(p, tmp_path))
    assert str(p) in line and "duplicate key 'duration_s'" in line and "first given on line" in line


@pytest.mark.parametrize("transport,key", [("auto", "bogus"), ("local", "bitrate_typo"), ("virtual", "local_loopback"),
                                           ("socketcan", "rx_queue_size"), ("local", "fd")])  # fmt: skip
def test_unknown_bus_options_are_refused(tmp_path, capsys, transport, key):
    p = write(tmp_path, mutate(load_example("ch5_fig5_4"), "bus", {"transport": transport, "options": {key: 1}}))
    line = one_error_line(capsys, simulate_rc(p, tmp_path))
    assert str(p) in line and f"bus.options.{key}" in line


@pytest.mark.parametrize("transport,key,value", [("virtual", "rx_queue_size", 100), ("socketcan", "local_loopback", True),
                                                 ("local", "connect_timeout", 2.0), ("auto", "receive_own_messages", False)])  # fmt: skip
def test_options_the_transport_takes_are_accepted(tmp_path, transport, key, value):
    p = write(tmp_path, mutate(load_example("ch5_fig5_4"), "bus", {"transport": transport, "options": {key: value}}))
    assert config.load(p).bus.options == {key: value}


def test_bus_options_checked_again_once_auto_resolved(tmp_path):
    # local_loopback is a SocketCAN option: fine for `auto` until auto picks the local bus
    from hil.runtime.launcher import resolve_transport

    p = write(tmp_path, mutate(load_example("ch5_fig5_4"), "bus", {"options": {"local_loopback": True}}))
    cfg = config.load(p)
    with pytest.raises(ConfigError, match=r"bus.options.local_loopback: not an option of the local transport"):
        resolve_transport("local", cfg)


def test_period_that_is_not_whole_ns_is_refused(tmp_path, capsys):
    p = write(tmp_path, mutate(load_example("ch5_fig5_4"), "firmware.period_s", 0.0010000005))
    line = one_error_line(capsys, simulate_rc(p, tmp_path))
    assert "firmware.period_s" in line and "not a whole number of nanoseconds" in line


# the reference against arm.limits: refused, not run (the design's worst cases are taken over the limits'
# box, so a run whose reference leaves it is a run no bound speaks about; a warning would still write a
# summary whose bound_holds looks meaningful)


def copy_of(doc: dict) -> dict:
    import copy

    return copy.deepcopy(doc)


@pytest.mark.parametrize("which", ["theta", "dtheta", "ddtheta"])
def test_reference_beyond_the_joint_limits_is_refused(tmp_path, capsys, which):
    import math

    doc = load_example("ch5_fig5_4")  # joint 2: -1 - 0.5 cos(w t), w = 2 pi / 6; limits pi, 0.7, 3.0
    w = 2 * math.pi / 6.0
    # amplitudes putting exactly one quantity of joint 2 10 % beyond its limit
    amp = {"theta": 1.1 * math.pi - 1.0, "dtheta": 1.1 * 0.7 / w, "ddtheta": None}[which]
    if which == "ddtheta":
        mutate(doc, "trajectory.period_s", 2.0)  # w = pi: a w^2 = 3.3 > 3.0 with a w = 1.05 > 0.7 too ...
        mutate(doc, "arm.limits.dtheta_max", 2.0)  # ... so lift the velocity limit
        mutate(doc, "duration_s", 2.0)
        amp = 1.1 * 3.0 / math.pi**2
    mutate(doc, "trajectory.amplitude", [-0.1 if which == "ddtheta" else -0.5, -amp])
    p = write(tmp_path, doc)
    line = one_error_line(capsys, simulate_rc(p, tmp_path))
    assert str(p) in line and f"|{which}_d2|" in line and f"arm.limits.{which}_max" in line
    assert not (tmp_path / "o").exists() or not (tmp_path / "o" / "summary.json").exists()


def test_reference_limit_check_agrees_with_sampled_extrema(tmp_path):
    """Brute force: the trajectory module's own sampled extrema over the run, against the limits; a reference
    1 % inside every limit loads, 1 % outside is refused."""
    import math

    from firmware_model.trajectory import build, sampled_extrema

    doc = load_example("ch5_fig5_4")
    w = 2 * math.pi / 6.0
    for scale, ok in ((0.99, True), (1.01, False)):
        d = copy_of(doc)
        mutate(d, "trajectory.amplitude", [-0.5, -scale * 0.7 / w])
        ext = sampled_extrema(build(d["trajectory"], 2), 6.0, 1e-3)
        assert (max(ext["dq"]) <= 0.7) is ok
        if ok:
            config.load(write(tmp_path, d))
        else:
            with pytest.raises(ConfigError, match="dtheta_d2"):
                config.load(write(tmp_path, d))


def test_shipped_examples_stay_within_their_limits():
    from firmware_model.trajectory import build, sampled_extrema

    for name in config.shipped_examples():
        cfg = config.load(name[:-5])
        ext = sampled_extrema(build(dict(cfg.trajectory), cfg.n), cfg.duration_ns * 1e-9, 1e-3)
        lim = cfg.arm.limits
        for key, lk in (("q", "theta_max"), ("dq", "dtheta_max"), ("ddq", "ddtheta_max")):
            assert all(v <= m * (1 + 1e-9) for v, m in zip(ext[key], getattr(lim, lk))), (name, key)


# --- progress of long runs ------------------------------------------------------------------------------------


def test_progress_lines_follow_the_clock():
    import io

    from hil.simulate import Progress

    now = [0.0]
    s = io.StringIO()
    p = Progress(s, every_s=3.0, clock=lambda: now[0], stride=1)
    for i in range(1, 11):
        now[0] = float(i)  # one wall second per tick
        p(i, 10, i * 100, 1000)
    lines = s.getvalue().splitlines()
    assert len(lines) == 3 == p.lines  # at 3, 6, 9 s
    assert lines[0] == "hil simulate: 30 % (3e-07 of 1e-06 s simulated, 3.0 s elapsed, about 7.0 s left)"


def test_simulate_progress_on_stderr_only(tmp_path, capsys, monkeypatch):
    import functools

    import hil.cli.simulate as sim
    from hil.simulate import Progress

    monkeypatch.setattr(sim, "Progress", functools.partial(Progress, every_s=0.0, stride=100))
    p = write(tmp_path, mutate(load_example("ch5_fig5_4"), "duration_s", 0.5))
    rc = main(["simulate", str(p), "--out", str(tmp_path / "o"), "--progress", "--json"])
    cap = capsys.readouterr()
    assert rc == 0
    import json

    assert json.loads(cap.out)["samples"] == 500  # stdout: exactly the JSON document
    progress = [ln for ln in cap.err.splitlines() if ln.startswith("hil simulate: ")]
    assert len(progress) == 5 and progress[-1].startswith("hil simulate: 100 % (0.499 of 0.5 s")
    # without --progress and with stderr not a terminal (as here): no progress lines
    assert main(["simulate", str(p), "--out", str(tmp_path / "o2"), "--json"]) == 0
    assert "hil simulate: " not in capsys.readouterr().err
