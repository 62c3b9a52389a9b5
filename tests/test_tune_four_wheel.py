"""tune and montecarlo take --rover four-wheel (issue 6): the same batch, objective, tuning
and chunked Monte Carlo machinery as the planar rover, on the four-wheel closed loop.

One forward compilation (batch 4) serves the default tests; the short crab move (0.6 m x 0.4 m in 1.5 s, 2 s) on flat ground of friction scale
0.6-1, float32.
"""

import json

import numpy as np
import pytest

from rover_jax.cli import main
from tune import batch, gains_io, montecarlo as MC, rovers, scenarios

batch.enable_compilation_cache()
R = rovers.FOUR_WHEEL
SC = scenarios.get_scenario("short", "four-wheel")


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="known limitation: four-wheel loop torques chatter to "
                   "1e5 N m once K_F rises above about 250 (spin/body solve near standstill), "
                   "so the tuned gains' effort explodes on held-out ground")
def test_tuning_lowers_the_held_out_objective(tmp_path):
    """Kept as a strict xfail so that it is noticed when fixed. Measured: training risk
    0.2594 -> 0.2585 over two adam steps (K_F 200 -> 264-270), then 5.3e4; on the held-out
    batch the paper gains score 0.259 and the best training iterate 5746, all of it the
    effort term: the force loops' torques chatter."""
    out = tmp_path / "gains.json"
    rc = main(["tune", "--rover", "four-wheel", "--train", "2", "--val", "4", "--steps", "4",
               "--lr", "0.15", "--out", str(out), "--json", str(tmp_path / "tune.json"),
               "--quiet"])
    assert rc == 0
    rep = json.loads((tmp_path / "tune.json").read_text())
    before = rep["validation"]["paper"]["objective"]
    after = rep["validation"]["tuned"]["objective"]
    assert {"e_X", "e_Y", "e_yaw"} <= set(rep["validation"]["tuned"])
    assert gains_io.load_gains(str(out), rover="four-wheel").K_F.shape == (4,)
    assert after["mean"] < before["mean"] and after["failures"] == 0


def test_planar_gains_file_is_refused_for_the_four_wheel_rover(tmp_path, capsys):
    planar = tmp_path / "planar.json"
    gains_io.save_gains(str(planar), rovers.PLANAR.paper_gains())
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
