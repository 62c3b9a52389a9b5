"""Experiment design (identify/design.py, `rover-jax design`): the information's gradient
against finite differences, the information against identify's own Jacobian, the plan
replayed by `simulate --inputs`, and bad input as one line with exit status 2."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identify import design as D
from identify.fit import COMMAND_DEFAULTS
from rover_jax.cli import main
from rover_jax.logs import PLANAR_OUTPUTS
from rover_jax.planar.params import preset
from rover_jax.terrain import parse_terrain_spec

jax.config.update("jax_enable_x64", True)

NAMES = ("K_F", "K_R", "C_F", "C_R", "C_x", "mu")
# A short drive from rest: three 0.5 s segments, the last held out, the first two linked.
DRIVE = D.Drive(duration=1.5, rate=100.0, dt=2e-3, torque_max=80.0, speed_max=2.0,
                slip_max=1.0, v0=0.0)


@pytest.fixture(scope="module")
def problem():
    params = preset("paper", {}, dtype=jnp.float64)
    channels = tuple(PLANAR_OUTPUTS)
    # Noise levels of the size simulate --noise 0.01 gives such a drive.
    sigma = np.array([1e-2 if c in ("x", "vx") else 1.0 if c.startswith(("fx", "fz"))
                      else 0.05 if c.startswith("omega") else 1e-4 if c.startswith("susp")
                      else 1e-3 for c in channels])
    return D.DesignProblem(params, parse_terrain_spec("flat"), DRIVE, NAMES, channels, sigma,
                           np.zeros((6, 6)), "D", COMMAND_DEFAULTS["segment_seconds"],
                           COMMAND_DEFAULTS["holdout"])


def test_the_layout_is_the_fits():
    lay = D.layout(DRIVE, 0.5, 0.2, 4.0)
    assert (lay.L, lay.S, lay.linked) == (50, 2, (True,))


def test_the_criterions_gradient_matches_finite_differences(problem):
    # Driven hard enough that the front tyre leaves its linear range (mu is determined) and,
    # braking, that the rover rolls back: from rest, reverse mode over the tangents needs the
    # rollouts' loops re-run (rover_jax/rollout.py, reuse_solved).
    x = D.initial_design() + 0.05 * np.sin(np.arange(D.design_size()))
    x[:2] = 1.5
    value, grad, (crit, over) = problem.value_and_grad(x)
    assert np.isfinite(value) and value == pytest.approx(crit - 100.0 * over)
    rng = np.random.default_rng(0)
    for direction in (np.eye(D.design_size())[0], np.eye(D.design_size())[5],
                      rng.standard_normal(D.design_size())):
        h = 1e-4 / np.linalg.norm(direction)
        up = problem.value_and_grad(x + h * direction)[0]
        down = problem.value_and_grad(x - h * direction)[0]
        fd = (up - down) / (2 * h)
        assert grad @ direction == pytest.approx(fd, rel=1e-3, abs=1e-6 * np.abs(grad).max())


def test_the_information_is_that_of_identifys_jacobian(problem, tmp_path):
    """The design's information of a drive equals the one built from identify's Problem on
    the log of that drive (its Jacobian at the true states, the states profiled out)."""
    from identify.data import build_segments
    from identify.problem import Problem
    from rover_jax.logs import Log

    design = D.initial_design()
    design[:2] = 1.5
    u = np.asarray(D.schedule(jnp.asarray(design), DRIVE))
    info = problem.assess(u)["information"]
    commands, states = jax.jit(D.simulate, static_argnames="drive")(
        problem.params, problem.terrain, jnp.asarray(u), DRIVE)
    commands, states = np.asarray(commands), np.asarray(states)
    t = DRIVE.times()
    columns = {"t": t, "torque_f": commands[:, 0], "torque_r": commands[:, 1],
               "torque_arm": commands[:, 2]}
    # The Jacobian does not read the measured values: any finite samples will do.
    columns.update({c: np.zeros(len(t)) for c in problem.channels})
    log = Log(columns=columns, meta={}, path="drive")
    seg = build_segments([log], [problem.terrain], 0.5, problem.params, problem.channels)
    S_train = problem.layout.S
    keep = np.arange(S_train)
    seg.next_segment[S_train - 1:] = -1
    p = Problem(seg, problem.params, NAMES, problem.sigma, DRIVE.substeps)
    x0 = states[::problem.layout.L][:seg.t.shape[0]]
    _, J = p.residual_and_jacobian(np.zeros(6), x0)
    R = seg.mask[0].size
    rows = np.concatenate([np.arange(S_train * R), p.data_rows() + np.arange(
        (S_train - 1) * p.N)])
    cols = np.concatenate([np.arange(6), 6 + (keep[:, None] * p.N + np.arange(p.N)).ravel()])
    Jr = J[np.ix_(rows, cols)]
    A = Jr.T @ Jr
    F = A[:6, :6] - A[:6, 6:] @ np.linalg.solve(A[6:, 6:], A[6:, :6])
    np.testing.assert_allclose(info, F, rtol=1e-6, atol=1e-9 * np.abs(F).max())


def test_the_plan_replays_under_simulate(tmp_path):
    plan, out = tmp_path / "plan.csv", tmp_path / "run.csv"
    assert main(["design", "--duration", "1.5", "--dt", "2e-3", "--iterations", "0", "--v0", "0",
                 "--out", str(plan), "--json", str(tmp_path / "d.json"), "--quiet"]) == 0
    summary = json.loads((tmp_path / "d.json").read_text())
    assert set(summary["predicted_std"]) == set(NAMES)
    assert all(v["designed"] > 0 and v["excite"] > 0 for v in summary["predicted_std"].values())
    assert main(["simulate", "--inputs", str(plan), "--dt", "2e-3", "--out",
                 str(out), "--quiet"]) == 0
    from rover_jax.logs import read_log
    p, r = read_log(str(plan), schedule=True), read_log(str(out))
    np.testing.assert_allclose(r.columns["torque_f"], p.columns["torque_f"])
    assert np.max(np.abs(r.columns["torque_f"])) <= 80.0
    assert np.std(p.columns["arm_ref"]) > 0.01
    # simulate's run of the plan is the run the design computed its information on: the
    # servo follows arm_ref as the design's rollout does.
    params = preset("paper", {}, dtype=jnp.float64)
    u = np.stack([p.columns["torque_f"], p.columns["torque_r"],
                  p.columns["arm_ref"] - float(params.psi0)], axis=1)
    _, states = jax.jit(D.simulate, static_argnames="drive")(
        params, parse_terrain_spec("flat"), jnp.asarray(u), DRIVE)
    np.testing.assert_allclose(r.columns["arm"], np.asarray(states)[:-1, 3], atol=1e-9)
    np.testing.assert_allclose(r.columns["vx"], np.asarray(states)[:-1, 4], atol=1e-9)


@pytest.mark.parametrize("argv, message", [
    (["--fit", "K_F,nope"], "no parameter nope"),
    (["--torque-max", "-1"], "--torque-max must be a positive number"),
    (["--duration", "0.6"], "too short"),
])
def test_bad_input_is_one_line_and_status_2(tmp_path, capsys, argv, message):
    assert main(["design", *argv, "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "p.csv").exists()


@pytest.mark.parametrize("content, message", [
    ({"rover": "four-wheel", "parameters": {}, "noise_std": {}}, "four-wheel rover"),
    ({"parameters": {}}, "not a fit"),
    ({"parameters": {"K_Y": {"value": 1e4}}, "noise_std": {}}, "no parameter K_Y"),
    ("[1, 2", "not JSON"),
])
def test_a_fit_of_another_rover_or_not_a_fit_is_refused(tmp_path, capsys, content, message):
    path = tmp_path / "fit.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    assert main(["design", "--from-fit", str(path), "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


@pytest.mark.slow
def test_a_designed_drive_determines_the_worst_parameter_twice_as_well(tmp_path):
    """A 10 s A-optimal drive against the --excite program of the same length and torque
    limit, same channels and noise levels: the parameter --excite determines worst has a
    predicted standard error at least 2x smaller, within the limits (about 10 min)."""
    out = tmp_path / "d.json"
    assert main(["design", "--criterion", "A", "--set",
                 "K_F=37000,K_R=21000,C_F=3700,C_R=2000,C_x=21000,mu=0.68",
                 "--out", str(tmp_path / "plan.csv"), "--json", str(out), "--quiet"]) == 0
    d = json.loads(out.read_text())
    assert d["improvement_worst"] >= 2.0
    assert d["max_speed"]["designed"] <= 1.15 * 2.0
