"""What a first-time user meets: --help with defaults, commands without the optional
dependencies (matplotlib, pyarrow), an installed package.

Absence is simulated in a subprocess: `sys.modules[name] = None` makes every import of that
module fail, as it fails where the extra is not installed; the subprocess then runs the
command line. Every run here is tiny (a fraction of a second simulated)."""

import json
import os
import subprocess
import sys
import sysconfig
import textwrap

import numpy as np
import pytest

from rover_jax.cli import main

WITHOUT = textwrap.dedent("""
    import sys
    for name in sys.argv[1].split(","):
        sys.modules[name] = None
    {setup}
    from rover_jax.cli import main
    sys.exit(main(sys.argv[2:]))
""")


def _run_without(modules, argv, cwd, setup=""):
    script = WITHOUT.format(setup=textwrap.dedent(setup).replace("\n", "\n    "))
    return subprocess.run([sys.executable, "-c", script, ",".join(modules), *argv], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def _one_line(stderr: str, fragment: str) -> str:
    lines = [ln for ln in stderr.splitlines() if fragment in ln]
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr, stderr
    return lines[0]


# ------------------------------------------------------------------------------ --help


@pytest.mark.parametrize("command, option, default", [
    ("simulate", "--dt", "1e-3"), ("simulate", "--seed", "0"), ("simulate", "--preset", "paper"),
    ("identify", "--segment", "0.5"), ("identify", "--max-iter", "30"),
    ("tune", "--steps", "10"), ("tune", "--lr", "0.1"), ("tune", "--out", "gains.json"),
    ("sweep", "--terrains", "4"), ("montecarlo", "--n", "256"), ("montecarlo", "--chunk", "256"),
    ("reproduce", "--duration", "10.0"), ("reproduce", "--out", "reproduce_out"),
    ("bench", "--dtypes", "both"),
])
def test_help_shows_defaults(capsys, command, option, default):
    assert main([command, "--help"]) == 0
    lines = capsys.readouterr().out.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(f"  {option} "))
    end = next((i for i in range(start + 1, len(lines))
                if not lines[i].startswith(" " * 4) or not lines[i].strip()), len(lines))
    entry = " ".join(" ".join(lines[start:end]).split())  # argparse wraps lines
    assert f"(default: {default}" in entry, entry


