"""Physics invariants of the planar rover (docs/model.md sections 2-4, 8): static sag, the
paper's mass matrix (eq 21), the mass matrix as the Hessian of an independently written
kinetic energy, power balance along a rollout, and the Dugoff tyre's properties."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rover_jax
from rover_jax import linalg
from rover_jax import tyre
from rover_jax.planar import integrators, model, statics
from rover_jax import terrain as terrain_lib
from rover_jax.planar.actuators import OpenLoop

from _scenarios import FLAT, P, REF, SINE, smooth_torques


# --------------------------------------------------------------------------------------------
# Static equilibrium (eq 1-4; docs/model.md section 3's numbers)


def test_static_sag_pitch_and_holding_torque_match_spec():
    sag = statics.unloaded_height(P) - REF.z_s
    assert abs(float(sag) - 0.04007) < 1e-5
    assert abs(float(REF.theta0) - (-4.70e-4)) < 1e-6
    assert abs(float(REF.tau_hold) - 26.25) < 0.01
    # The definition used for the sag is the one of docs/model.md, not the code's helper alone.
    unloaded = 0.5 * (P.R_F + P.l_nF + P.R_R + P.l_nR)
    assert float(unloaded - statics.unloaded_height(P)) == 0.0


def test_static_state_has_zero_acceleration():
    state = rover_jax.initial_state(P, 0.0)
    command = jnp.stack([0.0, 0.0, REF.tau_hold])
    qdot, qddot = jax.jit(integrators.rates, static_argnums=3)(P, REF, FLAT, OpenLoop(),
                                                               command, state)
    np.testing.assert_array_equal(np.asarray(qdot), 0.0)
    assert np.max(np.abs(np.asarray(qddot))) < 1e-9, qddot
    # And the static state is not trivially at rest: the struts carry the weight (their
    # generalised force on Z is f_i dl_i/dZ = f_i / cos a on flat ground).
    kin = model.kinematics(P, REF, FLAT, state.q, state.qd)
    weight = (P.m0 + P.m_arm) * P.g
    assert abs(float(jnp.sum(kin.strut_force) / jnp.cos(REF.theta0) - weight)) < 1e-8


# --------------------------------------------------------------------------------------------
# Mass matrix


def _random_configurations(n, seed):
    rng = np.random.default_rng(seed)
    q = np.zeros((n, 6))
    q[:, 0] = rng.uniform(-1.0, 5.0, n)  # X
    q[:, 1] = rng.uniform(-0.03, 0.03, n)  # Z
    q[:, 2] = rng.uniform(-0.1, 0.1, n)  # theta
    q[:, 3] = rng.uniform(-np.pi, np.pi, n)  # psi
    q[:, 4:] = rng.uniform(-10.0, 10.0, (n, 2))
    qd = rng.normal(size=(n, 6))
    return jnp.asarray(q), jnp.asarray(qd)


def _paper_eq21(p, ref, q):
    """The paper's eq 21 (wheels massless): M of (X, Z, theta, psi)."""
    c = p.m_arm * p.L / 2
    b = q[3] + q[2] + ref.theta0
    Ms, Mc = -c * jnp.sin(b), c * jnp.cos(b)
    m = p.m0 + p.m_arm
    arm = p.m_arm * (p.L / 2) ** 2 + p.J_arm
    return jnp.array([[m, 0.0, Ms, Ms],
                      [0.0, m, Mc, Mc],
                      [Ms, Mc, arm + p.J0, arm],
                      [Ms, Mc, arm, arm]])


def _mass_matrix_at(p, ref, terrain, q, qd):
    return model.mass_matrix(p, model.kinematics(p, ref, terrain, q, qd))


_mass_matrices = jax.jit(jax.vmap(_mass_matrix_at, in_axes=(None, None, None, 0, 0)))


def test_mass_matrix_is_paper_eq21_without_wheel_mass():
    # J_w must stay positive (ParameterError otherwise); it is not in the (q_b) block anyway.
    p = rover_jax.paper_params(m_w=0.0, J_wF=0.05, J_wR=0.45)
    ref = rover_jax.static_equilibrium(p)
    q, qd = _random_configurations(8, seed=0)
    for terrain in (FLAT, SINE):
        M = _mass_matrices(p, ref, terrain, q, qd)
        M_paper = jax.vmap(lambda x: _paper_eq21(p, ref, x))(q)
        np.testing.assert_allclose(np.asarray(M), np.asarray(M_paper), rtol=0, atol=1e-10)


