"""Identification on a log unlike the example's: the front wheel spins out (mu 0.55), x is a
noisy position (1% of its std, differentiating to metres per second), no speeds, no tyre
forces, and no metadata unless a test adds it. A start at the truth must stay there, a start
at the preset must get there, and a wrong model must be called inadequate."""

from __future__ import annotations

import numpy as np
import pytest

from rover_jax.cli import main
from rover_jax.logs import Log, read_log

from identify.fit import fit_logs

TRUTH = dict(K_F=37000.0, K_R=21000.0, C_F=3700.0, C_R=2000.0, C_x=21000.0, mu=0.55)
FIT = tuple(TRUTH)
TERRAIN = "iso8608:C,11"
CHANNELS = ("x", "z", "pitch", "arm", "omega_f", "omega_r", "susp_f", "susp_r")
INPUTS = ("t", "torque_f", "torque_r", "torque_arm")


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    path = tmp_path_factory.mktemp("robust") / "clean.csv"
    sets = ",".join(f"{k}={v}" for k, v in TRUTH.items())
    assert main(["simulate", "--excite", "--duration", "4", "--terrain", TERRAIN, "--set", sets,
                 "--seed", "21", "--out", str(path), "--quiet"]) == 0
    lg = read_log(str(path))
    assert np.max(np.abs(lg.columns["omega_f"])) > 3 * np.max(np.abs(lg.columns["vx"])) / 0.1
    return lg


def _log(clean: Log, level: float, seed: int, stated: bool, noise=None) -> Log:
    rng = np.random.default_rng(seed)
    cols = {k: clean.columns[k] for k in INPUTS}
    std = {}
    for c in CHANNELS:
        std[c] = level * float(np.std(clean.columns[c]))
        n = rng.standard_normal(len(clean.t)) if noise is None else noise(rng, len(clean.t))
        cols[c] = clean.columns[c] + std[c] * n
    meta = {"terrain": TERRAIN}
    if stated:
        meta["noise_std"] = std
    return Log(columns=cols, meta=meta, path=f"noise{level}-{seed}")


def _z(res):
    """Estimation error of every parameter in standard deviations of its own interval."""
    return {n: np.log(res.values[i] / TRUTH[n]) / res.uncertainty.rel_std[i]
            for i, n in enumerate(res.names)}


def _assert_at_the_noise_level(res, clean):
    z = _z(res)
    print("\nerrors in std", {k: f"{v:+.2f}" for k, v in z.items()}, res.warnings)
    for n, v in z.items():
        assert abs(v) < 3.5, (n, v)
        assert res.uncertainty.identifiable[list(res.names).index(n)], n
    # The cost at the optimum is the noise level: every channel's residual RMS is the std of
    # the noise added to it.
    for c, r in res.rms.items():
        sigma = 0.01 * float(np.std(clean.columns[c]))
        assert 0.9 < r / sigma < 1.1, (c, r, sigma)
    assert res.converged and res.adequate, res.warnings


@pytest.fixture(scope="module")
def noisy(clean):
    return _log(clean, 0.01, 5, False)


@pytest.fixture(scope="module")
def from_truth(noisy):
    return fit_logs([noisy], fit=FIT, init=TRUTH, holdout=0.25)


def test_a_start_at_the_truth_stays_there(from_truth, clean):
    _assert_at_the_noise_level(from_truth, clean)


def test_a_start_at_the_truth_stays_there_with_the_noise_stated(clean):
    _assert_at_the_noise_level(fit_logs([_log(clean, 0.01, 5, True)], fit=FIT, init=TRUTH,
                                        holdout=0.25), clean)


def test_a_noise_free_start_at_the_truth_stays_there(clean):
    lg = Log(columns={k: clean.columns[k] for k in INPUTS + CHANNELS},
             meta={"terrain": TERRAIN}, path="clean")
    res = fit_logs([lg], fit=FIT, init=TRUTH, holdout=0.25)
    err = {n: res.values[i] / TRUTH[n] - 1.0 for i, n in enumerate(res.names)}
    print("\nrelative errors", err)
    assert max(abs(v) for v in err.values()) < 1e-4, err


