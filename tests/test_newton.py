"""`rover_jax.newton`: `lockstep_while`, a while loop that vmap runs in lockstep over the batch,
and `safeguarded_newton`, the root finder of both rovers' spin solves."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rover_jax.planar import integrators, model
from rover_jax.newton import lockstep_while
from rover_jax.planar.actuators import OpenLoop
from rover_jax.planar import initial_state

from _scenarios import P, REF, SINE, state_vector


def _sqrt_step(state, a):
    """One Newton step for w^2 = a, done (and kept) once the step is below 1e-14 relative."""
    w, done = state
    w_new = w - (w * w - a) / (2.0 * w)
    done_new = done | (jnp.abs(w_new - w) <= 1e-14 * jnp.abs(w))
    return (jnp.where(done, w, w_new), done_new), done_new


def _sqrt(g, a):
    return lockstep_while(_sqrt_step, (g, jnp.zeros(jnp.shape(g), bool)), a, 60)[0]


def _lowered(f, *args):
    return jax.jit(f).lower(*args).as_text()


def test_lockstep_while_under_vmap_equals_each_lane_alone():
    a = jnp.logspace(-3.0, 6.0, 13)
    guess = jnp.ones_like(a)
    batched = jax.jit(jax.vmap(_sqrt))(guess, a)
    alone = [float(_sqrt(g, x)) for g, x in zip(guess, a)]
    np.testing.assert_allclose(np.asarray(batched), np.asarray(alone), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(batched), np.sqrt(np.asarray(a)), rtol=1e-14)
    # Nested batch axes, one of the arguments unbatched in the inner one.
    grid = jax.vmap(jax.vmap(_sqrt, in_axes=(None, 0)), in_axes=(0, None))(jnp.array([0.5, 3.0]), a)
    np.testing.assert_allclose(np.asarray(grid), np.sqrt(np.asarray(a))[None, :].repeat(2, 0),
                               rtol=1e-14)


def test_lockstep_while_batched_has_one_test_and_no_per_lane_selects():
    """Batched by vmap, lax.while_loop selects between the old and new value of every carried
    array in every iteration (in its lowering); the lockstep loop applies the step to all
    lanes."""
    f = jax.vmap(_sqrt)

    def plain_one(g, x):
        def body(c):
            k, w, done = c
            (w, _), d = _sqrt_step((w, done), x)
            return k + 1, w, jnp.all(d)

        return jax.lax.while_loop(lambda c: (c[0] < 60) & ~c[2], body, (0, g, False))[1]

    plain = jax.vmap(plain_one)
    args = (jnp.ones(8), jnp.linspace(1.0, 9.0, 8))
    assert _lowered(plain, *args).count("stablehlo.select") > 0  # the check can fail
    text = _lowered(f, *args)
    assert text.count("stablehlo.while") == 1
    assert text.count("stablehlo.select") == 1  # the step's own, keeping what is done


def test_spin_solve_batched_equals_each_rover_alone():
    """The planar spin solve under vmap (lockstep) against one rover at a time: equal to the
    Newton tolerance's level, which the extra iterations of converged lanes only tighten."""
    states = [initial_state(P, v0) for v0 in (0.0, 0.3, 0.8, 1.5, 2.5)]
    qs = jnp.stack([state_vector(s).at[0].set(0.4 * i) for i, s in enumerate(states)])
    law = OpenLoop()
    command = jnp.array([40.0, -25.0, REF.tau_hold])
    h = 1e-3 * (1.0 - 2.0**-0.5)

    def solve(x):
        kin = model.kinematics(P, REF, SINE, x[:6], x[6:])
        return integrators.solve_spin(P, kin, law, command, x[10:12], h, x[10:12])

    batched = jax.jit(jax.vmap(solve))(qs)
    alone = jnp.stack([jax.jit(solve)(x) for x in qs])
    np.testing.assert_allclose(np.asarray(batched), np.asarray(alone), rtol=1e-12, atol=1e-12)
    assert float(jnp.min(jnp.abs(batched - qs[:, 10:12]))) > 1e-4  # the solves moved the rates


