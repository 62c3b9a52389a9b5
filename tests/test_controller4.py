"""The four-wheel two-layer controller (rover_jax.four_wheel.controller): error dynamics of
layer 1 with the allocation on the rigid body, tracking on the four-wheel model, steering
laws, gradients of a tracking loss w.r.t. the gains."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm

from rover_jax.four_wheel import allocation as AL
from rover_jax import four_wheel as FW
from rover_jax.four_wheel import controller as FC
from rover_jax import terrain
from rover_jax import trajectories as TR
from rover_jax.planar.controller import Gains

P = FW.paper_four_wheel_params()
FLAT = terrain.flat()


def _rigid_body_run(gains, traj, x0, xd0, duration=2.0, dt=1e-3):
    """The body M x'' = Q under the controller with the allocated wheel forces realised
    exactly (no tyres: each wheel's (X_i, Y_i) acts as allocated), RK4 with the law evaluated
    continuously. Returns t (K+1,), e (K+1, 3) and the largest allocation residual."""
    M = FW.model.mass_diagonal(P)
    pos = FC.wheel_positions(P)
    limits = 0.9 * P.mu * FW.reference(P).normal_load

    def accel(t, x, xd):
        x_d, xd_d, xdd_d = TR.evaluate(traj, t)
        w = FC.body_wrench_demand(P, gains, x, xd, x_d, xd_d, xdd_d)
        a = AL.allocate(w, pos, limits)
        realised = FC.to_world(x[2], AL.body_wrench(a.force, pos))
        return realised / M, jnp.max(jnp.abs(a.residual))

    def step(carry, k):
        x, xd = carry
        t = k * dt
        a1, r1 = accel(t, x, xd)
        a2, r2 = accel(t + dt / 2, x + dt / 2 * xd, xd + dt / 2 * a1)
        a3, r3 = accel(t + dt / 2, x + dt / 2 * (xd + dt / 2 * a1), xd + dt / 2 * a2)
        a4, r4 = accel(t + dt, x + dt * (xd + dt / 2 * a2), xd + dt * a3)
        x_n = x + dt * xd + dt * dt / 6 * (a1 + a2 + a3)
        xd_n = xd + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        e = TR.evaluate(traj, t + dt)[0] - x_n
        return (x_n, xd_n), (e, jnp.max(jnp.stack([r1, r2, r3, r4])))

    K = int(round(duration / dt))
    _, (e, res) = jax.lax.scan(step, (x0, xd0), jnp.arange(K))
    e0 = TR.evaluate(traj, 0.0)[0] - x0
    return dt * np.arange(K + 1), np.vstack([np.asarray(e0), np.asarray(e)]), float(res.max())


@pytest.mark.parametrize("kind", ["paper", "coupled"])
def test_layer1_with_allocation_gives_impedance_error_dynamics(kind):
    """With the wheel forces realised exactly on the rigid body (the controller's model), the
    task error follows M_des e'' + K_d e' + K_p e = 0 (eq 60): compared with its closed-form
    solution expm(A t) (e0, e0'), for the paper's gains and for non-diagonal SPD gains."""
    if kind == "paper":
        gains = FC.paper_four_wheel_gains()
    else:
        L = jnp.array([[1.0, 0.0, 0.0], [0.3, 0.9, 0.0], [-0.2, 0.1, 1.2]])
        Lk = jnp.array([[4.0, 0.0, 0.0], [0.5, 3.5, 0.0], [0.3, -0.4, 4.2]])
        gains = Gains(M_des=L @ L.T, K_d=Lk @ Lk.T, K_p=jnp.array(
            [[220.0, 30.0, -10.0], [30.0, 180.0, 20.0], [-10.0, 20.0, 250.0]]),
            K_F=jnp.full((4,), 200.0))
    # desired: a curved motion with turning (X, Y sinusoids, yaw ramping through a quintic)
    # (sized so that every demand stays inside the friction circles, about 3 m/s^2 in all)
    traj = TR.combine(TR.sinusoid([0.0, 0.0, 0.0], [0.2, 0.15, 0.0], [0.25, 0.35, 0.0], 0.3),
                      TR.polynomial_move([0.0, 0.0, 0.0], [0.0, 0.0, 0.5], 0.2, 1.5))
    x_d0, xd_d0, _ = TR.evaluate(traj, 0.0)
    x0 = x_d0 - jnp.array([-0.004, 0.003, 0.006])  # initial errors [m, m, rad] and rates
    xd0 = xd_d0 - jnp.array([0.01, -0.005, 0.01])
    t, e, res = _rigid_body_run(gains, traj, x0, xd0)
    z0 = np.concatenate([np.asarray(x_d0 - x0), np.asarray(xd_d0 - xd0)])
    Mi = np.linalg.inv(np.asarray(gains.M_des))
    A = np.block([[np.zeros((3, 3)), np.eye(3)],
                  [-Mi @ np.asarray(gains.K_p), -Mi @ np.asarray(gains.K_d)]])
    e_exact = np.stack([(expm(A * tk) @ z0)[:3] for tk in t[::50]])
    err = np.abs(e[::50] - e_exact).max()
    assert res < 1e-9  # every demand was feasible and met exactly
    assert err < 1e-7 * np.abs(z0[:3]).max(), err
    assert np.abs(e[-1]).max() < 1e-3 * np.abs(z0[:3]).max()  # and it did converge


def test_steering_laws():
    """Eq 70 steers along the force, modulo pi nearest the previous angle, holds at zero
    force; the slip law reduces to eq 70 at standstill and steers along the wheel velocity
    plus f_perp / C_y when moving."""
    force = jnp.array([[100.0, 100.0], [-100.0, -100.0], [0.0, 0.5], [50.0, -20.0]])
    prev = jnp.array([0.0, 0.0, 0.3, 0.0])
    d = FC.steer_paper(force, prev, 1.0)
    np.testing.assert_allclose(d, [np.pi / 4, np.pi / 4, 0.3, np.arctan2(-20.0, 50.0)], atol=1e-12)
    F_x = FC.longitudinal_demand(force, d)
    np.testing.assert_allclose(F_x[:2], [100 * np.sqrt(2), -100 * np.sqrt(2)], rtol=1e-12)
    zero = jnp.zeros(4)
    d_rest = FC.steer_slip(P, force, zero, zero, jnp.array([0.5, 0.5, 0.3, -0.2]), 1.0, 12)
    np.testing.assert_allclose(np.asarray(d_rest)[[0, 1, 3]], np.asarray(d)[[0, 1, 3]], atol=1e-9)
    assert float(d_rest[2]) == 0.3  # below hold_force: held
    # moving at 1.5 m/s along 0.1 rad, a force of 50 N across it: delta = 0.1 + beta with
    # C_y beta = f_perp (linear tyre, v_eps small beside V)
    vx, vy = jnp.full(4, 1.5 * np.cos(0.1)), jnp.full(4, 1.5 * np.sin(0.1))
    f = jnp.tile(jnp.array([[-50.0 * np.sin(0.1), 50.0 * np.cos(0.1)]]), (4, 1))
    d_mv = FC.steer_slip(P, f, vx, vy, zero, 1.0, 6)
    c, s = np.cos(np.asarray(d_mv)), np.sin(np.asarray(d_mv))
    V, V_l = c * np.asarray(vx) + s * np.asarray(vy), -s * np.asarray(vx) + c * np.asarray(vy)
    beta = np.arctan2(V_l, np.sqrt(V**2 + float(P.v_eps) ** 2))
    f_perp = -np.asarray(f)[:, 0] * s + np.asarray(f)[:, 1] * c
    np.testing.assert_allclose(-float(P.C_y) * beta, f_perp, rtol=1e-10)
    np.testing.assert_allclose(d_mv, 0.1 + 50.0 / float(P.C_y), atol=2e-4)


def _spline(traj, t_end=5.0, knot_dt=0.1):
    """Any trajectory re-sampled on fixed knots, so that different manoeuvres share one
    pytree structure (and one compiled, vmapped rollout)."""
    t = np.arange(0.0, t_end + 0.5 * knot_dt, knot_dt)
    x = np.stack([np.asarray(TR.evaluate(traj, tk)[0]) for tk in t])
    return TR.sampled(t, x)


@pytest.fixture(scope="module")
def tracking_runs():
    crab = _spline(FC.crab_manoeuvre(1.5, 1.0, 0.3, 3.0))
    turn = FC.quarter_turn(radius_min=1.0, straight=0.3, t0=0.3, duration=4.5, t_end=5.0)
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), crab, turn)
    out = {}
    for law in ("slip", "paper"):
        cfg = FC.FourWheelConfig(steering=law)
        run = jax.jit(jax.vmap(lambda tr: FC.closed_loop_rollout(
            P, FC.paper_four_wheel_gains(), FLAT, tr, 5.0, 1e-3, config=cfg, record_every=10)))
        out[law] = jax.tree_util.tree_map(np.asarray, run(batch))
    return out


def _rms(res, k):
    e = res.records["x_d"][k] - res.records["x"][k]
    return np.sqrt(np.mean(e**2, axis=0))


def test_closed_loop_tracks_crab_and_turn(tracking_runs):
    """Full four-wheel model (IMEX, 1 ms control period and step, ideal force sensor),
    side-slip steering, paper gains: a 1.8 m diagonal crab move in 3 s (peak 1.1 m/s) and a
    quarter turn of 1 m minimum radius in 4.5 s (peak 1.5 m/s, 2.2 m/s^2 lateral, 73% of the
    friction the allocation may use) are tracked to RMS errors below 0.5 mm and 1 mrad
    (measured: crab 0.038 / 0.11 mm, 2e-6 rad; turn 0.24 / 0.23 mm, 0.57 mrad), with every
    wrench demand met (no friction or torque limit reached)."""
    res = tracking_runs["slip"]
    for k in range(2):
        rms = _rms(res, k)
        assert rms[0] < 5e-4 and rms[1] < 5e-4 and rms[2] < 1e-3, (k, rms)
        assert np.abs(res.records["x_d"][k][-1] - res.records["x"][k][-1]).max() < 1e-5
    st = res.stats
    assert np.all(st.infeasible == 0) and np.all(st.friction_saturations == 0)
    assert np.all(st.torque_saturations == 0)
    assert np.abs(st.max_residual).max() < 1e-8
    assert np.all(np.abs(res.records["torque"]).max(axis=(0, 1)) < np.asarray(FC.DEFAULT_T_MAX))
    # the turn needs steering: front wheels into the turn, rear wheels the other way
    delta_turn = res.records["delta"][1]
    assert delta_turn[:, 0].max() > 0.3 and delta_turn[:, 2].min() < -0.3
    # and the lateral tyre forces carry the centripetal load
    assert np.abs(res.records["lateral"][1]).max() > 100.0


def test_eq70_steering_fails_where_side_slip_matters(tracking_runs):
    """Eq 70 (wheels steered along their force, side force neglected) tracks the crab move
    while it accelerates, its force along the velocity; when the demand along the path passes
    through zero (accelerating to braking) the small lateral correction dominates, eq 70
    steers the wheels across their path and the side slip forces take over: errors of
    decimetres, friction saturated. On the turn, where the demands are mostly centripetal,
    the tracking error is more than 30 times the slip law's, the steering rate limit binds
    most of the time and the loop torques run far past any motor's."""
    slip, paper = tracking_runs["slip"], tracking_runs["paper"]
    t = paper.records["t"][0]
    e_crab = np.abs(paper.records["x_d"][0] - paper.records["x"][0])
    accelerating = t < 1.7  # the crab's demand along the path reverses at t = 1.8 s
    assert e_crab[accelerating].max() < 1e-3, e_crab[accelerating].max()
    assert e_crab.max() > 0.05
    assert paper.stats.friction_saturations[0].min() > 100
    assert _rms(paper, 1)[:2].max() > 30.0 * _rms(slip, 1)[:2].max()
    assert paper.stats.steer_rate_limited[1].min() > 1000
    assert np.abs(paper.records["torque"]).max() > 10 * max(FC.DEFAULT_T_MAX)


def test_tracking_loss_derivative_matches_finite_differences():
    """d loss / d gains through the closed loop (allocation with its implicit derivative,
    steering Newton, IMEX steps with theirs) along a random direction in log-gain space,
    against central differences (1e-6 relative; measured 3e-10). The rover rolls at 0.5 m/s
    with small errors, so no limit switches within the difference steps. Forward mode here to
    keep the compile short; reverse mode agreed to 1e-13 on the same case (tune/ uses it)."""
    tk = np.linspace(0.0, 0.4, 9)
    u = np.clip(tk / 0.3, 0.0, 1.0)
    p5 = u**3 * (10 - 15 * u + 6 * u * u)
    traj = TR.sampled(tk, np.stack([0.5 * tk + 0.002, 0.01 * p5 - 0.001, 0.005 * p5 + 0.001], 1))
    state0 = FW.initial_state(P, 0.5)

    def gains_of(theta):
        return Gains(M_des=jnp.diag(jnp.exp(theta[0:3])),
                     K_d=jnp.diag(20.0 * jnp.exp(theta[3:6])),
                     K_p=jnp.diag(200.0 * jnp.exp(theta[6:9])), K_F=200.0 * jnp.exp(theta[9:13]))

    def loss(theta):
        res = FC.closed_loop_rollout(P, gains_of(theta), FLAT, traj, 0.2, 1e-3, record=False,
                                     state0=state0)
        return FC.tracking_loss(res) * 1e6

    direction = jnp.asarray(np.random.default_rng(0).normal(size=13))
    value_and_slope = jax.jit(lambda th: jax.jvp(loss, (th,), (direction,)))
    theta = jnp.zeros(13)
    _, ad = value_and_slope(theta)
    h = 1e-4
    fd = (float(value_and_slope(theta + h * direction)[0])
          - float(value_and_slope(theta - h * direction)[0])) / (2 * h)
    assert abs(float(ad) - fd) <= 1e-6 * abs(fd), (float(ad), fd)
    assert abs(fd) > 1e-3  # the loss does depend on the gains