def test_a_start_at_the_preset_finds_the_optimum_of_a_start_at_the_truth(noisy, from_truth):
    """The preset is 30-40% off every parameter and mu 64% (a saturated front tyre)."""
    res = fit_logs([noisy], fit=FIT, holdout=0.25)
    gap = (np.log(res.values / from_truth.values)) / from_truth.uncertainty.rel_std
    print("\ngap in std", dict(zip(res.names, np.round(gap, 3))))
    assert np.all(np.abs(gap) < 0.2), gap
    assert res.converged and res.adequate, res.warnings


def test_a_wrong_model_is_called_inadequate(clean):
    """mu held at the preset's 0.9 where the truth is 0.55: the spin-out cannot be explained,
    and the fit must say so instead of calling the misfit noise."""
    res = fit_logs([_log(clean, 0.01, 5, False)], fit=FIT[:-1], overrides={"mu": 0.9},
                   init={k: TRUTH[k] for k in FIT[:-1]}, holdout=0.25)
    print("\n", res.warnings)
    assert not res.adequate
    assert any("omega_f" in w for w in res.warnings)


def test_without_a_position_the_struts_place_the_rover_on_the_terrain(clean):
    """Without x the integrated wheel speed runs ahead of a spinning rover; the struts matched
    to the terrain (rover_jax/planar/registration.py) place it to a few centimetres once the wheels
    have spun out (before that, on little relief, the wheel speeds are the better guess and
    the fit keeps that candidate)."""
    from rover_jax.planar import params as planar_params
    from rover_jax.terrain import parse_terrain_spec

    from rover_jax.planar.registration import register

    noisy = _log(clean, 0.01, 6, False)
    noisy.columns.pop("x")
    truth = clean.columns["x"]
    matched = register(noisy, planar_params.preset("paper"), parse_terrain_spec(TERRAIN))
    R = float(planar_params.preset("paper").R_F)
    slower = np.minimum(np.abs(clean.columns["omega_f"]), np.abs(clean.columns["omega_r"])) * R
    rolled = np.concatenate([[0.0], np.cumsum(0.5 * (slower[1:] + slower[:-1])
                                              * np.diff(clean.t))])
    late = clean.t > 0.75 * clean.t[-1]
    print("\nregistered X error, last quarter: max", np.max(np.abs(matched - truth)[late]),
          "; rolled:", np.max(np.abs(rolled - truth)[late]))
    assert np.max(np.abs(rolled - truth)[late]) > 0.5  # the wheel speeds mislead here
    assert np.max(np.abs(matched - truth)[late]) < 0.08
    # A log with a position needs none.
    assert register(_log(clean, 0.01, 6, False), planar_params.preset("paper"),
                    parse_terrain_spec(TERRAIN)) is None


def test_a_segment_far_from_its_samples_starts_again_where_the_model_carries_the_one_before(
        from_truth):
    """A segment placed 0.7 m ahead with its front wheel's spin a third of the truth is
    refitted from the fitted model's end state of the segment before it, and ends as close
    to its samples as the fit left it; a segment below the threshold is left alone."""
    from identify.segment_states import chain_from_previous, segment_rms

    pb = from_truth.problem
    theta = from_truth.x[:pb.P]
    fitted = from_truth.x[pb.P:].reshape(pb.S, pb.N)
    at_fit = segment_rms(pb, theta, fitted)
    v = 5
    states = fitted.copy()
    states[v, pb.rover.identification.state_names.index("x")] += 0.7
    states[v, pb.rover.identification.state_names.index("omega_f")] *= 1.0 / 3.0
    rms = segment_rms(pb, theta, states)
    assert rms[v] > 10.0 * at_fit[v]
    out, out_rms, evaluations, changed = chain_from_previous(pb, theta, states, rms, [2, v],
                                                             threshold=2.0)
    print("\nsegment rms at the fit", at_fit[v], "moved", rms[v], "chained", out_rms[v])
    assert changed == [v] and evaluations > 0
    assert out_rms[v] < 1.05 * at_fit[v]
    np.testing.assert_allclose(out_rms[v], segment_rms(pb, theta, out)[v], rtol=1e-9)
    np.testing.assert_array_equal(out[2], states[2])


