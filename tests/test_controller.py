"""The two-layer controller (docs/model.md section 6): closed-loop error dynamics on the controller
model (eq 60), the Lyapunov function (eq 62), settling on the full model, gradients."""

import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.linalg import expm

from rover_jax import initial_state, paper_params, static_equilibrium
from rover_jax.planar import controller as C
from rover_jax import terrain as T
from rover_jax import trajectories as TR
from rover_jax.planar.model import State

PARAMS = paper_params()
REF = static_equilibrium(PARAMS)
FLAT = T.flat()
X0 = np.asarray(C.task(*(lambda s: (C.controller_model(PARAMS, REF, FLAT, s.q, s.qd)[0], s.q, s.qd))(
    initial_state(PARAMS)))[0])


def own_model_run(gains, traj, inverse, duration=2.0, dt=1e-3):
    """RK4 on the controller's own model H q_b'' + C + G = Gamma^T Q_act with layer 1 evaluated
    at every stage (tractions realised exactly); returns t, e, e' along the run."""
    ts = jnp.arange(int(round(duration / dt)) + 1) * dt
    e, ed = _own_model_scan(gains, traj, ts, dt, inverse)
    return np.asarray(ts), np.asarray(e), np.asarray(ed)


@partial(jax.jit, static_argnames=("inverse",))
def _own_model_scan(gains, traj, ts, dt, inverse):
    Gamma = jnp.asarray(C.GAMMA)

    def rates(t, y):
        qb, qbd = y[:4], y[4:]
        z2 = jnp.zeros(2)
        state = State(jnp.concatenate([qb, z2]), jnp.concatenate([qbd, z2]))
        x_d, xd_d, xdd_d = TR.evaluate(traj, t)
        Q_act, kin, x, xd = C.layer1(PARAMS, REF, FLAT, gains, state, x_d, xd_d, xdd_d, inverse)
        _, H, Cc, G = C.controller_model(PARAMS, REF, FLAT, state.q, state.qd)
        qbdd = jnp.linalg.solve(H, Gamma.T @ Q_act - Cc - G)
        return jnp.concatenate([qbd, qbdd]), (x_d - x, xd_d - xd)

    def step(y, t):
        k1, err = rates(t, y)
        k2, _ = rates(t + dt / 2, y + dt / 2 * k1)
        k3, _ = rates(t + dt / 2, y + dt / 2 * k2)
        k4, _ = rates(t + dt, y + dt * k3)
        return y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), err

    y0 = jnp.concatenate([jnp.zeros(3), jnp.array([float(PARAMS.psi0)]), jnp.zeros(4)])
    _, (e, ed) = jax.lax.scan(step, y0, ts)
    return e, ed


def analytic_error(gains, e0, ed0, ts):
    """Solution of M_des e'' + K_d e' + K_p e = 0 (eq 60)."""
    Minv = np.linalg.inv(np.asarray(gains.M_des))
    A = np.block([[np.zeros((3, 3)), np.eye(3)],
                  [-Minv @ np.asarray(gains.K_p), -Minv @ np.asarray(gains.K_d)]])
    y0 = np.concatenate([e0, ed0])
    return np.stack([np.asarray(expm(jnp.asarray(A * t))) @ y0 for t in ts])


# Desired motion with an initial error in every task coordinate (so the error dynamics are
# exercised) plus moves in all three while the error decays.
OWN_TRAJ = TR.combine(TR.constant(X0 + np.array([0.05, 0.01, 0.03])),
                      TR.polynomial_move([0, 0, 0], [0.5, -0.02, 0.1], 0.2, 1.5))
NONDIAG = C.Gains(M_des=jnp.array([[1.0, 0.1, 0.0], [0.1, 1.2, 0.05], [0.0, 0.05, 0.8]]),
                  K_d=jnp.array([[20.0, 2.0, 0.0], [2.0, 15.0, 1.0], [0.0, 1.0, 25.0]]),
                  K_p=jnp.array([[200.0, 10.0, 0.0], [10.0, 150.0, 5.0], [0.0, 5.0, 300.0]]),
                  K_F=jnp.array([200.0, 200.0]))


