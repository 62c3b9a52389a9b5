"""Parameter samples from an identification (tune.posterior, `--from-fit`): the samples have
the fit's mean and covariance in its own space (to sampling error), stay positive, do not
depend on which other samples are drawn, and bad fits are one line and exit status 2."""

import json

import numpy as np
import pytest

from rover_jax import paper_params
from rover_jax.cli import main
from rover_jax.errors import UsageError
from tune import batch
from tune.montecarlo import sample_params
from tune.posterior import load_fit

# A fit as `rover-jax identify --json` writes it: three physical parameters in log space,
# strongly correlated, and a sensor offset (linear) that the closed loop has no use for.
NAMES = ["K_F", "C_F", "mu", "offset:pitch_rate"]
SPACE = ["log", "log", "log", "linear"]
MEAN = [np.log(30000.0), np.log(3000.0), np.log(0.7), 0.002]
STD = np.array([0.15, 0.2, 0.1, 0.001])
CORR = np.array([[1.0, 0.8, -0.3, 0.1], [0.8, 1.0, -0.2, 0.0], [-0.3, -0.2, 1.0, 0.0],
                 [0.1, 0.0, 0.0, 1.0]])
COV = CORR * np.outer(STD, STD)


def _fit_file(tmp_path, rover="planar", names=NAMES, matrix=COV.tolist(), name="fit.json"):
    path = tmp_path / name
    path.write_text(json.dumps({"rover": rover, "parameters": {}, "covariance": {
        "names": names, "space": SPACE, "mean": MEAN, "matrix": matrix}}))
    return str(path)


def test_samples_have_the_fits_mean_and_covariance(tmp_path):
    post = load_fit(_fit_file(tmp_path))
    assert post.names == ("K_F", "C_F", "mu")  # the sensor offset is marginalised out
    n = 4000
    draws = post.draw(seed=3, indices=range(n))
    x = np.log(np.stack([draws[k] for k in post.names], axis=1))
    assert np.all(np.isfinite(x))  # every sample positive
    se = STD[:3] / np.sqrt(n)
    np.testing.assert_array_less(np.abs(x.mean(axis=0) - MEAN[:3]), 4 * se)
    # sample covariance: within 4 standard errors of each entry (var(s_ij) ~ (S_ii S_jj +
    # S_ij^2) / n for a Gaussian)
    S = np.cov(x, rowvar=False)
    C = COV[:3, :3]
    tol = 4 * np.sqrt((np.outer(np.diag(C), np.diag(C)) + C ** 2) / n)
    np.testing.assert_array_less(np.abs(S - C), tol)
    # --inflate widens every standard deviation by its factor, correlations kept
    wide = load_fit(_fit_file(tmp_path), inflate=3.0).draw(seed=3, indices=range(n))
    xw = np.log(np.stack([wide[k] for k in post.names], axis=1))
    np.testing.assert_allclose(xw - MEAN[:3], 3.0 * (x - MEAN[:3]), rtol=1e-12, atol=1e-12)


def test_a_sample_depends_on_its_seed_and_index_alone(tmp_path):
    post = load_fit(_fit_file(tmp_path))
    every = post.draw(seed=5, indices=range(10))
    some = post.draw(seed=5, indices=[7, 2])
    for k in post.names:
        np.testing.assert_array_equal(some[k], every[k][[7, 2]])
    other = post.draw(seed=6, indices=[7, 2])
    assert not np.array_equal(other["K_F"], some["K_F"])
    # In a parameter batch the fitted ones are drawn, the rest stay nominal, --vary adds its
    # own (from its own stream: the posterior's draws do not move with it)
    P = paper_params(dtype=batch.DTYPE)
    p = sample_params(P, {"m0": ("abs", 550.0, 650.0)}, 5, [7, 2], posterior=post)
    np.testing.assert_allclose(np.asarray(p.K_F), some["K_F"], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(p.R_F), np.full(2, np.float32(P.R_F)))
    assert np.all((550 <= np.asarray(p.m0)) & (np.asarray(p.m0) <= 650))


def test_fits_it_cannot_draw_from_are_refused(tmp_path):
    with pytest.raises(UsageError, match="four-wheel"):
        load_fit(_fit_file(tmp_path, rover="four-wheel"))
    with pytest.raises(UsageError, match="no parameter K_Q"):
        load_fit(_fit_file(tmp_path, names=["K_Q"] + NAMES[1:]))
    undetermined = COV.copy().tolist()
    undetermined[1] = [None] * 4
    for row in undetermined:
        row[1] = None
    with pytest.raises(UsageError, match="did not determine C_F"):
        load_fit(_fit_file(tmp_path, matrix=undetermined))
    # ... unless --vary gives its range: then it is left out of the posterior
    assert load_fit(_fit_file(tmp_path, matrix=undetermined), varied=("C_F",)).names == (
        "K_F", "mu")
    (tmp_path / "other.json").write_text(json.dumps({"parameters": {}}))
    with pytest.raises(UsageError, match="not a fit"):
        load_fit(str(tmp_path / "other.json"))