def test_mass_matrix_symmetric_positive_definite():
    q, qd = _random_configurations(16, seed=1)
    M = np.asarray(_mass_matrices(P, REF, SINE, q, qd))
    np.testing.assert_allclose(M, np.swapaxes(M, 1, 2), rtol=0, atol=1e-10)
    eig = np.linalg.eigvalsh(M)
    assert eig.min() > 0.1, eig.min()  # the smallest inertia is the arm's, ~1.7 kg m^2


def _dense_mass_and_bias(p, kin):
    """M and the bias forces as the plain sums over the four point masses, every Jacobian
    entry included (what model.mass_matrix and model.bias_forces write out by structure)."""
    m = jnp.stack([p.m0, p.m_arm, p.m_w, p.m_w])
    Jp = kin.jac[:8].reshape(4, 2, 4)
    acc = kin.kappa[:8].reshape(4, 2) + jnp.stack([0.0 * p.g, p.g])
    e_theta, e_arm = jnp.array([0.0, 0.0, 1.0, 0.0]), jnp.array([0.0, 0.0, 1.0, 1.0])
    M = (sum(m[k] * jnp.outer(Jp[k, i], Jp[k, i]) for k in range(4) for i in range(2))
         + p.J0 * jnp.outer(e_theta, e_theta) + p.J_arm * jnp.outer(e_arm, e_arm))
    return M, sum(m[k] * acc[k, i] * Jp[k, i] for k in range(4) for i in range(2))


def test_structured_mass_matrix_and_bias_equal_the_dense_sums():
    q, qd = _random_configurations(8, seed=5)
    q = q.at[:, 0].set(jnp.linspace(0.4, 3.3, 8))  # wheels on the sine's slopes
    p = rover_jax.paper_params(m_w=7.0, m_arm=9.0)  # every mass well away from zero

    @jax.jit
    def both(q, qd):
        kin = model.kinematics(p, REF, SINE, q, qd)
        return (model.mass_matrix(p, kin), model.bias_forces(p, kin)), _dense_mass_and_bias(p, kin)

    for i in range(q.shape[0]):
        (M, b), (M_dense, b_dense) = both(q[i], qd[i])
        np.testing.assert_allclose(np.asarray(M), np.asarray(M_dense), rtol=0,
                                   atol=1e-13 * float(jnp.max(jnp.abs(M_dense))))
        np.testing.assert_allclose(np.asarray(b), np.asarray(b_dense), rtol=0,
                                   atol=1e-13 * float(jnp.max(jnp.abs(b_dense))))
        assert float(jnp.min(jnp.abs(b_dense[:3]))) > 1e-3  # the rows are exercised