@pytest.mark.parametrize("gains", [C.paper_gains(), NONDIAG], ids=["paper", "non-diagonal"])
def test_error_dynamics_on_controller_model(gains):
    ts, e, ed = own_model_run(gains, OWN_TRAJ, "consistent")
    ref = analytic_error(gains, e[0], ed[0], ts[::50])
    dev = np.abs(e[::50] - ref[:, :3]).max() / np.abs(e[0]).max()
    assert dev < 1e-6, dev
    # eq 62: V = 1/2 e'^T M e' + 1/2 e^T K_p e never increases (V' = -e'^T K_d e').
    V = np.array([float(C.lyapunov(gains, jnp.asarray(a), jnp.asarray(b))) for a, b in zip(e, ed)])
    assert np.all(np.diff(V) <= 1e-9 * V[0]), np.diff(V).max()
    assert V[-1] < 1e-3 * V[0]


def test_paper_pseudo_inverse_is_only_approximate():
    """Eq 53's J# ignores that Z is passive: on the same run eq 60 is off by a visible amount
    (documented in docs/controller.md); the consistent inverse is exact (test above)."""
    gains = C.paper_gains()
    ts, e, ed = own_model_run(gains, OWN_TRAJ, "paper")
    ref = analytic_error(gains, e[0], ed[0], ts[::50])
    dev = np.abs(e[::50] - ref[:, :3]).max() / np.abs(e[0]).max()
    print(f"paper J#: max deviation from eq 60 = {dev:.3g} of the initial error")
    assert dev > 1e-3


def settling_time(t, err, band):
    """First time after which |err| <= band for good (0 if always inside)."""
    outside = np.nonzero(np.abs(err) > band)[0]
    return 0.0 if outside.size == 0 else float(t[min(outside[-1] + 1, len(t) - 1)])


_full_run = jax.jit(lambda g, traj: C.closed_loop_rollout(PARAMS, g, FLAT, traj, 3.0, 1e-3,
                                                         record_every=5))


def _errors(traj):
    res = _full_run(C.paper_gains(), traj)
    rec = jax.tree_util.tree_map(np.asarray, res.records)
    return res, rec["t"], rec["x_d"] - rec["x"]


def test_full_model_settles_paper_gains():
    """Tyres, suspension, force loop; paper gains; flat ground. X moves 1 m in 2 s and the end
    effector starts 3 cm below its target; pitch held at its static value."""
    traj = TR.combine(TR.constant(X0 + np.array([0.0, 0.0, 0.03])),
                      TR.polynomial_move([0, 0, 0], [1.0, 0.0, 0.0], [0.2, 0.0, 0.0], [2.0, 1.0, 1.0]))
    t0 = time.perf_counter()
    res, t, e = _errors(traj)
    ts_X = settling_time(t, e[:, 0], 0.02 * 1.0)
    ts_z = settling_time(t, e[:, 2], 0.02 * 0.03)
    ts_X_fine = settling_time(t, e[:, 0], 1e-3)
    print(f"settling (2%): X {ts_X:.3f} s (1 mm band: {ts_X_fine:.3f} s), z_ee {ts_z:.3f} s; "
          f"final errors {e[-1]}; max |e_theta| {np.abs(e[:, 1]).max():.4f} rad; "
          f"cond(B) {float(res.stats.cond_min):.0f}..{float(res.stats.cond_max):.3g}; "
          f"{time.perf_counter() - t0:.1f} s")
    assert np.all(np.isfinite(e))
    assert ts_X < 0.5 and ts_X_fine < 2.8 and abs(e[-1, 0]) < 5e-4
    assert ts_z < 1.0 and abs(e[-1, 2]) < 5e-4
    assert float(res.stats.friction_saturations.sum()) == 0
    assert float(res.stats.torque_saturations.sum()) == 0


