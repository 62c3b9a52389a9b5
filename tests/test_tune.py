"""Gain tuning: it lowers the held-out objective, tuned gains are positive and stable, an
unstable gain set is counted as failing (never NaN), and the CLI (tune, sweep) works.

One gradient compilation (training batch 8) and one forward compilation (batch 16) serve the
whole file: the validation batch, the unstable set, the CLI runs and the 2x2x4 sweep all have
batch 16. float32 throughout (the tuner's dtype), whatever conftest sets.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rover_jax.planar import controller as C
from rover_jax import paper_params
from rover_jax.cli import UsageError, main
from tune import batch, gains_io, objective, scenarios, transforms
from tune.tuning import tune_gains

batch.enable_compilation_cache()
SC = scenarios.get_scenario("short")
P = paper_params(dtype=batch.DTYPE)


@pytest.fixture(scope="module")
def tuned():
    train = scenarios.terrain_batch(SC.terrain, 0, 8)
    val = scenarios.terrain_batch(SC.terrain, 1, 16)
    res = tune_gains(SC, P, C.paper_gains(batch.DTYPE), train, val, steps=6, learning_rate=0.15)
    return res, val


def test_tuning_lowers_validation_objective(tuned):
    res, _ = tuned
    before = objective.summarize(res.before)["objective"]
    after = objective.summarize(res.after)["objective"]
    print(f"validation mean objective {before['mean']:.4g} -> {after['mean']:.4g}, "
          f"p95 {before['p95']:.4g} -> {after['p95']:.4g}")
    # measured: 3.25 -> 0.09 (about 35x lower); ask for at least 3x
    assert after["mean"] < before["mean"] / 3
    assert after["p95"] < before["p95"]
    assert res.history["risk"][res.best_step] < res.history["risk"][0]


def test_tuned_gains_positive_and_stable(tuned):
    res, _ = tuned
    assert transforms.is_positive(res.gains)
    assert int(res.after["failed"].sum()) == 0
    assert np.all(np.isfinite(res.after["objective"]))
    # tracking held: the largest X and z_ee errors stay at the millimetre level
    assert np.max(res.after["max_error"][:, [0, 2]]) < 5e-3


def test_unstable_gains_fail_with_a_count_not_nan(tuned):
    _, val = tuned
    # huge stiffness, almost no damping: the 1 ms discrete loop blows up
    bad = C.diagonal_gains(1.0, 1.0, 1e6, 200.0, dtype=batch.DTYPE)
    m = batch.evaluate(SC, bad, P, val)
    s = objective.summarize(m)
    assert s["failures"] == 16
    assert np.all(np.isfinite(m["objective"]))
    assert np.all(m["objective"] == objective.ObjectiveConfig().failure_penalty)
    assert np.isfinite(s["objective"]["mean"])


def test_a_non_finite_rollout_spoils_only_its_own_gradient(tuned):
    """The tuner's per-rollout gradients (the gradient of the summed objectives with respect
    to per-rollout copies of the gains): a terrain of NaN heights in row 3 of the training
    batch leaves row 3 non-finite and every other row's objective and gradient bit for bit
    what they are without it (same compiled program as the tuning: batch 8)."""
    from tune.tuning import _grad_fn

    grad_fn = _grad_fn(SC, None, "diagonal", tuple(jax.local_devices()))
    theta = transforms.init(C.paper_gains(batch.DTYPE), "diagonal")
    train = scenarios.terrain_batch(SC.terrain, 0, 8)
    poisoned = dataclasses.replace(train, heights=train.heights.at[3].set(jnp.nan))
    (J, _, _), g = grad_fn(theta, P, train)
    (J_bad, _, _), g_bad = grad_fn(theta, P, poisoned)
    rows = np.array([i for i in range(8) if i != 3])
    leaves, leaves_bad = jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(g_bad)
    assert np.all(np.isfinite(np.asarray(J))) and all(np.all(np.isfinite(l)) for l in leaves)
    assert not all(np.all(np.isfinite(np.asarray(l)[3])) for l in leaves_bad)
    np.testing.assert_array_equal(np.asarray(J_bad)[rows], np.asarray(J)[rows])
    for l, lb in zip(leaves, leaves_bad):
        np.testing.assert_array_equal(np.asarray(lb)[rows], np.asarray(l)[rows])


def test_log_cholesky_transform_round_trip():
    g = C.Gains(M_des=jnp.array([[2.0, 0.3, 0], [0.3, 1.0, 0.1], [0, 0.1, 1.5]]),
                K_d=20.0 * jnp.eye(3), K_p=jnp.diag(jnp.array([100.0, 50.0, 300.0])),
                K_F=jnp.array([150.0, 250.0]))
    for mode in transforms.MODES:
        back = transforms.to_gains(transforms.init(g, mode), mode)
        ref = g if mode == "full" else C.Gains(jnp.diag(jnp.diag(g.M_des)), g.K_d, g.K_p, g.K_F)
        for f in ("M_des", "K_d", "K_p", "K_F"):
            np.testing.assert_allclose(getattr(back, f), getattr(ref, f), rtol=1e-10, atol=1e-10)
    # any theta gives positive definite gains
    theta = transforms.init(g, "full")
    theta["K_p"]["lower"] = jnp.array([-30.0, 5.0, 40.0])
    theta["K_p"]["log_diag"] = jnp.array([-3.0, 2.0, -1.0])
    assert transforms.is_positive(transforms.to_gains(theta, "full"))


def test_aggregates():
    x = np.arange(1.0, 11.0)
    a = objective.aggregate(x, failed=x > 9, level=0.8)
    assert a["mean"] == 5.5 and a["cvar"] == 9.5 and a["failures"] == 1
    assert float(objective.cvar(jnp.asarray(x), 0.8)) == 9.5
    assert np.isnan(objective.aggregate([np.nan])["mean"])


def test_gains_file_round_trip_and_errors(tmp_path):
    g = C.diagonal_gains([1.0, 2.0, 3.0], 20.0, 200.0, [100.0, 300.0])
    path = str(tmp_path / "g.json")
    gains_io.save_gains(path, g, {"note": "test"})
    back = gains_io.load_gains(path)
    for f in ("M_des", "K_d", "K_p", "K_F"):
        np.testing.assert_array_equal(getattr(back, f), getattr(g, f))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"M_des": [1, 1, 1], "K_d": [1, 1, 1], "K_p": [1, 1], "K_F": [1, 1]}))
    with pytest.raises(UsageError):
        gains_io.load_gains(str(bad))
    with pytest.raises(UsageError):
        gains_io.load_gains(str(tmp_path / "missing.json"))


def test_cli_tune_then_sweep_with_its_gains(tmp_path, capsys):
    out = tmp_path / "gains.json"
    rc = main(["tune", "--train", "8", "--val", "16", "--steps", "1", "--lr", "0.15",
               "--out", str(out), "--json", str(tmp_path / "t.json"), "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "objective" in text and "tuned" in text and "failures" in text
    assert (tmp_path / "learning_curve.png").stat().st_size > 0
    report = json.loads((tmp_path / "t.json").read_text())
    v = report["validation"]
    assert v["tuned"]["objective"]["mean"] < v["paper"]["objective"]["mean"]
    g = gains_io.load_gains(str(out))
    assert transforms.is_positive(g)
    # 2 x 2 grid x 4 terrains = one batch of 16 (shares the validation compilation)
    rc = main(["sweep", "--gains", str(out), "--x", "K_p:X=100:1000:2", "--y", "K_d:X=10:60:2",
               "--terrains", "4", "--plot", str(tmp_path / "heat.png"),
               "--json", str(tmp_path / "s.json"), "--quiet"])
    assert rc == 0
    s = json.loads((tmp_path / "s.json").read_text())
    J = np.array(s["mean_objective"])
    assert J.shape == (2, 2) and np.all(np.isfinite(J))
    assert (tmp_path / "heat.png").stat().st_size > 0


def test_cli_bad_input_exits_2(tmp_path, capsys):
    assert main(["sweep", "--x", "K_q:X=1:2:3", "--quiet"]) == 2
    assert main(["montecarlo", "--out", str(tmp_path), "--vary", "mu=0.9", "--quiet"]) == 2
    assert main(["montecarlo", "--out", str(tmp_path), "--vary", "nope=1:2", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 3 and "Traceback" not in err