def test_dense_tangents_of_velocities_and_bias_equal_autodiff_of_the_structured_forms():
    """model._velocities and model._bias are written from the Jacobian's structure, their
    tangents (custom_jvp) as dense sums over the (10, 4) Jacobian, which reverse mode
    transposes into a few fused loops. On the Jacobians the kinematics produce (structural
    zeros and the arm's repeated entry included) the two must be the same linear map:
    compared with forward and reverse mode through the undecorated structured forms."""
    q, qd = _random_configurations(6, seed=11)
    q = q.at[:, 0].set(jnp.linspace(0.4, 3.3, 6))  # wheels on the sine's slopes
    p = rover_jax.paper_params(m_w=7.0, m_arm=9.0)
    rng = np.random.default_rng(3)

    def outputs(vel_fn, bias_fn):
        def f(q, qd, m, g):  # m = (m0, m_arm, m_w), spread over the points as bias_forces does
            kin = model.kinematics(p, REF, SINE, q, qd)
            zero = jnp.zeros_like(g)
            masses = jnp.stack([m[0], m[0], m[1], m[1], m[2], m[2], m[2], m[2], zero, zero])
            return vel_fn(kin.jac, qd[:4] * 1.3), bias_fn(masses, g, kin.kappa, kin.jac)
        return f

    custom = outputs(model._velocities, model._bias)
    plain = outputs(model._velocities.fun, model._bias.fun)
    m = jnp.stack([p.m0, p.m_arm, p.m_w])
    for i in range(q.shape[0]):
        primals = (q[i], qd[i], m, p.g)
        tangents = (jnp.asarray(rng.normal(size=6)), jnp.asarray(rng.normal(size=6)),
                    jnp.asarray(rng.normal(size=3)), jnp.asarray(0.7))
        (v, b), (tv, tb) = jax.jvp(custom, primals, tangents)
        (v0, b0), (tv0, tb0) = jax.jvp(plain, primals, tangents)
        for x, y in ((v, v0), (b, b0), (tv, tv0), (tb, tb0)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12,
                                       atol=1e-12 * float(jnp.max(jnp.abs(y))))
        assert float(jnp.min(jnp.abs(tb0[:3]))) > 1e-3  # the tangents are exercised
        loss = lambda fn: lambda *a: sum(jnp.sum(jnp.sin(o)) for o in fn(*a))
        g_custom = jax.grad(loss(custom), argnums=(0, 1, 2, 3))(*primals)
        g_plain = jax.grad(loss(plain), argnums=(0, 1, 2, 3))(*primals)
        for x, y in zip(g_custom, g_plain):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12,
                                       atol=1e-12 * float(jnp.max(jnp.abs(y))))


@jax.jit
def _kinematics_both(q, qd):
    hand = model.kinematics(P, REF, SINE, q, qd)
    ref = model.kinematics_autodiff(P, REF, SINE, q, qd)
    return (hand.pos, hand.vel, hand.jac, hand.kappa), (ref.pos, ref.vel, ref.jac, ref.kappa)


def test_hand_derived_kinematics_equal_autodiff_of_the_positions():
    """The hand-written Jacobians and velocity-product terms (model.kinematics) against
    forward-mode autodiff of the one position function (model.strut_lengths_and_points),
    on the sine terrain's slopes, at pitches and rates well away from the static state."""
    q, qd = _random_configurations(6, seed=3)
    q = q.at[:, 0].set(jnp.array([0.4, 0.7, 1.3, 1.9, 2.6, 3.3]))
    for i in range(q.shape[0]):
        hand, ref = _kinematics_both(q[i], qd[i])
        for name, a, b in zip(("pos", "vel", "jac", "kappa"), hand, ref):
            scale = float(jnp.max(jnp.abs(b)))
            assert scale > 0.1, name  # every quantity is exercised, not trivially zero
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0,
                                       atol=1e-12 * scale, err_msg=name)


def _positions_independent(p, ref, terrain, qb):
    """docs/model.md section 3, written out again without the model's code: chassis CoM, arm CoM,
    wheel centres (x, z) and strut lengths, the strut length found by plain fixed-point
    iteration on the true (interpolated) terrain height."""
    X, Z, theta, psi = qb
    a = ref.theta0 + theta
    z_c = ref.z_s + Z
    b = a + psi
    pts = [jnp.stack([X, z_c]),
           jnp.stack([X + p.L / 2 * jnp.cos(b), z_c + p.L / 2 * jnp.sin(b)])]
    lengths = []
    e2 = jnp.stack([-jnp.sin(a), jnp.cos(a)])
    for s, R in ((1.0, p.R_F), (-1.0, p.R_R)):
        A = jnp.stack([X + s * p.L0 / 2 * jnp.cos(a), z_c + s * p.L0 / 2 * jnp.sin(a)])
        l = (A[1] - R) / jnp.cos(a)
        for _ in range(10):  # contraction |h' tan a| < 0.02
            W = A - l * e2
            l = (A[1] - R - terrain_lib.height(terrain, W[0])) / jnp.cos(a)
        pts.append(A - l * e2)
        lengths.append(l)
    return pts, jnp.stack(lengths)