def test_full_model_pitch_not_realised():
    """The paper's Fig 9 claim fails: B is near singular on level ground (cond > 100 all along),
    the tractions cannot give a pitch moment independent of the X force, so a 0.02 rad pitch
    change is not realised; the pitch demand the controller keeps making biases X and z_ee
    (it assumes the pitch acceleration it asks for happens), by millimetres."""
    traj = TR.combine(TR.constant(X0 + np.array([0.0, 0.0, 0.03])),
                      TR.polynomial_move([0, 0, 0], [1.0, 0.02, 0.0], [0.2, 0.5, 0.0], [2.0, 0.5, 1.0]))
    res, t, e = _errors(traj)
    print(f"pitch demand 0.02 rad: final errors {e[-1]}; cond(B) "
          f"{float(res.stats.cond_min):.0f}..{float(res.stats.cond_max):.3g}")
    assert float(res.stats.cond_min) > 100
    assert abs(e[-1, 1]) > 0.75 * 0.02
    assert abs(e[-1, 0]) < 5e-3 and abs(e[-1, 2]) < 5e-3


def test_gradients_match_finite_differences():
    # Smooth, far from every limit (the loss is smooth there): a 2 mm initial X error, 5 mm
    # of z_ee, small moves.
    traj = TR.combine(TR.constant(X0 + np.array([0.002, 0.0, 0.005])),
                      TR.polynomial_move([0, 0, 0], [0.02, 0.001, 0.02], 0.0, 0.3))
    weights = (1.0, 100.0, 10.0)

    def loss(g):
        return C.tracking_loss(C.closed_loop_rollout(PARAMS, g, FLAT, traj, 0.1, 1e-3,
                                                     record=False), weights)

    g0 = C.paper_gains()
    grad = jax.jit(jax.grad(loss))(g0)
    f = jax.jit(loss)
    rng = np.random.default_rng(0)
    for name in ("M_des", "K_d", "K_p", "K_F"):
        leaf = getattr(g0, name)
        d = rng.normal(size=leaf.shape)
        d = d + d.T if d.ndim == 2 else d
        h = 1e-4 * float(jnp.max(jnp.abs(leaf)))
        plus = g0.__class__(**{**g0.__dict__, name: leaf + h * d})
        minus = g0.__class__(**{**g0.__dict__, name: leaf - h * d})
        fd = (float(f(plus)) - float(f(minus))) / (2 * h)
        ad = float(jnp.sum(getattr(grad, name) * d))
        assert abs(fd - ad) <= 1e-5 * abs(fd) + 1e-14, (name, fd, ad)


