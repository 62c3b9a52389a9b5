"""The four-wheel (general motion) rover: physics invariants, closed-form cornering, gradients,
batching and the integrator's order (docs/model.md section 9)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rover_jax import ParameterError, parse_terrain_spec, rollout, uniform_inputs
from rover_jax import four_wheel as fw
from rover_jax.four_wheel import model

FLAT = parse_terrain_spec("flat")
P = fw.paper_four_wheel_params()


def _command(torques, steer):
    return jnp.concatenate([jnp.asarray(torques, float), jnp.asarray(steer, float)])


# --------------------------------------------------------------------------------------------
# Parameters


def test_preset_validation_and_names():
    assert float(P.m) == 640.0 and float(P.I_z) == pytest.approx(326.4)
    assert float(jnp.sum(model.static_normal_loads(P))) == pytest.approx(640.0 * 3.71)
    p = fw.preset("paper", fw.parse_assignments(["C_y=8000,mu=0.5"]))
    assert float(p.C_y) == 8000.0 and float(p.mu) == 0.5
    with pytest.raises(ParameterError, match="C_y = -1.0 must be positive"):
        fw.preset("paper", {"C_y": -1.0})
    with pytest.raises(ParameterError, match="unknown four-wheel parameter 'K_F'"):
        fw.parse_assignments(["K_F=1"])
    with pytest.raises(ParameterError, match="not a number"):
        fw.parse_assignments(["C_y=abc"])


def test_wheel_forces_enter_through_the_transpose_of_the_wheel_velocity_map():
    """G^T: generalized_forces must be the adjoint of wheel_velocities for any state."""
    rng = np.random.default_rng(0)
    yaw, delta = 0.7, jnp.asarray(rng.normal(size=4) * 0.3)
    v = jnp.asarray(rng.normal(size=3))
    F_x, F_y = jnp.asarray(rng.normal(size=4)), jnp.asarray(rng.normal(size=4))
    V, V_l = model.wheel_velocities(P, yaw, v, delta)
    Q = model.generalized_forces(P, yaw, delta, F_x, F_y)
    assert float(Q @ v) == pytest.approx(float(F_x @ V + F_y @ V_l), rel=1e-13)
    # eq 38-b: the front-left wheel's body-frame velocity (u - W_L r, w + L_F r)
    u, w, r = 1.3, -0.2, 0.4
    V, V_l = model.wheel_velocities(P, 0.0, jnp.array([u, w, r]), jnp.zeros(4))
    assert float(V[0]) == pytest.approx(u - 0.6 * r) and float(V_l[0]) == pytest.approx(w + r)
    assert float(V[3]) == pytest.approx(u + 0.6 * r) and float(V_l[3]) == pytest.approx(w - r)


# --------------------------------------------------------------------------------------------
# Power balance


def _power_balance(load_transfer: bool, classic: bool = False) -> float:
    """1 s of driving, braking and steering, RK4 at dt = 1e-4 s with the motor and slip work
    integrated by the same RK4 (augmented state). Returns |dT - W_motor - W_slip| / work."""
    dt, n = 1e-4, 10_000
    law = fw.OpenLoop4()
    ref = fw.reference(P)

    def command(t):
        T = jnp.stack([20.0 * jnp.sin(3 * t), -15.0 + 0 * t, 60.0 * jnp.cos(2 * t), 40.0 + 0 * t])
        steer = 0.2 * jnp.sin(2.5 * t)
        return jnp.concatenate([T, jnp.stack([steer, steer, -0.3 * steer, -0.3 * steer])])

    def f(y, t):
        s, _ = y
        cmd = command(t)
        forces = model.evaluate(P, ref, FLAT, law, cmd, s, load_transfer, classic)
        motors, slip = model.power_terms(P, forces, s)
        ds = model.rates(P, ref, FLAT, law, cmd, s, load_transfer, classic)
        return ds, jnp.stack([motors, slip])

    def step(y, k):
        t = k * dt
        add = lambda y, d, c: jax.tree_util.tree_map(lambda a, b: a + c * b, y, d)
        k1 = f(y, t)
        k2 = f(add(y, k1, dt / 2), t + dt / 2)
        k3 = f(add(y, k2, dt / 2), t + dt / 2)
        k4 = f(add(y, k3, dt), t + dt)
        return jax.tree_util.tree_map(lambda a, b, c, d, e: a + dt / 6 * (b + 2 * c + 2 * d + e),
                                      y, k1, k2, k3, k4), None

    s0 = fw.initial_state(P, 1.5)
    (s1, work), _ = jax.jit(lambda y: jax.lax.scan(step, y, jnp.arange(n, dtype=float)))(
        (s0, jnp.zeros(2)))
    dT = float(model.kinetic_energy(P, s1) - model.kinetic_energy(P, s0))
    W_motor, W_slip = (float(w) for w in work)
    assert W_slip < -1.0 and abs(W_motor) > 10.0  # the run does dissipate and drive
    assert abs(float(s1.qd[2])) > 0.05  # and turns
    return abs(dT - W_motor - W_slip) / (abs(W_motor) + abs(W_slip))


@pytest.mark.parametrize("load_transfer, classic", [(False, False), (True, False), (False, True)])
def test_power_balance_rk4(load_transfer, classic):
    """Measured 2.2e-10 of the work (paper tyre, with and without load transfer)."""
    assert _power_balance(load_transfer, classic) < 1e-6


# --------------------------------------------------------------------------------------------
# Steady turn against the linear bicycle


def _bicycle_steady_state(m, L_F, L_B, C_axle, u, delta):
    """Closed-form steady cornering of a linear-tyre two-axle vehicle, front steer delta, rear
    steer zero, axle cornering stiffness C_axle (two wheels of C_y each) front and rear.

    Slip angles alpha_f = beta + L_F r / u - delta, alpha_r = beta - L_B r / u; lateral axle
    forces -C alpha; balance F_f + F_r = m u r, L_F F_f = L_B F_r. Hence
        r = u delta / (L + K u^2),  K = m (L_B C_r - L_F C_f) / (L C_f C_r)
        beta = r (L_B / u - m u L_F / (L C_r)).
    """
    L = L_F + L_B
    K = m * (L_B - L_F) / (L * C_axle)
    r = u * delta / (L + K * u**2)
    beta = r * (L_B / u - m * u * L_F / (L * C_axle))
    return r, beta


def test_steady_turn_matches_linear_bicycle():
    """Constant front steer, speed held by a rear-wheel speed loop, linear tyres (mu so large
    the Dugoff factor stays 1). The understeer term K u^2 changes the yaw rate by 7-20% and
    the side slip by 24-67% at these speeds (3 and 5 m/s), so the check sees the dynamics,
    not only the kinematics. Measured: yaw rate within 1.3e-4 and 3.0e-4, side slip within
    6e-5 and 1.7e-4 of the closed form."""
    p = fw.preset("paper", {"L_F": 0.8, "L_B": 1.2, "C_y": 4000.0, "mu": 100.0})
    delta = 0.03
    dt, T = 1e-3, 2.5
    K = int(round(T / dt))

    def speed_loop(params, ref, terrain, state, t, u_cmd, pstate):
        yaw = state.q[2]
        u = state.qd[0] * jnp.cos(yaw) + state.qd[1] * jnp.sin(yaw)
        T_r = 150.0 * (u_cmd[0] - u)
        zero = jnp.zeros_like(T_r)
        return jnp.stack([zero, zero, T_r, T_r, u_cmd[1], u_cmd[1], zero, zero]), pstate

    @jax.jit
    def run(u_des):
        u_in = jnp.tile(jnp.stack([u_des, jnp.asarray(delta)]), (K, 1))
        _, _, rec = rollout(p, FLAT, fw.initial_state(p, u_des), uniform_inputs(u_in, dt),
                            rover=fw.FOUR_WHEEL, policy=speed_loop, record_every=50)
        return rec

    for u_des in (3.0, 5.0):
        rec = jax.device_get(run(jnp.asarray(u_des)))
        yaw = rec["yaw"]
        u = rec["vx"] * np.cos(yaw) + rec["vy"] * np.sin(yaw)
        w = -rec["vx"] * np.sin(yaw) + rec["vy"] * np.cos(yaw)
        r_sim, beta_sim, u_end = rec["yaw_rate"][-1], np.arctan2(w[-1], u[-1]), u[-1]
        # steady: yaw rate settled to 1e-5 relative over the last 0.5 s
        assert abs(rec["yaw_rate"][-10] - r_sim) < 1e-5 * abs(r_sim)
        # linear range: every tyre far from saturation
        F = np.hypot(np.stack([rec[f"fx_{k}"] for k in fw.WHEELS]),
                     np.stack([rec[f"fy_{k}"] for k in fw.WHEELS]))
        assert F.max() < 0.01 * 100.0 * np.stack([rec[f"fz_{k}"] for k in fw.WHEELS]).min()
        r_ref, beta_ref = _bicycle_steady_state(640.0, 0.8, 1.2, 2 * 4000.0, u_end, delta)
        assert r_sim == pytest.approx(r_ref, rel=1e-2), (u_des, r_sim, r_ref)
        assert beta_sim == pytest.approx(beta_ref, rel=1e-2), (u_des, beta_sim, beta_ref)
        # and the understeer term matters at this speed: kinematic yaw rate is >= 7% off
        assert abs(u_end * delta / 2.0 - r_ref) > 0.07 * r_ref
        print(f"u {u_end:.4f}: yaw rate {r_sim:.6g} vs {r_ref:.6g}, "
              f"side slip {beta_sim:.6g} vs {beta_ref:.6g}")


# --------------------------------------------------------------------------------------------
# Gradients


def _loss_setup():
    K, substeps = 15, 10  # 0.15 s in 1 ms steps
    t = np.arange(K) * 0.01
    u = np.zeros((K, 8))
    u[:, 0:2] = 15.0
    u[:, 2:4] = 100.0 * (t >= 0.05)[:, None]  # rear tyres into the Dugoff saturation range
    u[:, 4:6] = 0.15 * np.sin(20 * t)[:, None]
    inputs = uniform_inputs(jnp.asarray(u), 0.01)

    def loss(theta, v0_base):
        p = P.replace(C_x=P.C_x * jnp.exp(theta[0]), C_y=P.C_y * jnp.exp(theta[1]),
                      mu=P.mu * jnp.exp(theta[2]))
        s0 = fw.initial_state(p, v0_base + theta[3])
        _, _, rec = rollout(p, FLAT, s0, inputs, rover=fw.FOUR_WHEEL, substeps=substeps)
        return (jnp.sum(rec["vx"] ** 2) + 10 * jnp.sum(rec["y"] ** 2)
                + 10 * jnp.sum(rec["yaw_rate"] ** 2)
                + 1e-4 * jnp.sum(rec["fy_fl"] ** 2) + 1e-4 * jnp.sum(rec["fx_rr"] ** 2))

    return loss


_LOSS = jax.jit(_loss_setup())
_GRAD = jax.jit(jax.grad(_loss_setup()))


@pytest.mark.parametrize("v0", [1.0, 0.0])
def test_rollout_gradient_matches_central_differences(v0):
    """d loss / d (log C_x, log C_y, log mu, v0) by reverse mode through the IMEX rollout
    (implicit solves differentiated by the implicit function theorem) against central
    differences, rolling at 1 m/s and from rest (v0 = 0: the regularised slips). Measured
    agreement: 1.8e-7 relative or better."""
    theta, v0 = jnp.zeros(4), jnp.asarray(v0)
    g = np.asarray(_GRAD(theta, v0))
    eps = 1e-5
    fd = np.array([(float(_LOSS(theta.at[i].set(eps), v0))
                    - float(_LOSS(theta.at[i].set(-eps), v0))) / (2 * eps) for i in range(4)])
    assert np.all(np.abs(fd) > 1e-6 * abs(float(_LOSS(theta, v0))))  # every parameter matters
    np.testing.assert_allclose(g, fd, rtol=1e-5)


# --------------------------------------------------------------------------------------------
# Batching, order, float32


def _short_run(p, v0):
    dtype = p.m.dtype
    K = 20
    u = np.tile([10.0, 10.0, 40.0, 30.0, 0.1, 0.1, 0.0, 0.0], (K, 1))
    inputs = uniform_inputs(jnp.asarray(u, dtype), 0.01)
    state, _, rec = rollout(p, FLAT, fw.initial_state(p, v0, dtype), inputs,
                            rover=fw.FOUR_WHEEL, substeps=10)
    return state, rec


_SHORT_RUN = jax.jit(_short_run)


def test_vmap_over_params_and_initial_speed_equals_loop():
    C_y = jnp.array([6e3, 1e4, 1.4e4])
    v0 = jnp.array([0.0, 0.7, 1.5])
    batched = jax.jit(jax.vmap(lambda c, v: _short_run(P.replace(C_y=c), v)))(C_y, v0)
    for i in range(3):
        one = _SHORT_RUN(P.replace(C_y=C_y[i]), v0[i])
        for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(batched)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], rtol=1e-10, atol=1e-12)


def test_jitted_rollout_does_not_retrace_for_new_values():
    f64 = lambda x: jnp.asarray(x, jnp.float64)
    _SHORT_RUN(P.replace(C_y=f64(9e3)), f64(0.3))
    n = _SHORT_RUN._cache_size()
    _SHORT_RUN(P.replace(C_y=f64(7e3), mu=f64(0.5)), f64(0.8))
    assert _SHORT_RUN._cache_size() == n
    assert fw.four_wheel_rover(True) is fw.four_wheel_rover(True)  # hashable, cached option


def test_load_transfer_follows_the_body_acceleration():
    """Driving and turning with load transfer on: after 12 lag times the lag state is the
    first-order lag of the body-frame acceleration, acc = a - tau_lt a' (to 0.5%); the loads
    still sum to m g, and their moments balance the inertial force at the CoM height:
    sum F_z a_i = -m h a_x, sum F_z b_i = -m h a_y (the preset's static moments are zero)."""
    ref, law = fw.reference(P), fw.OpenLoop4()
    cmd = _command([20.0, 20.0, 60.0, 60.0], [0.1, 0.1, 0.0, 0.0])
    step = lambda i, s: fw.imex_step(P, ref, FLAT, law, cmd, s, 1e-3, load_transfer=True)
    run = jax.jit(lambda s0, n: jax.lax.fori_loop(0, n, step, s0))

    def body_acc(s):
        f = model.evaluate(P, ref, FLAT, law, cmd, s, load_transfer=True)
        return np.asarray(model.body_frame_acceleration(s.q[2], f.vd)), f

    s_a = run(fw.initial_state(P, 2.0), 595)
    s_b = run(s_a, 5)
    s_c = run(s_b, 5)
    (a_a, _), (a_b, f), (a_c, _) = body_acc(s_a), body_acc(s_b), body_acc(s_c)
    acc = np.asarray(s_b.acc)
    assert a_b[0] > 0.5 and a_b[1] > 0.05  # accelerating and turning left
    np.testing.assert_allclose(acc, a_b - float(P.tau_lt) * (a_c - a_a) / 0.01, rtol=5e-3)
    a, b = (np.asarray(x) for x in model.wheel_positions(P))
    F_z, mh = np.asarray(f.F_z), float(P.m * P.h_cg)
    # The smooth lift-off floor adds eps^2 / (4 F_z) (5e-4 N) to each load.
    assert F_z.sum() == pytest.approx(float(P.m * P.g), abs=4e-3)
    assert F_z @ a == pytest.approx(-mh * acc[0], abs=4e-3)
    assert F_z @ b == pytest.approx(-mh * acc[1], abs=4e-3)
    assert F_z[0] < F_z[2] and F_z[0] < F_z[1]  # front and left (inner) wheels unloaded


def test_float32_runs_and_agrees_with_float64():
    p32 = fw.paper_four_wheel_params(dtype=jnp.float32)
    s32, rec32 = _SHORT_RUN(p32, jnp.float32(1.0))
    s64, rec64 = _SHORT_RUN(P.replace(C_y=jnp.asarray(1e4)), jnp.asarray(1.0))
    assert s32.qd.dtype == jnp.float32 and rec32["fy_fl"].dtype == jnp.float32
    for c in ("x", "y", "yaw", "vx", "yaw_rate", "omega_rl"):
        np.testing.assert_allclose(np.asarray(rec32[c]), np.asarray(rec64[c]), rtol=2e-4,
                                   atol=2e-5 * float(np.abs(rec64[c]).max()))


def test_imex_is_second_order():
    """Error at t = 0.3 s against RK4 at 1e-5 s, from 1 m/s with torques and steering: the
    fitted slope of log error against log dt is 2 (ARS(2,2,2))."""
    ref, law = fw.reference(P), fw.OpenLoop4()
    cmd = _command([10.0, -5.0, 60.0, 30.0], [0.12, 0.1, -0.02, -0.02])
    s0 = fw.initial_state(P, 1.0)
    T = 0.3

    def integrate(step):
        @jax.jit
        def run(dt, n):
            return jax.lax.fori_loop(0, n, lambda i, s: step(P, ref, FLAT, law, cmd, s, dt), s0)
        return run

    exact = integrate(fw.rk4_step)(1e-5, 30_000)
    imex = integrate(fw.imex_step)
    dts = np.array([4e-3, 2e-3, 1e-3, 5e-4])
    err = []
    for dt in dts:
        s = imex(dt, int(round(T / dt)))
        err.append(float(jnp.max(jnp.abs(s.qd - exact.qd) / jnp.array([1, 1, 1, 10, 10, 3, 3]))))
    slope = np.polyfit(np.log(dts), np.log(err), 1)[0]
    print(f"IMEX errors {err}, slope {slope:.3f}")
    assert 1.8 < slope < 2.2, (slope, err)
    assert err[2] < 1e-5  # and accurate at the 1 ms control period


# --------------------------------------------------------------------------------------------
# Command line and logs


def test_simulate_four_wheel_writes_a_log_that_replays(tmp_path, capsys):
    from rover_jax.cli import main
    from rover_jax.logs import read_log

    out = tmp_path / "fw.csv"
    assert main(["simulate", "--rover", "four-wheel", "--excite", "--duration", "2",
                 "--set", "C_y=9000", "--out", str(out), "--quiet"]) == 0
    log = read_log(out, rover="four_wheel")
    for c in fw.INPUTS + fw.OUTPUTS:
        assert c in log.columns, c
    assert log.meta["rover"] == "four_wheel" and log.meta["truth"]["C_y"] == 9000.0
    assert np.ptp(log["steer_fl"]) > 0.1 and np.max(np.abs(log["yaw_rate"])) > 0.02
    assert np.max(np.abs(log["fy_fl"])) > 20.0  # cornering: the side force is excited
    again = tmp_path / "replay.csv"
    assert main(["simulate", "--rover", "four-wheel", "--inputs", str(out), "--set", "C_y=9000",
                 "--out", str(again), "--quiet"]) == 0
    replay = read_log(again, rover="four_wheel")
    for c in fw.OUTPUTS:
        np.testing.assert_allclose(replay[c], log[c], rtol=1e-9, atol=1e-9, err_msg=c)


@pytest.mark.parametrize("argv, message", [
    (["--terrain", "sine:0.02,1"], "horizontal plane"),
    (["--torque", "1,2"], "T_FL,T_FR,T_RL,T_RR"),
    (["--set", "K_F=1"], "unknown four-wheel parameter 'K_F'"),
    (["--torque", "1,1,1,1", "--steer", "0.1"], "D_F,D_R"),
])
def test_simulate_four_wheel_bad_input_exits_2_with_one_line(tmp_path, capsys, argv, message):
    from rover_jax.cli import main

    out = tmp_path / "bad.csv"
    assert main(["simulate", "--rover", "four-wheel", "--duration", "1", "--out", str(out)]
                + argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and message in err, err
    assert not out.exists()


def test_imex_stable_and_accurate_with_a_stiff_force_loop():
    """Per-wheel force loop K_F = 200 (fast mode near (K_F + R) C_x R / (J_w V), 1e6-1e8 1/s):
    IMEX at the 1 ms control period against IMEX at 2e-5 s, from rest and rolling; and the
    loop settles at its equilibrium traction K_F F_des / (K_F + R) (J_w w' is small)."""
    ref, law = fw.reference(P), fw.ForceLoop4(K_F=jnp.full(4, 200.0))
    cmd = _command([100.0, 100.0, 300.0, 300.0], [0.1, 0.1, 0.0, 0.0])

    @jax.jit
    def run(v0, dt, n):
        s0 = fw.initial_state(P, v0)
        return jax.lax.fori_loop(0, n, lambda i, s: fw.imex_step(P, ref, FLAT, law, cmd, s, dt), s0)

    for v0, tol in ((0.0, 1.5e-3), (1.0, 1e-5)):
        coarse, fine = run(v0, 1e-3, 200), run(v0, 2e-5, 10_000)
        rel = jnp.abs(coarse.qd - fine.qd) / (jnp.abs(fine.qd) + 1e-3)
        assert float(jnp.max(rel)) < tol, (v0, rel)
        F_x = model.evaluate(P, ref, FLAT, law, cmd, coarse).F_x
        target = 200.0 * cmd[:4] / (200.0 + model.radii(P))
        np.testing.assert_allclose(np.asarray(F_x), np.asarray(target), rtol=1e-4)


# --------------------------------------------------------------------------------------------
# Identifiability of C_y from cornering (what `identify --rover four-wheel` would fit)


def test_cornering_log_identifies_C_y():
    """A 4 s log of the --excite program (torque steps, a friction-limit burst, a steering
    sweep); Levenberg-Marquardt on (log C_x, log C_y, log mu) over seven 0.5 s segments, each
    started from the log's measured state, comparing only the motion channels (vx, vy,
    yaw_rate, omega_*; the tyre-force channels would make C_y trivial). From C_y 40% low,
    C_x 30% and mu 20% high: noise-free, all three come back to 1e-6 (identifiability and
    the Jacobian); with 1% sensor noise on every channel, segment starts included, C_y comes
    back within 5% (the planar rover has no lateral dynamics, so it cannot)."""
    from rover_jax.cli.simulate_four_wheel import excitation

    rate, dt, D, seg = 100.0, 2e-3, 4.0, 50
    t = np.arange(int(D * rate)) / rate
    inputs = uniform_inputs(jnp.asarray(excitation(t, D, seed=1)), 1 / rate)
    substeps = int(round(1 / (rate * dt)))
    channels = ("vx", "vy", "yaw_rate") + tuple(f"omega_{w}" for w in fw.WHEELS)

    def record(params, ref, terrain, law, command, state):
        return state, fw.measurements(params, ref, terrain, law, command, state)

    _, _, (states, rec) = jax.jit(lambda p: rollout(
        p, FLAT, fw.initial_state(p, 0.0), inputs, rover=fw.FOUR_WHEEL, substeps=substeps,
        record=record))(P)
    y = np.stack([np.asarray(rec[c]) for c in channels], -1)  # (K, C) at interval ends
    scale = y.std(axis=0)
    S = (len(t) - 1) // seg
    starts = 1 + seg * np.arange(S)  # segments start at a logged state, interval `start`
    seg_in = jax.tree_util.tree_map(lambda a: jnp.stack([a[s:s + seg] for s in starts]), inputs)

    def residual(theta, s0, y_seg):
        p = P.replace(C_x=P.C_x * jnp.exp(theta[0]), C_y=P.C_y * jnp.exp(theta[1]),
                      mu=P.mu * jnp.exp(theta[2]))

        def one(state, inp):
            _, _, r = rollout(p, FLAT, state, inp, rover=fw.FOUR_WHEEL, substeps=substeps)
            return jnp.stack([r[c] for c in channels], -1)

        return (jax.vmap(one)(s0, seg_in) / jnp.asarray(scale) - y_seg).ravel()

    res_jac = jax.jit(lambda th, s0, ys: (residual(th, s0, ys),
                                          jax.jacfwd(residual)(th, s0, ys)))

    def fit(noise, seed=0):
        rng = np.random.default_rng(seed)
        y_meas = y + noise * scale * rng.standard_normal(y.shape)
        s_meas = jax.tree_util.tree_map(lambda a: np.asarray(a)[starts - 1], states)
        # the segment starts come from the (noisy) measured channels too
        x_std = np.std(np.asarray(states.qd), axis=0)
        qd0 = s_meas.qd + noise * x_std * rng.standard_normal(s_meas.qd.shape)
        s0 = fw.FourWheelState(q=jnp.asarray(s_meas.q), qd=jnp.asarray(qd0),
                               acc=jnp.asarray(s_meas.acc))
        y_seg = jnp.asarray(np.stack([y_meas[s:s + seg] for s in starts]) / scale)
        theta, lam = jnp.log(jnp.array([1.3, 0.6, 1.2])), 1e-3
        for _ in range(25):  # Levenberg-Marquardt, steps capped at 30% (log space)
            r, J = (np.asarray(a) for a in res_jac(theta, s0, y_seg))
            A, g = J.T @ J, J.T @ r
            step = np.linalg.solve(A + lam * np.diag(np.diag(A)), g)
            step *= min(1.0, 0.3 / np.max(np.abs(step)))
            trial = theta - step
            if np.sum(np.asarray(res_jac(trial, s0, y_seg)[0]) ** 2) < np.sum(r**2):
                theta, lam = trial, lam / 10
            else:
                lam *= 10
            if np.max(np.abs(step)) < 1e-7:
                break
        return np.exp(np.asarray(theta))  # estimates relative to the truth

    exact = fit(0.0)
    noisy = fit(0.01)
    print(f"estimates / truth (C_x, C_y, mu): noise-free {exact}, 1% noise {noisy}")
    np.testing.assert_allclose(exact, 1.0, atol=1e-6)
    assert abs(noisy[1] - 1.0) < 0.05, noisy
