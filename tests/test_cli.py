"""The command line: simulate's logs and metadata, replay, bad input, bench's JSON keys.

Every simulate run here uses the same shapes (50 Hz log, dt = 1 ms, flat ground), so the
jitted chunk compiles once per process and the tests stay fast.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from rover_jax.cli import main
from rover_jax.logs import PLANAR_INPUTS, PLANAR_OUTPUTS, read_log

FAST = ["--duration", "1", "--rate", "50", "--quiet"]


def _sim(tmp_path, name, *extra):
    out = str(tmp_path / name)
    assert main(["simulate", *FAST, "--out", out, *extra]) == 0
    return out


@pytest.fixture(scope="module")
def excited_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    out = str(d / "excite.csv")
    assert main(["simulate", *FAST, "--excite", "--seed", "3", "--out", out,
                 "--json", str(d / "s.json")]) == 0
    return out


@pytest.mark.parametrize("ext", [".csv", ".parquet", ".npz"])
def test_formats_round_trip_with_truth(tmp_path, ext):
    out = _sim(tmp_path, "run" + ext, "--torque", "5,15")
    log = read_log(out)
    for c in PLANAR_OUTPUTS + PLANAR_INPUTS:
        assert c in log.columns and np.all(np.isfinite(log[c]))
    assert len(log) == 51
    np.testing.assert_allclose(log.t, np.arange(51) / 50.0, rtol=0, atol=1e-12)
    assert log.meta["generator"] == "rover-jax simulate"
    assert log.meta["truth"]["K_F"] == pytest.approx(28700.0)
    assert log.meta["dt"] == 1e-3 and log.meta["rate"] == 50.0
    assert set(log.meta["noise_std"]) == set(PLANAR_OUTPUTS)
    np.testing.assert_array_equal(log["torque_f"], 5.0)
    # The first row is the static equilibrium at rest, the arm at psi0.
    assert log["x"][0] == 0.0 and log["vx"][0] == 0.0
    assert log["arm"][0] == pytest.approx(np.pi / 4)
    assert log["x"][-1] > 0.0  # positive torques drive forward


def test_replay_reproduces_outputs(tmp_path, excited_log):
    original = read_log(excited_log)
    assert original["x"][-1] > 0.0
    out = str(tmp_path / "replay.npz")
    assert main(["simulate", "--quiet", "--inputs", excited_log, "--out", out]) == 0
    replay = read_log(out)
    np.testing.assert_array_equal(replay.t, original.t)
    for c in PLANAR_INPUTS:
        np.testing.assert_array_equal(replay[c], original[c])
    for c in PLANAR_OUTPUTS:
        scale = max(1.0, float(np.max(np.abs(original[c]))))
        np.testing.assert_allclose(replay[c], original[c], rtol=0, atol=1e-8 * scale, err_msg=c)


def test_summary_json(excited_log):
    summary = json.load(open(os.path.join(os.path.dirname(excited_log), "s.json")))
    assert summary["rows"] == 51 and summary["duration_s"] == 1.0
    assert summary["max_friction_use"] < 1.0 and not summary["liftoff"]


def test_v0_starts_rolling(tmp_path):
    log = read_log(_sim(tmp_path, "v0.csv", "--v0", "1"))
    assert log["vx"][0] == 1.0
    assert log["omega_f"][0] == pytest.approx(1.0 / 0.1)
    assert log["omega_r"][0] == pytest.approx(1.0 / 0.3)
    assert log["x"][-1] == pytest.approx(1.0, rel=0.05)


def test_set_lands_in_metadata(tmp_path):
    log = read_log(_sim(tmp_path, "k.csv", "--set", "K_F=30000,C_R=2500", "--set", "mu=0.8"))
    assert log.meta["truth"]["K_F"] == 30000.0
    assert log.meta["truth"]["C_R"] == 2500.0
    assert log.meta["parameters"]["mu"] == 0.8
    assert log.meta["overrides"] == {"K_F": 30000.0, "C_R": 2500.0, "mu": 0.8}


def test_noise_std_in_metadata(tmp_path):
    clean = read_log(_sim(tmp_path, "clean.csv", "--excite"))
    noisy = read_log(_sim(tmp_path, "noisy.csv", "--excite", "--noise", "0.01", "--seed", "0"))
    for c in ("x", "pitch", "fx_r"):
        want = 0.01 * np.std(clean[c])
        assert noisy.meta["noise_std"][c] == pytest.approx(want)
        resid = noisy[c] - clean[c]
        assert 0.5 * want < np.std(resid) < 1.5 * want
    np.testing.assert_array_equal(noisy["torque_r"], clean["torque_r"])


def _write_csv(path, rows):
    with open(path, "w") as fh:
        fh.write("t,torque_f,torque_r,torque_arm,x\n")
        for r in rows:
            fh.write(",".join(str(v) for v in r) + "\n")


@pytest.mark.parametrize("case", [
    "preset", "parameter", "set_syntax", "terrain", "terrain_file", "nan_log", "time_log",
    "missing_log", "rate", "negative_duration", "negative_dt", "format", "torque",
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, case):
    out = tmp_path / "out.csv"
    nan_log, time_log = tmp_path / "nan.csv", tmp_path / "time.csv"
    _write_csv(nan_log, [(0, 1, 1, 26, 0), (0.02, 1, float("nan"), 26, 0), (0.04, 1, 1, 26, 0)])
    _write_csv(time_log, [(0, 1, 1, 26, 0), (0.02, 1, 1, 26, 0), (0.02, 1, 1, 26, 0)])
    args = {
        "preset": ["--preset", "nope"],
        "parameter": ["--set", "K_Q=1"],
        "set_syntax": ["--set", "K_F"],
        "terrain": ["--terrain", "sine:abc,2"],
        "terrain_file": ["--terrain", f"file:{tmp_path / 'none.csv'}"],
        "nan_log": ["--inputs", str(nan_log)],
        "time_log": ["--inputs", str(time_log)],
        "missing_log": ["--inputs", str(tmp_path / "missing.csv")],
        "rate": ["--rate", "300"],
        "negative_duration": ["--duration", "-1"],
        "negative_dt": ["--dt=-1e-3"],
        "format": [],
        "torque": ["--torque", "1,2,3"],
    }[case]
    target = str(tmp_path / "out.xlsx") if case == "format" else str(out)
    capsys.readouterr()
    assert main(["simulate", "--quiet", *args, "--out", target]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("rover-jax: error: ")
    assert "Traceback" not in err
    assert not os.path.exists(target)
    assert not [p for p in os.listdir(tmp_path) if p.startswith("out")]


def test_malformed_chunk_size_exits_2_with_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("ROVER_JAX_CHUNK", "off")
    target = tmp_path / "out.csv"
    capsys.readouterr()
    assert main(["simulate", "--quiet", "--duration", "0.1", "--out", str(target)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "ROVER_JAX_CHUNK" in lines[0], lines
    assert not target.exists()


def test_argparse_errors_exit_2(capsys):
    for argv in (["simulate", "--duration", "abc"], ["no-such-command"],
                 ["simulate", "--excite", "--torque", "1,2"]):
        capsys.readouterr()
        assert main(argv) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert main([]) == 2


def test_module_entry_point_bad_input(tmp_path):
    out = tmp_path / "x.csv"
    proc = subprocess.run([sys.executable, "-m", "rover_jax", "simulate", "--preset", "mars2",
                           "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rover-jax: error: ")
    assert "mars2" in lines[0]
    assert not out.exists()


def test_bench_quick_json_keys(tmp_path):
    out = tmp_path / "bench.json"
    # One batch and one dtype keep this to a single compile; the code path is --quick's.
    assert main(["bench", "--quick", "--batches", "1", "--dtypes", "float64",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert set(data) <= {"open_loop", "closed_loop", "numpy_steps_per_s", "grad_over_forward",
                         "compile_s", "identify_s"}
    assert {"open_loop", "numpy_steps_per_s", "compile_s"} <= set(data)
    assert set(data["open_loop"]) == {"float64"} and set(data["open_loop"]["float64"]) == {"1"}
    assert data["open_loop"]["float64"]["1"] > 0 and data["numpy_steps_per_s"] > 0


def test_inputs_without_arm_torque_replays_with_the_servo(tmp_path, excited_log):
    original = read_log(excited_log)
    cols = {c: v for c, v in original.columns.items() if c != "torque_arm"}
    from rover_jax.logs import write_log

    no_arm = str(tmp_path / "no_arm.csv")
    write_log(no_arm, cols, {"terrain": "flat"})
    out = str(tmp_path / "replay.csv")
    assert main(["simulate", "--quiet", "--inputs", no_arm, "--out", out]) == 0
    replay = read_log(out)
    np.testing.assert_array_equal(replay["torque_f"], original["torque_f"])
    # The servo holds the arm at psi0 (the excitation moved it), with the holding torque.
    assert np.max(np.abs(replay["arm"] - np.pi / 4)) < 0.01 < np.max(np.abs(original["arm"] - np.pi / 4))
    assert np.all(replay["torque_arm"] > 10.0)
    assert replay.meta["arm_servo"] == {"K": 2000.0, "D": 300.0}


def test_inputs_may_be_a_bare_torque_schedule(tmp_path):
    sched = tmp_path / "schedule.csv"
    t = np.arange(51) / 50.0
    sched.write_text("t,torque_f,torque_r\n" + "".join(f"{float(v)!r},5,15\n" for v in t))
    out = str(tmp_path / "run.csv")
    assert main(["simulate", "--quiet", "--inputs", str(sched), "--out", out]) == 0
    run = read_log(out)
    np.testing.assert_array_equal(run.t, t)
    np.testing.assert_array_equal(run["torque_r"], 15.0)
    # The same torques given as constants: the same run.
    ref = read_log(_sim(tmp_path, "ref.csv", "--torque", "5,15"))
    for c in PLANAR_OUTPUTS:
        np.testing.assert_allclose(run[c], ref[c], rtol=0, atol=1e-9 * max(1.0, np.max(np.abs(ref[c]))), err_msg=c)


def test_progress_lines_are_not_repeated(capsys):
    # 4 s at 50 Hz: chunks of 2 s, the third holding only the final row.
    capsys.readouterr()
    assert main(["simulate", "--duration", "4", "--rate", "50"]) == 0
    lines = capsys.readouterr().err.strip().splitlines()
    progress = [ln.split(" (")[0] for ln in lines if "simulated" in ln]
    assert progress == ["simulate: 2.0/4.0 s simulated", "simulate: 4.0/4.0 s simulated"], lines
    assert lines[-1].startswith("simulate: 201 rows, 4 s")


def test_every_bad_input_error_is_an_input_error():
    """One base class: the command line maps it to exit 2 in one place, a caller of the
    library catches every kind of bad input with it."""
    from rover_jax.errors import InputError, UsageError
    from rover_jax.extras import MissingExtra
    from rover_jax.logs import LogError
    from rover_jax.planar.params import ParameterError
    from rover_jax.terrain import TerrainSpecError, parse_terrain_spec

    for kind in (UsageError, ParameterError, LogError, TerrainSpecError, MissingExtra):
        assert issubclass(kind, InputError), kind
    with pytest.raises(InputError):
        parse_terrain_spec("no-such-terrain:1")


def test_the_compilation_cache_turned_off_makes_no_folder(tmp_path, monkeypatch):
    from rover_jax.devices import enable_compilation_cache

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ROVER_JAX_CACHE", "0")
    assert enable_compilation_cache() is None
    assert os.listdir(tmp_path) == []
    import jax

    before = (jax.config.jax_compilation_cache_dir,
              jax.config.jax_persistent_cache_min_compile_time_secs)
    where = str(tmp_path / "cache")
    monkeypatch.setenv("ROVER_JAX_CACHE", where)
    try:
        assert enable_compilation_cache() == where and os.path.isdir(where)
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
