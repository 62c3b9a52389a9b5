"""The benchmark's SciPy baseline solves the same problem as our fit, and the optax
Adam + L-BFGS path (`rover-jax identify --method lbfgs`) works.

One short synthetic log (3 s, 1% sensor noise, `rover-jax simulate --excite` on ISO 8608
class C ground, as in test_identify.py); two parameters fitted (K_F, C_x), the rest fixed at
the truth, from the preset (40% and 32% off).
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from rover_jax.cli import main
from rover_jax.logs import read_log

from bench.identify_baseline import fit_logs_scipy, jacobian_sparsity
from identify.fit import fit_logs

TRUTH = dict(K_F=20500.0, K_R=21000.0, C_F=2050.0, C_R=4100.0, C_x=22000.0, mu=0.65)
FIT = ("K_F", "C_x")
FIXED = {k: v for k, v in TRUTH.items() if k not in FIT}
KW = dict(fit=FIT, overrides=FIXED, holdout=0.0, max_iter=30)


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("baseline") / "short.csv"
    sets = ",".join(f"{k}={v}" for k, v in TRUTH.items())
    rc = main(["simulate", "--excite", "--duration", "3", "--rate", "100",
               "--terrain", "iso8608:C,7", "--set", sets, "--noise", "0.01",
               "--seed", "5", "--out", str(path), "--quiet"])
    assert rc == 0
    return str(path)


@pytest.fixture(scope="module")
def ours(log_path):
    return fit_logs([read_log(log_path)], **KW)


def _cost(problem, x, rows):
    r = problem.residual(x[:problem.P], x[problem.P:].reshape(problem.S, -1))[rows]
    return 0.5 * float(r @ r)


def test_sparsity_pattern_covers_the_jacobian(ours):
    """The structure handed to SciPy contains every non-zero of the autodiff Jacobian
    (otherwise grouped differences would be wrong, silently)."""
    p = ours.problem
    p.continuity_weight = 1.0
    rows, free = ours.train_rows, np.arange(len(ours.x))
    _, J = p.residual_and_jacobian(ours.x[:p.P], ours.x[p.P:].reshape(p.S, -1))
    pattern = jacobian_sparsity(p, rows, free).toarray()
    assert not np.any((J[rows] != 0) & ~pattern)
    assert pattern.mean() < 0.5  # and is sparse: the point of the exercise


def test_slot_rollouts_are_the_full_problem_rows_and_their_jacobians(ours):
    """The states-only solves (identify/segment_states.py) roll out any segments from any
    start states in the slots of the compiled programs: a slot's residual must be the full
    problem's data rows of its segment, and its Jacobian, by forward differences for a few
    slots and by the tangent program for many, the autodiff columns of that segment's
    states."""
    p = ours.problem
    x = ours.x.copy()
    x[p.P + p.N * 3:p.P + p.N * 4] *= 1.01  # away from the optimum: a non-trivial residual
    theta, states = x[:p.P], x[p.P:].reshape(p.S, -1)
    r, J = p.residual_and_jacobian(theta, states)
    per = p.seg.mask[0].size
    few = np.array([3, 1, 3])  # segment 3 twice: two candidates side by side
    many = np.arange(p.S)[::-1]
    for slots in (few, many):
        r_s, J_s = p.slot_residuals(theta, states[slots], slots, jacobian=True)
        # (the tangent program's primal equals the residual program's to rounding)
        np.testing.assert_allclose(p.slot_residuals(theta, states[slots], slots), r_s,
                                   rtol=1e-9, atol=1e-9)
        for m, s in enumerate(slots):
            rows = np.arange(s * per, (s + 1) * per)
            cols = p.P + p.N * s + np.arange(p.N)
            np.testing.assert_allclose(r_s[m], r[rows], rtol=1e-10, atol=1e-10)
            J_ad = J[np.ix_(rows, cols)]
            scale = np.abs(J_ad).max(axis=0)
            assert np.all(scale > 0)
            # Forward differences: 5e-7 of a column's largest entry at worst here; a slot
            # holding the wrong segment or state would be off by O(1).
            assert np.all(np.abs(J_s[m] - J_ad).max(axis=0) <= 1e-5 * scale), (
                slots is few, np.abs(J_s[m] - J_ad).max(axis=0) / scale)


def test_the_lowered_forward_program_computes_the_predictions(ours):
    """`Problem.lower_outputs` (the benchmark compiles it afresh to time the forward model)
    is the program the fit evaluates."""
    p = ours.problem
    theta, states = ours.x[:p.P], ours.x[p.P:].reshape(p.S, -1)
    lowered, args = p.lower_outputs(theta, states)
    pred, end = lowered.compile()(*args)
    want_pred, want_end = p.predictions(theta, states)
    np.testing.assert_allclose(np.asarray(pred), want_pred, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(end), want_end, rtol=1e-12, atol=1e-12)


def test_our_optimum_is_the_optimum_of_the_fd_problem(ours):
    """SciPy (trf, grouped 2-point differences of the same compiled residual) started at
    our optimum finds nothing materially better: the two solvers share the optimum.
    Tolerance: a point whose cost is within dc of the minimum c* has its parameters within
    sqrt(2 dc) noise standard deviations (cost = c* + 0.5 sum((d theta_i / sigma_i)^2), with
    sigma_i the Gauss-Newton std our fit reports from the log's 1% noise). Allowing
    dc = 1e-6 c* (our stopping test; c* ~ 2300 here) gives 0.07 sigma_i; we allow 0.1 sigma_i.
    Measured: a finite-difference Gauss-Newton step from our optimum lowers the cost by
    4e-4 (2e-7 relative) and moves C_x by 0.02 sigma."""
    from scipy.optimize import least_squares

    p, rows = ours.problem, ours.train_rows
    p.continuity_weight = 1.0
    free = np.arange(len(ours.x))

    def fun(x):
        return p.residual(x[:p.P], x[p.P:].reshape(p.S, -1))[rows]

    c0 = _cost(p, ours.x, rows)
    out = least_squares(fun, ours.x, jac="2-point", method="trf", x_scale="jac",
                        jac_sparsity=jacobian_sparsity(p, rows, free), max_nfev=5,
                        ftol=1e-12, xtol=1e-12, gtol=1e-12)
    moved = np.abs(p.values(out.x[:p.P]) - ours.values) / ours.uncertainty.std
    print(f"\ncost {c0:.6f} -> {out.cost:.6f}; moved / std", dict(zip(FIT, moved)))
    assert c0 - out.cost <= 1e-6 * c0
    assert np.all(moved <= 0.1)


def test_scipy_baseline_runs_every_solve_of_the_fit_through_scipy(log_path, ours):
    """`fit_logs_scipy` (the benchmark's baseline, whose full run is slow) replaces every
    Levenberg-Marquardt solve of fit_logs by `least_squares`, to the end of the fit: here on
    a budget of 3 evaluations per loose-continuity stage and 8 at full weight. Every stage
    must go through SciPy at its own continuity weight, and the fit must end well below the
    cost of its start."""
    kw = {**KW, "max_iter": 3}
    base = fit_logs_scipy([read_log(log_path)], jac="sparse", final_max_nfev=8, **kw)
    assert base.finished, base.message
    weights = [w for _, w, *_ in base.stage_log]
    assert weights[:3] == [0.01, 0.1, 1.0] and weights[-1] == 1.0
    assert [c for c, *_ in base.stage_log] == list(range(1, len(base.stage_log) + 1))
    # The loose-continuity stages keep fit_logs' budget; at full weight SciPy runs to its
    # own tests or to final_max_nfev.
    nfev = [n for _, _, _, n, *_ in base.stage_log]
    assert all(0 < n <= (3 if w < 1 else 8) for w, n in zip(weights, nfev)), nfev
    assert max(n for w, n in zip(weights, nfev) if w == 1.0) > 3, nfev
    assert base.nfev == sum(nfev) and base.n_residual_evals > base.nfev  # + the differences
    p, rows = base.fit.problem, base.fit.train_rows
    p.continuity_weight = 1.0
    x0 = np.concatenate([np.zeros(p.P), p.seg.state_guess.ravel()])
    c_start, c_end = _cost(p, x0, rows), _cost(p, base.x, rows)
    print(f"\nscipy stages {base.stage_log}; cost {c_start:.1f} -> {c_end:.1f}")
    assert c_end < 0.2 * c_start
    assert np.all(np.isfinite(base.fit.uncertainty.std))  # from SciPy's own Jacobian


@pytest.mark.slow
def test_scipy_sparse_fd_reaches_our_optimum(log_path, ours):
    """This was a strict xfail: SciPy's trf with jac_sparsity had stalled short of the optimum
    from the preset (cost 2630.7 against 2329.58, C_x 21212 against 22027, 3.7 std). Since
    the two-sweep IMEX step it reaches it (cost 2329.572794 against our 2329.572785 with the
    continuation budgets of 6, 6, 10; it passes with 4, 4, 8 too), so the test holds it there.

    Tolerance: both solvers stop at a relative cost change of 1e-6. Near the optimum the
    cost is c* + 0.5 sum((d theta_i / sigma_i)^2) with c* about half the number of residual
    rows (about 2000 here), so stopping 1e-6 * c* early leaves a parameter within
    sqrt(2e-6 c*) ~ 0.06 of its noise standard deviation sigma_i (the Gauss-Newton std our
    fit reports, from the 1% noise of the log). We allow 0.25 sigma_i: far below the
    statistical error (the two fits are of one noise realisation, so they share it), far
    above what an optimiser's stopping leaves."""
    base = fit_logs_scipy([read_log(log_path)], jac="sparse", max_seconds=600, **KW)
    assert base.finished and base.fit.converged, base.message
    std = ours.uncertainty.std
    gap = np.abs(base.values - ours.values)
    rel = gap / ours.values
    print("\nours", dict(zip(FIT, ours.values)), "scipy", dict(zip(FIT, base.values)),
          "gap / std", dict(zip(FIT, gap / std)), "std / value", dict(zip(FIT, std / ours.values)),
          f"scipy {base.iterations} it, {base.njev} jac, {base.n_residual_evals} evals")
    assert np.all(gap <= 0.25 * std), (gap, std)
    assert np.all(rel < 0.01)
    p, rows = ours.problem, ours.train_rows
    p.continuity_weight = 1.0
    c_ours, c_base = _cost(p, ours.x, rows), _cost(p, base.x, rows)
    print(f"cost ours {c_ours:.6f} scipy {c_base:.6f}")
    assert abs(c_ours - c_base) <= 1e-5 * c_ours + 1e-3
    # both near the truth (1% noise): the problem solved is the intended one
    for i, n in enumerate(FIT):
        assert abs(base.values[i] / TRUTH[n] - 1) < 0.05, n


@pytest.mark.slow
def test_identify_method_lbfgs_reaches_the_levenberg_marquardt_optimum(log_path, ours,
                                                                          tmp_path, capsys):
    """`--method lbfgs` (optax Adam, then L-BFGS with zoom line search, on the gradient
    J^T r of the compiled Jacobian program, Jacobi-scaled). Slow: its 260-odd iterations
    take about a minute more than Levenberg-Marquardt's 20 on this log."""
    out = tmp_path / "lbfgs.json"
    sets = ",".join(f"{k}={v}" for k, v in FIXED.items())
    rc = main(["identify", log_path, "--method", "lbfgs", "--fit", ",".join(FIT),
               "--set", sets, "--holdout", "0", "--no-plots", "--json", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    costs = [float(c) for c in re.findall(r"iteration \d+: cost (\S+)", err)]
    stages = [i for i, line in enumerate(re.findall(r"iteration (\d+):", err)) if line == "0"]
    res = json.loads(out.read_text())["parameters"]
    print("\nlbfgs", {n: (res[n]["start"], res[n]["value"]) for n in FIT},
          "stage starts", [costs[i] for i in stages], "last", costs[-1])
    # cost lowered within the final stage (full continuity weight; earlier stages use a
    # looser weight, so their costs are not comparable)
    last_stage = costs[stages[-1]:]
    assert np.isfinite(last_stage[-1]) and last_stage[-1] < last_stage[0]
    # the same optimum as Levenberg-Marquardt's fit of the same log (`ours`): the cost to
    # 1e-4, each parameter to a tenth of its standard error
    ours.problem.continuity_weight = 1.0
    assert last_stage[-1] <= _cost(ours.problem, ours.x, ours.train_rows) * (1 + 1e-4)
    for i, n in enumerate(FIT):
        start, value = res[n]["start"], res[n]["value"]
        assert abs(value - ours.values[i]) < 0.1 * ours.uncertainty.std[i], (n, start, value)


def test_optax_then_lbfgs_solves_a_small_least_squares_problem():
    """The solver behind --method lbfgs, on a cheap problem (an exponential fit, one unknown
    held fixed), driven through its host callback as the fit drives it: it must reach the
    exact least-squares optimum (noise-free data), with and without a column scaling, and
    leave the fixed unknown alone."""
    import jax
    import jax.numpy as jnp

    from identify.solvers import optax_then_lbfgs

    t = jnp.linspace(0.0, 2.0, 40)
    y = 1.5 * jnp.exp(-0.7 * t)

    def loss(x):
        return 0.5 * jnp.sum((x[0] * jnp.exp(-x[1] * t) - y) ** 2) + 0.0 * x[2]

    vg = jax.jit(jax.value_and_grad(loss))
    free = np.array([0, 1])
    calls = []

    def value_and_grad(x):
        calls.append(x.copy())
        f, g = vg(jnp.asarray(x))
        return float(f), np.asarray(g)[free]

    x0 = np.array([1.0, 0.2, 3.0])
    for scale in (None, np.array([1e3, 1e-2])):
        out = optax_then_lbfgs(value_and_grad, x0, free, scale=scale)
        print("\n", out.x, out.cost, out.iterations, out.converged, out.message)
        assert out.cost < 1e-10 * float(loss(jnp.asarray(x0)))
        np.testing.assert_allclose(out.x[:2], [1.5, 0.7], rtol=1e-5)
        assert out.x[2] == 3.0 and all(c[2] == 3.0 for c in calls)