def test_the_command_line_refuses_a_fit_of_another_rover(tmp_path, capsys):
    fit = _fit_file(tmp_path, rover="four-wheel")
    status = main(["montecarlo", "--n", "4", "--out", str(tmp_path / "mc"), "--from-fit", fit])
    err = capsys.readouterr().err
    assert status == 2 and len(err.strip().splitlines()) == 1 and "four-wheel" in err
    assert not (tmp_path / "mc").exists()
    status = main(["montecarlo", "--n", "4", "--out", str(tmp_path / "mc"), "--inflate", "2"])
    assert status == 2 and "--inflate goes with --from-fit" in capsys.readouterr().err


def test_montecarlo_from_a_fit_says_which_parameters_came_from_it(tmp_path):
    fit = _fit_file(tmp_path)
    out, js = tmp_path / "mc", tmp_path / "mc.json"
    assert main(["montecarlo", "--n", "8", "--chunk", "8", "--duration", "0.4", "--quiet",
                 "--from-fit", fit, "--vary", "m0=550:650", "--out", str(out), "--json",
                 str(js)]) == 0
    s = json.loads(js.read_text())
    assert s["parameters"] == {"from_fit": ["K_F", "C_F", "mu"], "fit": fit, "inflate": 1.0,
                               "varied": ["m0"]}
    assert s["summary"]["n"] == 8
    settings = json.loads((out / "manifest.json").read_text())["settings"]
    assert settings["posterior"]["names"] == ["K_F", "C_F", "mu"]
    # the nominal set the samples scatter about is the fit's estimate
    assert settings["params"]["K_F"] == pytest.approx(30000.0, rel=1e-6)


def test_sweep_from_a_fit_pairs_terrains_with_samples(tmp_path):
    js = tmp_path / "sweep.json"
    assert main(["sweep", "--x", "K_p:X=100:1000:2", "--terrains", "2", "--duration", "0.4",
                 "--quiet", "--no-plots", "--from-fit", _fit_file(tmp_path), "--json",
                 str(js)]) == 0
    s = json.loads(js.read_text())
    assert s["parameters"]["from_fit"] == ["K_F", "C_F", "mu"]
    assert len(s["mean_objective"]) == 2 and all(np.isfinite(s["mean_objective"]))


# Wide enough for the rover's spread to matter: every strut and tyre parameter 30-40% (log
# std), friction 20%, with correlations.
WIDE_NAMES = ["K_F", "K_R", "C_F", "C_R", "C_x", "mu"]
WIDE_STD = np.array([0.3, 0.3, 0.35, 0.35, 0.4, 0.2])


def test_tuning_over_the_posterior_beats_tuning_for_its_estimate(tmp_path):
    corr = np.eye(6)
    corr[0, 1] = corr[1, 0] = 0.5
    corr[2, 3] = corr[3, 2] = 0.4
    corr[4, 5] = corr[5, 4] = -0.3
    fit = tmp_path / "wide.json"
    fit.write_text(json.dumps({"rover": "planar", "parameters": {}, "covariance": {
        "names": WIDE_NAMES, "space": ["log"] * 6,
        "mean": np.log([28700.0, 28700.0, 2870.0, 2870.0, 15000.0, 0.9]).tolist(),
        "matrix": (corr * np.outer(WIDE_STD, WIDE_STD)).tolist()}}))
    js = tmp_path / "tune.json"
    assert main(["tune", "--from-fit", str(fit), "--train", "4", "--val", "8", "--steps", "6",
                 "--duration", "1", "--quiet", "--no-plots", "--out",
                 str(tmp_path / "g" / "gains.json"), "--json", str(js)]) == 0
    out = json.loads(js.read_text())
    val = out["validation"]
    assert set(val) == {"paper", "point-estimate", "tuned"}
    # On held-out samples of the posterior and held-out terrains the gains tuned over the
    # posterior have the lower tail: p95 and CVaR below those tuned for the estimate alone.
    p95 = {k: v["objective"]["p95"] for k, v in val.items()}
    assert p95["tuned"] < p95["point-estimate"] < p95["paper"], p95
    assert val["tuned"]["objective"]["cvar"] < val["point-estimate"]["objective"]["cvar"]
    assert out["point_estimate_gains"]["K_p"] != out["gains"]["K_p"]
    assert out["gains"]["meta"]["parameters"]["from_fit"] == WIDE_NAMES