def _kinetic_energy_independent(p, ref, terrain, q, qd):
    def vel(qbd):
        _, v = jax.jvp(lambda x: _positions_independent(p, ref, terrain, x), (q[:4],), (qbd,))
        return v

    def T(qbd):
        (v_c, v_arm, v_F, v_R), _ = vel(qbd)
        return (0.5 * p.m0 * v_c @ v_c + 0.5 * p.m_arm * v_arm @ v_arm
                + 0.5 * p.m_w * (v_F @ v_F + v_R @ v_R)
                + 0.5 * p.J0 * qbd[2] ** 2 + 0.5 * p.J_arm * (qbd[2] + qbd[3]) ** 2)

    return T


def _potential_independent(p, ref, terrain, q):
    (c, arm, wF, wR), l = _positions_independent(p, ref, terrain, q[:4])
    d = jnp.stack([p.l_nF, p.l_nR]) - l
    return (p.g * (p.m0 * c[1] + p.m_arm * arm[1] + p.m_w * (wF[1] + wR[1]))
            + 0.5 * (p.K_F * d[0] ** 2 + p.K_R * d[1] ** 2))


@jax.jit
def _hessian_checks(q, qd):
    T = _kinetic_energy_independent(P, REF, SINE, q, qd)
    H = jax.hessian(T)(qd[:4])
    M = _mass_matrix_at(P, REF, SINE, q, qd)
    E_indep = (T(qd[:4]) + 0.5 * (P.J_wF * qd[4] ** 2 + P.J_wR * qd[5] ** 2)
               + _potential_independent(P, REF, SINE, q))
    E_model = rover_jax.energy(P, REF, SINE, rover_jax.State(q, qd))
    return H, M, E_indep, E_model


def test_mass_matrix_is_hessian_of_independent_kinetic_energy():
    q, qd = _random_configurations(4, seed=2)
    q = q.at[:, 0].set(jnp.array([0.7, 1.9, 2.6, 3.3]))  # wheels on the sine's slopes
    for i in range(q.shape[0]):
        H, M, E_indep, E_model = _hessian_checks(q[i], qd[i])
        # The model places each wheel on a local quadratic of the terrain about a contact
        # estimate x_c (model.local_terrain), exact to O(h''' (W_x - x_c)^2) in the slope:
        # ~1e-8 of M at these pitches (|theta| <= 0.1), against 1e-16 for a wrong term.
        err = float(jnp.max(jnp.abs(M - H)) / jnp.max(jnp.abs(H)))
        print(f"mass matrix vs Hessian of T: {err:.1e}; energy {float(E_model - E_indep):.1e} J")
        assert err < 1e-7
        assert abs(float(E_model - E_indep)) < 1e-9 * abs(float(E_indep))


# --------------------------------------------------------------------------------------------
# Power balance (docs/model.md section 8): d(T+V)/dt = motors + dampers + tyre slip


def _power_record(params, ref, terrain, law, command, state):
    kin = model.kinematics(params, ref, terrain, state.q, state.qd)
    omega = state.qd[4:]
    F = model.tyre_traction(params, kin, omega)
    T = law.wheel_torques(command, F)
    motors, dampers, slip = model.power_terms(params, kin, state, F, T, law.arm_torque(command))
    # The motor power is linear in the command: record the rates it multiplies, so that the
    # power at an interval's start can be taken with that interval's (new) command.
    motor_rates = jnp.stack([omega[0] + state.qd[2], omega[1] + state.qd[2], state.qd[3]])
    return dict(E=rover_jax.energy(params, ref, terrain, state), motors=motors,
                dampers=dampers, slip=slip, motor_rates=motor_rates)


def _simpson(y, dt):
    return dt / 3.0 * jnp.sum(y[0:-1:2] + 4.0 * y[1::2] + y[2::2], axis=0)


POWER_DT = 1e-4
POWER_T = 1.0