def test_help_texts(capsys):
    assert main(["identify", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "95% intervals" in text and "%%" not in text
    assert "iterations" in text.split("--max-iter N", 2)[2].split(" --")[0]
    for command in ("sweep", "montecarlo"):
        assert main([command, "--help"]) == 0
        usage, _, rest = capsys.readouterr().out.partition("\n\n")
        assert not rest.startswith("options:"), f"{command} has no description"
    assert main(["sweep", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for coord in ("X", "theta", "z_ee", "front", "rear", "both", "yaw", "fl", "rr"):
        assert f" {coord}," in text or f" {coord};" in text or f"({coord}," in text, coord


def test_sweep_names_the_coordinates_it_knows(capsys):
    assert main(["sweep", "--x", "K_p:pitch=1:2:2", "--quiet"]) == 2
    err = _one_line(capsys.readouterr().err, "error")
    assert "unknown coordinate 'pitch'" in err and "X, theta, z_ee" in err


def test_sweep_table_columns_line_up():
    from tune.report import sweep_table
    from tune.sweep import parse_axis

    axes = [parse_axis("K_p:X=100:1000:2"), parse_axis("K_d:X=5:60:3")]
    J = np.array([[0.5, 0.25, 0.125], [1.5, 2.5, 1e4]])
    F = np.array([[0, 0, 0], [0, 0, 4]])
    lines = sweep_table(axes, J, F).splitlines()
    assert "K_d[0]" in lines[0] and "K_d[0]=" not in "".join(lines)
    header, rows = lines[1].split(), [ln.split() for ln in lines[2:]]
    assert header == ["K_p[0]", "5", "17.32", "60"]
    assert rows == [["100", "0.5", "0.25", "0.125"], ["1000", "1.5", "2.5", "1e+04", "F4"]]
    # Each value ends in the column of its header.
    for j, y in enumerate(header[1:], 1):
        end = lines[1].index(y) + len(y)
        for ln, row in zip(lines[2:], rows):
            assert ln.index(row[j], end - len(row[j]) - 1) + len(row[j]) == end


# ------------------------------------------------------------------------------ extras


def test_simulate_plot_without_matplotlib_stops_before_the_run(tmp_path):
    r = _run_without(["matplotlib"], ["simulate", "--duration", "0.2", "--rate", "50",
                                      "--out", "run.csv", "--plot", "run.png"], tmp_path)
    assert r.returncode == 2
    line = _one_line(r.stderr, "matplotlib")
    assert line.startswith("rover-jax: error: --plot needs matplotlib") and "rover-jax[plot]" in line
    assert r.stderr.strip() == line  # nothing simulated, no progress
    assert os.listdir(tmp_path) == []


def test_parquet_without_pyarrow_stops_before_the_run(tmp_path):
    r = _run_without(["pyarrow"], ["simulate", "--duration", "0.2", "--rate", "50",
                                   "--out", "run.parquet"], tmp_path)
    assert r.returncode == 2
    line = _one_line(r.stderr, "pyarrow")
    assert "rover-jax[parquet]" in line and r.stderr.strip() == line
    assert os.listdir(tmp_path) == []


def test_identify_figures_without_matplotlib(tmp_path):
    # A fit is ~45 s; what identify does with its result is checked on the parts it calls.
    setup = """
        from rover_jax import extras
        from identify import report
        try:
            report.figures(None, "figs")
        except extras.MissingExtra as err:
            print("RAISED", err)
        print("WANTED", extras.figures_wanted(False), extras.figures_wanted(True))
        sys.exit(0)
    """
    r = _run_without(["matplotlib"], [], tmp_path, setup)
    assert r.returncode == 0, r.stderr
    assert "RAISED identify's figures needs matplotlib" in r.stdout
    assert "WANTED False False" in r.stdout
    line = _one_line(r.stderr, "matplotlib")
    assert line == "matplotlib is not installed: figures skipped (pip install 'rover-jax[plot]')"
    assert not (tmp_path / "figs").exists()


def test_montecarlo_without_matplotlib_writes_results_and_resumes(tmp_path):
    args = ["montecarlo", "--n", "2", "--chunk", "1", "--duration", "0.1", "--out", "mc",
            "--json", "mc.json"]
    r = _run_without(["matplotlib"], args + ["--max-chunks", "1"], tmp_path)
    assert r.returncode == 0, r.stderr
    _one_line(r.stderr, "figures skipped")
    assert "rerun to resume" in r.stdout
    r = _run_without(["matplotlib"], args, tmp_path)
    assert r.returncode == 0, r.stderr
    _one_line(r.stderr, "figures skipped")
    assert _one_line(r.stderr, "resumed") == "resumed from 1 finished chunk(s) of 2 in mc"
    assert _one_line(r.stderr, "wrote") == "wrote mc.json"
    summary = json.loads((tmp_path / "mc.json").read_text())["summary"]
    assert summary["n"] == 2 and np.isfinite(summary["objective"]["mean"])
    assert sorted(os.listdir(tmp_path / "mc")) == ["chunk_00000.npz", "chunk_00001.npz",
                                                   "manifest.json"]


def test_tune_without_matplotlib_writes_gains_and_tables(tmp_path):
    # The tuning itself (a gradient compile of half a minute) is replaced by a stand-in
    # result; what is checked is what the command does with a result and no matplotlib.
    setup = """
        import types
        import numpy as np
        from tune import gains_io, tuning

        def fake(scenario, params, gains0, train, val, **kw):
            m = lambda j: {"objective": np.array(j), "failed": np.zeros(2, bool),
                           "lifted": np.zeros(2, bool),
                           **{k: np.array(j) / 10 for k in ("e_X", "e_theta", "e_z", "effort",
                                                            "saturation", "liftoff")}}
            return types.SimpleNamespace(before=m([2.0, 4.0]), after=m([1.0, 1.0]),
                                         gains=gains0, best_step=1,
                                         history={"step": [0, 1], "risk": [3.0, 1.0]})

        tuning.tune_gains = fake
    """
    r = _run_without(["matplotlib"], ["tune", "--train", "2", "--val", "2", "--steps", "1",
                                      "--out", "g/gains.json"], tmp_path, setup)
    assert r.returncode == 0, r.stderr
    _one_line(r.stderr, "figures skipped")
    wrote = _one_line(r.stderr, "wrote")
    assert "learning_curve" not in wrote and "g/gains.json" in wrote
    assert "validation mean objective 3 -> 1 (66.7% lower)" in r.stdout
    assert sorted(os.listdir(tmp_path / "g")) == ["gains.json", "table.json", "table.txt"]
    assert json.loads((tmp_path / "g" / "gains.json").read_text())["K_F"] == [200.0, 200.0]


# ------------------------------------------------------------------------------ installed


@pytest.mark.skipif(os.environ.get("ROVER_JAX_EXPECT_INSTALLED") != "1",
                    reason="set by CI, which tests the installed wheel")
def test_tests_run_against_the_installed_package():
    import bench
    import identify
    import rover_jax
    import tune

    site = os.path.realpath(sysconfig.get_paths()["purelib"])
    for module in (rover_jax, identify, tune, bench):
        assert os.path.realpath(module.__file__).startswith(site + os.sep), module.__file__


def test_package_data_is_installed():
    from importlib import resources

    import rover_jax.four_wheel  # a subpackage: the wheel once left it out

    root = resources.files("rover_jax")
    assert (root / "py.typed").is_file()
    assert (root / "data" / "example_log.csv").is_file()
    meta = json.loads((root / "data" / "example_log.csv.meta.json").read_text())
    assert meta["truth"]["K_F"] == pytest.approx(37000.0)
    assert rover_jax.four_wheel.paper_four_wheel_params().m > 0