def test_spin_solve_converges_for_a_stiff_tyre_started_anywhere():
    """The planar spin solve at 50x the paper's C_x (a fit's search can go there), near
    standstill, under strong torques and from guesses off the solution: the spin equation
    holds to rounding. With a budget of 13 iterations its residual was 3e-4 of the rate, and
    the rollout a discontinuous function of its start."""
    from rover_jax.tyre import longitudinal_force

    params = P.replace(C_x=P.C_x * 50.0, mu=jnp.asarray(0.3))
    h = 1e-3 * (1.0 - 2.0**-0.5)
    law = OpenLoop()
    R, J_w = model.radii(params), model.wheel_inertias(params)

    def relative_residual(v0, torque_f, torque_r, offset):
        x = state_vector(initial_state(params, v0))
        kin = model.kinematics(params, REF, SINE, x[:6], x[6:])
        base = x[10:12]
        command = jnp.array([torque_f, torque_r, REF.tau_hold])
        w = integrators.solve_spin(params, kin, law, command, base, h, base + offset)
        F = longitudinal_force(kin.tread_speed, R * w, kin.normal_load, kin.mu, params.C_x,
                               params.v_eps)
        return (w - base - h * (command[:2] - R * F) / J_w) / (1.0 + jnp.abs(w))

    grid = np.meshgrid([0.0, 0.01, 0.05], [-80.0, 5.0, 80.0], [-60.0, 10.0, 70.0],
                       [-0.5, 0.0, 0.5], indexing="ij")
    r = jax.jit(jax.vmap(relative_residual))(*(jnp.asarray(g.ravel()) for g in grid))
    assert float(jnp.max(jnp.abs(r))) < 1e-12


def _saturating(w, a):
    """An increasing residual that saturates like a tyre: w - b - h tanh(k (v - w))."""
    b, h, k, v = a
    return w - b - h * jnp.tanh(k * (v - w))


def _solve_saturating(a, guess):
    from rover_jax.newton import safeguarded_newton

    return safeguarded_newton(_saturating, lambda a_: (a_[0] - a_[1], a_[0] + a_[1]), a, guess,
                              60)


def test_safeguarded_newton_solves_a_saturating_residual_alone_and_batched():
    """The root finder of both rovers' spin solves: from starts on the saturated branch (where
    plain Newton alternates between the bracket's ends) it reaches the root, and under vmap
    each lane's result is what it is alone (to the rounding of another compiled program)."""
    rng = np.random.default_rng(0)
    a = tuple(jnp.asarray(x) for x in (rng.uniform(-1, 1, 9), rng.uniform(0.5, 2.0, 9),
                                       10.0 ** rng.uniform(0, 4, 9), rng.uniform(-1, 1, 9)))
    guess = a[0] + 0.99 * a[1] * jnp.sign(rng.uniform(-1, 1, 9))  # far out, saturated
    batched = np.asarray(jax.jit(jax.vmap(_solve_saturating))(a, guess))
    one = jax.jit(_solve_saturating)
    alone = np.array([float(one(tuple(x[i] for x in a), guess[i])) for i in range(9)])
    np.testing.assert_allclose(batched, alone, rtol=1e-14, atol=0)
    assert np.max(np.abs(np.asarray(_saturating(jnp.asarray(batched), a)))) < 1e-12


def test_safeguarded_newton_derivative_is_the_implicit_one():
    """Its JVP (the implicit function theorem at the root) against central differences of
    the solved root, in every argument."""
    a = (jnp.asarray(0.3), jnp.asarray(1.2), jnp.asarray(30.0), jnp.asarray(0.4))
    guess = jnp.asarray(0.0)
    grads = jax.grad(lambda a_: _solve_saturating(a_, guess))(a)
    for i, g in enumerate(grads):
        eps = 1e-6 * max(1.0, abs(float(a[i])))
        up = tuple(x + eps if j == i else x for j, x in enumerate(a))
        down = tuple(x - eps if j == i else x for j, x in enumerate(a))
        fd = (float(_solve_saturating(up, guess)) - float(_solve_saturating(down, guess))) / (2 * eps)
        np.testing.assert_allclose(float(g), fd, rtol=1e-6, atol=1e-9)