@pytest.fixture(scope="module")
def without_x(clean):
    """A fit from the truth of the log without x, its chains cut every second."""
    noisy = _log(clean, 0.01, 5, False)
    noisy.columns.pop("x")
    return fit_logs([noisy], fit=FIT, init=TRUTH, holdout=0.25, chain_seconds=1.0)


def test_without_a_position_the_log_is_tied_to_its_start(clean, without_x):
    """Without x the log starts at x = 0 of its terrain: the first segment's X is held there
    and every chain of segments is tied to the one before it in X (the links across the
    chain cuts, here every second), so no chain can slide along the ground; the held-out
    segments' X is carried on from the training part. Started at the truth, every segment
    then stays within a few centimetres of the true X, and the estimates at the noise
    level."""
    res = without_x
    pb = res.problem
    states = res.x[pb.P:].reshape(pb.S, pb.N)
    train = np.setdiff1d(np.arange(pb.S), res.validation_segments)
    assert pb.held[0, 0] and states[0, 0] == 0.0 and not pb.held[1:].any()
    _, end = pb.predictions(res.x[:pb.P], states)
    across = [k for k in train[:-1] if not pb.link_components[k].all()]
    assert len(across) >= 2 and all(pb.next_index[list(pb.valid_next).index(k)] == k + 1
                                     for k in across)
    gap = np.array([states[k + 1, 0] - end[k, 0] for k in across])
    true_x = np.interp(pb.seg.t[train, 0], clean.t, clean.columns["x"])
    print("\nX at the cuts' links", gap, "X error", states[train, 0] - true_x)
    assert np.all(np.abs(gap) < 0.01)
    assert np.all(np.abs(states[train, 0] - true_x) < 0.05)
    # The held-out segments' X is carried on from the training part by the model and held.
    val = res.validation_segments
    true_val = np.interp(pb.seg.t[val, 0], clean.t, clean.columns["x"])
    print("held-out X error", states[val, 0] - true_val)
    np.testing.assert_allclose(states[val, 0], end[val - 1, 0], rtol=0, atol=1e-9)
    assert np.all(np.abs(states[val, 0] - true_val) < 0.05)
    assert all(res.validation_rms[c] < 1.5 * res.rms[c] for c in res.rms), res.validation_rms
    z = _z(res)
    assert all(abs(v) < 3.5 for v in z.values()), z


def test_a_run_of_segments_a_bump_away_is_shifted_back(clean, without_x):
    """Every segment from the one where the rough ground begins on placed 0.15 m ahead (where
    a carry through a spin-out the model does not yet reproduce leaves them): the grid of
    shifts finds the way back, and the refitted segments end as close to their samples as
    the true states; the segments before are left alone."""
    from identify.segment_states import segment_rms, shift_unmeasured

    pb = without_x.problem
    theta = pb.theta_of([TRUTH[n] for n in pb.names])
    names = pb.rover.identification.state_names
    true = np.stack([np.interp(pb.seg.t[:, 0], clean.t, clean.columns[n]) for n in names], 1)
    at_truth = segment_rms(pb, theta, true)
    k = int(np.nonzero(true[:, 0] > 1.9)[0][0])  # ISO 8608 ground: flat below 2 m
    run = np.arange(k, pb.S)
    states = true.copy()
    states[run, 0] += 0.15
    rms = segment_rms(pb, theta, states)
    print("\nsegment rms at the truth", at_truth[run], "shifted", rms[run])
    assert np.all(rms[run] > 2.0) and np.all(at_truth[run] < 1.5)
    out, out_rms, evaluations, changed = shift_unmeasured(
        pb, theta, states, rms, np.arange(pb.S), pb.seg.unmeasured, threshold=2.0)
    print("back", out_rms[run], "X error", out[run, 0] - true[run, 0])
    assert changed == run.tolist() and evaluations > 0
    assert np.all(np.abs(out[run, 0] - true[run, 0]) < 0.02)
    assert np.all(out_rms[run] < 1.05 * at_truth[run])
    np.testing.assert_array_equal(out[:k], states[:k])