def test_trajectory_derivatives():
    traj = TR.combine(TR.polynomial_move([0, 0, 1], [2, 0.03, 1.2], [0.5, 1.0, 0.2], [3, 0.5, 1]),
                      TR.sinusoid(0.0, [0.1, 0.01, 0.02], [0.5, 1.0, 2.0], [0.0, 0.3, 1.0]),
                      TR.sampled(np.linspace(0, 4, 9), np.sin(np.linspace(0, 4, 9))[:, None]
                                 * np.array([1.0, 0.1, 0.2])))
    x = lambda t: TR.evaluate(traj, t)[0]
    ts = jnp.array([0.3, 0.9, 1.25, 2.7, 3.9])
    _, xd, xdd = jax.jit(jax.vmap(lambda t: TR.evaluate(traj, t)))(ts)
    np.testing.assert_allclose(xd, jax.jit(jax.vmap(jax.jacfwd(x)))(ts), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(xdd, jax.jit(jax.vmap(jax.jacfwd(jax.jacfwd(x))))(ts),
                               rtol=1e-9, atol=1e-9)
    step = TR.smoothed_step([0, 0, 0], [1, 1, 1], 1.0, 0.2)
    assert float(TR.evaluate(step, 0.89)[0][0]) == 0.0 and float(TR.evaluate(step, 1.11)[0][0]) == 1.0


def test_estimator_loop_chatters():
    """Eq 35-36 closed once per 1 ms period: the discrete loop has gain K_F/R (2000 front,
    667 rear) per period, far above 1, so it is unstable and the torques bang between the
    limits (documented; the ideal continuous sensor is the default)."""
    traj = TR.combine(TR.constant(X0), TR.polynomial_move([0, 0, 0], [0.5, 0, 0], 0.0, 1.0))
    cfg = C.ControllerConfig(sensor="estimator", T_max=jnp.array([150.0, 450.0]))
    res = jax.jit(lambda g: C.closed_loop_rollout(PARAMS, g, FLAT, traj, 0.1, 1e-3, config=cfg))(
        C.paper_gains())
    assert float(res.stats.torque_saturations.min()) > 0.8 * 100


@pytest.mark.parametrize("n", [3, 4])
def test_solve_small_pivots_and_its_gradient_equals_lapack_solve(n):
    """solve_small equals LAPACK's solve on systems that need row swaps (zero and tiny
    leading pivots, float64), for vector and matrix right-hand sides, and its gradient
    equals that of jnp.linalg.solve."""
    rng = np.random.default_rng(n)
    for k in range(20):
        A = rng.normal(size=(n, n))
        A[0, 0] = 0.0 if k % 2 else 1e-12  # forces a swap at the first column
        A[1, 1] = 0.0
        b = rng.normal(size=(n,))
        Aj, bj = jnp.asarray(A), jnp.asarray(b)
        np.testing.assert_allclose(C.solve_small(Aj, bj), np.linalg.solve(A, b),
                                   rtol=1e-9, atol=1e-9)
        loss = lambda A_, b_, f: jnp.sum(jnp.sin(f(A_, b_)))
        got = jax.grad(loss, argnums=(0, 1))(Aj, bj, C.solve_small)
        want = jax.grad(loss, argnums=(0, 1))(Aj, bj, jnp.linalg.solve)
        for g, w in zip(got, want):
            np.testing.assert_allclose(g, w, rtol=1e-7, atol=1e-9)
    B = jnp.asarray(rng.normal(size=(n, 2)))
    np.testing.assert_allclose(C.solve_small(Aj, B), np.linalg.solve(A, np.asarray(B)),
                               rtol=1e-9, atol=1e-9)


def test_structured_inverses_equal_the_eliminations():
    """`structured_inverses` (closed form for this task's Jacobian) equals the pivoted
    eliminations it replaces, [J; H_Z]^-1 and (Gamma J^T)^-1 Gamma, and so does their
    derivative, over states with the arm in every quadrant and on a sine terrain."""
    terrain = T.sine(0.05, 2.0)
    rng = np.random.default_rng(3)
    Gamma = jnp.asarray(C.GAMMA)

    def both(q, qd):
        kin, H, _, _ = C.controller_model(PARAMS, REF, terrain, q, qd)
        _, J, _ = C.task(kin, q, qd)
        P, p = C.generalised_inverse(J, H, "consistent")
        general = (P, p, C.solve_small(C.mm(Gamma, J.T), Gamma))
        return general, C.structured_inverses(J, H)

    for _ in range(6):
        q = jnp.asarray([rng.uniform(-1, 1), rng.uniform(-0.02, 0.02), rng.uniform(-0.2, 0.2),
                         rng.uniform(-3.0, 3.0), 0.0, 0.0])
        qd = jnp.asarray(rng.normal(size=6))
        general, structured = both(q, qd)
        assert float(jnp.max(jnp.abs(structured[0]))) > 0.5
        for a, b in zip(general, structured):
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
        dq = jnp.asarray(rng.normal(size=6))
        t_general = jax.jvp(lambda x: both(x, qd)[0], (q,), (dq,))[1]
        t_structured = jax.jvp(lambda x: both(x, qd)[1], (q,), (dq,))[1]
        for a, b in zip(t_general, t_structured):
            np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-10)