def _power_balance(scheme):
    """Relative residual |Delta(T+V) - W| / W_total over 1 s on the sine terrain."""
    K = int(round(POWER_T / POWER_DT))
    t_pairs = jnp.arange(K // 2) * 2 * POWER_DT
    u_pairs = smooth_torques(t_pairs, REF.tau_hold)
    # Each command is held over two steps, so Simpson's rule on every pair integrates a
    # smooth integrand (the command jumps only at even samples).
    u = jnp.repeat(u_pairs, 2, axis=0)
    state0 = rover_jax.initial_state(P, 1.0)

    @jax.jit
    def run(u):
        _, _, rec = rover_jax.rollout(P, SINE, state0, rover_jax.uniform_inputs(u, POWER_DT),
                                      scheme=scheme, record=_power_record, ref=REF)
        first = _power_record(P, REF, SINE, OpenLoop(), u[0], state0)
        return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), first, rec)

    rec = run(u)
    rates = rec["motor_rates"]
    # Recorded motor power (end-of-interval, that interval's command) is command . rates.
    np.testing.assert_allclose(np.asarray(rec["motors"][1:]),
                               np.asarray(jnp.sum(u * rates[1:], axis=1)), rtol=1e-12, atol=1e-9)
    m_start = jnp.sum(u_pairs * rates[0:-1:2], axis=1)
    m_mid = jnp.sum(u_pairs * rates[1::2], axis=1)
    m_end = jnp.sum(u_pairs * rates[2::2], axis=1)
    W_motors = POWER_DT / 3.0 * jnp.sum(m_start + 4.0 * m_mid + m_end)
    W_dampers = _simpson(rec["dampers"], POWER_DT)
    W_slip = _simpson(rec["slip"], POWER_DT)
    W = W_motors + W_dampers + W_slip
    total = (POWER_DT * jnp.sum(jnp.abs(rec["motors"])) + jnp.abs(W_dampers) + jnp.abs(W_slip))
    dE = rec["E"][-1] - rec["E"][0]
    residual = float(jnp.abs(dE - W) / total)
    print(f"\npower balance {scheme}: dE = {float(dE):.6f} J, motors {float(W_motors):.4f} J, "
          f"dampers {float(W_dampers):.4f} J, slip {float(W_slip):.4f} J, "
          f"residual {residual:.2e} of total work {float(total):.2f} J")
    assert abs(float(W_dampers)) > 1.0 and abs(float(W_slip)) > 0.1  # every term is exercised
    return residual


def test_power_balance_rk4():
    assert _power_balance("rk4") < 1e-6


def test_power_balance_imex():
    # Second order, so looser in principle (measured 9e-8, like RK4: the error is dominated by
    # the step-size independent parts of both).
    assert _power_balance("imex") < 5e-6


# --------------------------------------------------------------------------------------------
# Dugoff tyre (docs/model.md section 4)


def test_dugoff_reduction_is_c1_at_lambda_one():
    f = tyre.dugoff_reduction
    df = jax.vmap(jax.grad(f))
    eps = np.array([1e-4, 1e-6, 1e-8])
    left, right = 1.0 - eps, 1.0 + eps
    np.testing.assert_allclose(np.asarray(jax.vmap(f)(left)), 1.0, atol=2e-8)
    np.testing.assert_allclose(np.asarray(df(left)), 2 * eps, rtol=1e-6)  # f' = 2 - 2 lambda
    np.testing.assert_array_equal(np.asarray(df(right)), 0.0)
    assert float(f(0.5)) == pytest.approx(0.75)


def test_traction_never_exceeds_friction_limit():
    s = jnp.linspace(-1.0, 1.0, 401)
    for F_z in (10.0, 300.0, 1200.0):
        for classic in (False, True):
            F_x, _ = tyre.dugoff_forces(s, jnp.zeros_like(s), F_z, P.mu, P.C_x, P.C_y, classic)
            assert float(jnp.max(jnp.abs(F_x))) <= float(P.mu) * F_z * (1 + 1e-12)
    # and the limit is approached: at full slip the force is close to mu F_z
    F_x, _ = tyre.dugoff_forces(jnp.array(1.0), 0.0, 1200.0, P.mu, P.C_x, P.C_y)
    assert abs(float(F_x)) > 0.95 * float(P.mu) * 1200.0


