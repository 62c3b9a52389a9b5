"""tune and montecarlo take --rover four-wheel: the same batch, objective, tuning
and chunked Monte Carlo machinery as the planar rover, on the four-wheel closed loop.

One gradient compilation (training batch 4) and one forward compilation (batch 4) serve
the file; the short crab move (0.6 m x 0.4 m in 1.5 s, 2 s) on flat ground of friction scale
0.6-1, float32.
"""

import json

import numpy as np

from rover_jax.cli import main
from rover_jax.four_wheel import FOUR_WHEEL
from rover_jax.planar import PLANAR
from tune import batch, gains_io, montecarlo as MC, scenarios

batch.enable_compilation_cache()
R = FOUR_WHEEL
SC = scenarios.get_scenario("short", "four-wheel")


def test_tuning_lowers_the_held_out_objective(tmp_path):
    """Before the spin solve's bisection safeguard this failed: the loop torques chattered
    to 1e5 N m once K_F rose above about 250 and the effort term scored the integrator."""
    out = tmp_path / "gains.json"
    rc = main(["tune", "--rover", "four-wheel", "--train", "4", "--val", "4", "--steps", "4",
               "--lr", "0.07", "--out", str(out), "--json", str(tmp_path / "tune.json"),
               "--quiet"])
    assert rc == 0
    rep = json.loads((tmp_path / "tune.json").read_text())
    before = rep["validation"]["paper"]["objective"]
    after = rep["validation"]["tuned"]["objective"]
    assert {"e_X", "e_Y", "e_yaw"} <= set(rep["validation"]["tuned"])
    print(f"four-wheel validation mean objective {before['mean']:.4g} -> {after['mean']:.4g}")
    gains = gains_io.load_gains(str(out), rover="four-wheel")
    assert gains.K_F.shape == (4,) and np.all(np.asarray(gains.K_F) > 0)
    assert json.loads(out.read_text())["meta"]["rover"] == "four-wheel"
    # measured: 0.571 -> 0.512 (10% lower), no failures, no saturated periods; at lr 0.15
    # the fourth step raised K_p until one held-out ground of low friction saturated
    assert after["mean"] < before["mean"] and after["failures"] == 0


def test_planar_gains_file_is_refused_for_the_four_wheel_rover(tmp_path, capsys):
    planar = tmp_path / "planar.json"
    gains_io.save_gains(str(planar), PLANAR.tuning.paper_gains())
    rc = main(["montecarlo", "--rover", "four-wheel", "--gains", str(planar), "--n", "4",
               "--out", str(tmp_path / "mc"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "K_F" in err[0]
    assert not (tmp_path / "mc").exists() or not list((tmp_path / "mc").glob("chunk_*"))


def test_montecarlo_resumes_to_the_same_numbers(tmp_path):
    args = ["montecarlo", "--rover", "four-wheel", "--n", "8",
            "--chunk", "4", "--vary", "mu=0.5:0.9,C_y=x0.7:1.3,m=x0.9:1.1", "--seed", "5",
            "--quiet"]
    once = tmp_path / "once"
    assert main(args + ["--out", str(once), "--json", str(tmp_path / "once.json")]) == 0
    resumed = tmp_path / "resumed"
    assert main(args + ["--out", str(resumed), "--max-chunks", "1"]) == 0
    assert len(list(resumed.glob("chunk_*.npz"))) == 1
    assert main(args + ["--out", str(resumed), "--json", str(tmp_path / "resumed.json")]) == 0
    a, b = MC.load(str(once)), MC.load(str(resumed))
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    s = json.loads((tmp_path / "once.json").read_text())["summary"]
    assert s["n"] == 8 and set(s["e_rms"]) == {"X", "Y", "yaw"}
    # the samples really differ: parameters and friction vary
    assert np.ptp(a["objective"]) > 0
    assert (once / "bands.png").stat().st_size > 0
    # with the paper gains the loop torques stay bounded on every sample (no chatter): the
    # effort term, mean (T / T_max)^2, stays O(1)
    print("four-wheel Monte Carlo effort per sample", np.round(a["effort"], 3),
          "objective", np.round(a["objective"], 3), "failed", a["failed"].sum())
    assert not a["failed"].any() and np.max(a["effort"]) < 5.0
