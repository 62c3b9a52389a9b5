"""`rover_jax.newton.lockstep_while`: a while loop that vmap runs in lockstep over the batch."""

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