def test_slip_and_force_finite_at_standstill_with_finite_gradients():
    force = lambda V, Rw: tyre.longitudinal_force(V, Rw, 1000.0, P.mu, P.C_x, P.v_eps)
    grads = jax.grad(force, argnums=(0, 1))
    for V, Rw in ((0.0, 0.0), (0.0, 0.01), (0.01, 0.0), (1e-9, -1e-9)):
        s = tyre.slip_ratio(jnp.asarray(V), jnp.asarray(Rw), P.v_eps)
        assert np.isfinite(float(s)) and abs(float(s)) < 1.0
        g = grads(jnp.asarray(V), jnp.asarray(Rw))
        assert np.all(np.isfinite(np.asarray(g))), g
    assert float(force(0.0, 0.0)) == 0.0
    # Standstill: the slip is C_x-linear with slope 1/v_eps, force sign opposes the slip.
    gV, gR = grads(jnp.asarray(0.0), jnp.asarray(0.0))
    assert float(gV) == pytest.approx(-float(P.C_x / P.v_eps), rel=1e-9)
    assert float(gR) == pytest.approx(float(P.C_x / P.v_eps), rel=1e-9)


def test_slip_ratio_is_c1_through_the_branch_switch():
    # The max in the denominator switches at V = R w; s must have the same slope both sides.
    ds = jax.grad(lambda Rw: tyre.slip_ratio(1.0, Rw, P.v_eps))
    below, above = float(ds(1.0 - 1e-7)), float(ds(1.0 + 1e-7))
    assert below == pytest.approx(above, rel=1e-5)


def test_classic_dugoff_differs_from_paper_form():
    s = jnp.array([1e-4, 0.02, 0.2, 0.5])
    paper, _ = tyre.dugoff_forces(s, jnp.zeros_like(s), 1000.0, P.mu, P.C_x, P.C_y, False)
    classic, _ = tyre.dugoff_forces(s, jnp.zeros_like(s), 1000.0, P.mu, P.C_x, P.C_y, True)
    # Small slip: both are the linear tyre -C_x s (to O(s)).
    assert float(classic[0]) == pytest.approx(float(paper[0]), rel=2e-4)
    assert float(paper[0]) == pytest.approx(-float(P.C_x) * 1e-4, rel=1e-9)
    # Linear range: the classic divides by (1 - s).
    assert float(classic[1]) == pytest.approx(float(paper[1]) / (1 - 0.02), rel=1e-9)
    # Saturated range: they differ by more than 5 %.
    rel = np.abs(np.asarray(classic[2:] - paper[2:]) / np.asarray(paper[2:]))
    assert np.all(rel > 0.05), rel


def test_spd_solve_and_its_derivative_equal_lapack():
    """spd_solve4 carries its own derivative M^-1 (b' - M' x), taken through M and not
    through the Cholesky factor: values, forward and reverse mode must be LAPACK's solve's."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 4))
    M = jnp.asarray(A @ A.T + 4.0 * np.eye(4))
    b = jnp.asarray(rng.normal(size=4))
    dM = jnp.asarray(rng.normal(size=(4, 4)))
    dM = dM + dM.T
    db = jnp.asarray(rng.normal(size=4))
    ours = lambda M, b: linalg.solve_spd4(M, b)
    x, dx = jax.jvp(ours, (M, b), (dM, db))
    x_ref, dx_ref = jax.jvp(jnp.linalg.solve, (M, b), (dM, db))
    np.testing.assert_allclose(x, x_ref, rtol=1e-12)
    np.testing.assert_allclose(dx, dx_ref, rtol=1e-11)
    g = jnp.asarray(rng.normal(size=4))
    loss = lambda f: (lambda M, b: jnp.dot(g, f(M, b)))
    gM, gb = jax.grad(loss(ours), (0, 1))(M, b)
    gM_ref, gb_ref = jax.grad(loss(jnp.linalg.solve), (0, 1))(M, b)
    np.testing.assert_allclose(gb, gb_ref, rtol=1e-11)
    np.testing.assert_allclose(gM, gM_ref, rtol=1e-11, atol=1e-14)
    # The factor is not differentiated: the linearised solve is one solve with the factor
    # (its diagonal stored as reciprocals: no division) and a product with M', far less
    # arithmetic than through the factorisation.
    def arithmetic(f):
        lin = jax.linearize(f, M, b)[1]
        names = [e.primitive.name for e in jax.make_jaxpr(lin)(M, b).jaxpr.eqns]
        return names.count("div"), names.count("mul")
    through_factor = arithmetic(lambda M, b: linalg.cho_solve4(linalg.cholesky4(M), b))
    divs, muls = arithmetic(ours)
    assert divs == 0 and 2 * (divs + muls) < sum(through_factor), ((divs, muls), through_factor)
