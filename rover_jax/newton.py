"""Safeguarded scalar Newton with implicit-function-theorem gradients (elementwise).

The four-wheel model's spin solves use `safeguarded_newton` (combined slip); the planar
integrator's `integrators.solve_spin` is its own variant of the same solve: a lockstep loop
under vmap (`lockstep_while`) and its derivative as a custom JVP at the solution, where
`safeguarded_newton` still takes one differentiable Newton step after a batched while loop.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

# Name of the converged iterates (`checkpoint_name`): a checkpointed rollout interval saves
# them for reverse mode instead of re-running the loops (see rover_jax.rollout).
SOLVED = "solved_iterate"


def lockstep_while(step, state, consts, iterations: int):
    """Iterate (state, done) = step(state, consts) at most `iterations` times, stopping once
    `done` holds everywhere; returns the last state.

    `step` must be elementwise in every batch axis that a caller's vmap adds, and must keep
    an element that is done where it is (carry a mask of them and select the old value, as
    `integrators.solve_spin` does), so that each lane's result does not depend on how long
    the others take. Under vmap the loop then runs the batch in lockstep: one test of `done`
    over every lane per iteration, and the step applied to all of them. `lax.while_loop`
    batched by vmap instead carries a per-lane predicate and iteration count and selects
    between the old and new value of every carried array in every iteration: in the planar
    spin solves at batch 512 those selects, counters and copies were 17 of the 259 fused loops
    a step ran there. Gradients: none pass through the loop (callers give it no tangents:
    `integrators.solve_spin` runs it inside a custom JVP, `safeguarded_newton` below on
    stop-gradient inputs)."""

    def plain(state, consts):
        def body(carry):
            k, s, _ = carry
            s, done = step(s, consts)
            return k + 1, s, jnp.all(done)

        def unfinished(carry):
            return (carry[0] < iterations) & ~carry[2]

        return jax.lax.while_loop(unfinished, body, (0, state, False))[1]

    run = jax.custom_batching.custom_vmap(plain)

    @run.def_vmap
    def _batched(axis_size, in_batched, state, consts):
        state_batched, consts_batched = in_batched
        state = jax.tree_util.tree_map(
            lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)),
            state, state_batched)
        axes = jax.tree_util.tree_map(lambda b: 0 if b else None, consts_batched)
        lanes = jax.vmap(step, in_axes=(0, axes))
        out = lockstep_while(lanes, state, consts, iterations)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return run(state, consts)


def safeguarded_newton(residual, args, lo, hi, guess, iterations: int):
    """Solve residual(w, args) = 0 elementwise for w in the bracket [lo, hi] (at most
    `iterations` iterations).

    residual must be increasing in w (elementwise, each component depending on its own w
    only) with residual(lo) <= 0 <= residual(hi). Each iteration takes the Newton step when
    it stays inside the current bracket and shrinks fast enough, and bisects otherwise
    (Numerical Recipes' rtsafe), so it cannot diverge on a saturating curve, where plain
    Newton overshoots by orders of magnitude, nor stall on one: from a saturated branch
    (residual' = 1) the Newton step lands on the far end of the bracket, and from there back,
    so Newton alone can alternate between the two ends without ever shrinking the bracket.
    That happened at a force-loop start from rest on the four-wheel rover, whose tyre's
    linear zone (0.025 rad/s of front-wheel spin) is 1e-4 of the bracket, and gave spin
    rates of 7 rad/s and loop torques of 7e4 N m for a 2 N demand.

    The loop runs on stop-gradient inputs; one differentiable Newton step from its converged
    value carries the exact first derivative w.r.t. args (the residual vanishes there), so
    forward and reverse mode never differentiate the loop.
    """
    args_sg = jax.lax.stop_gradient(args)
    lo, hi = jax.lax.stop_gradient((lo, hi))
    ones = jnp.ones_like(lo)

    tol = float(jnp.finfo(lo.dtype).eps) ** (2.0 / 3.0)

    def body(carry):
        k, w, lo, hi, step_old, _ = carry
        r, dr = jax.jvp(lambda x: residual(x, args_sg), (w,), (ones,))
        lo = jnp.where(r < 0, w, lo)
        hi = jnp.where(r > 0, w, hi)
        step = r / dr
        w_new = w - step
        newton = ((w_new >= lo) & (w_new <= hi)
                  & (2.0 * jnp.abs(step) <= jnp.abs(step_old)))  # at least halves
        step = jnp.where(newton, step, w - 0.5 * (lo + hi))
        done = jnp.all(newton & (jnp.abs(step) <= tol * (1.0 + jnp.abs(w))))
        return k + 1, jnp.where(newton, w_new, 0.5 * (lo + hi)), lo, hi, jnp.abs(step), done

    def unfinished(carry):
        return (carry[0] < iterations) & ~carry[5]

    # A while loop that stops once every component has converged (relative Newton step
    # below eps^(2/3), as the planar spin solve): warm starts take two or three iterations,
    # a start on a saturated branch up to about twenty bisections and Newton steps.
    w0 = jnp.clip(jax.lax.stop_gradient(guess), lo, hi)
    _, w, _, _, _, _ = jax.lax.while_loop(
        unfinished, body, (0, w0, lo, hi, 2.0 * (hi - lo), False))
    w = checkpoint_name(jax.lax.stop_gradient(w), SOLVED)
    r, dr = jax.jvp(lambda x: residual(x, args), (w,), (ones,))
    return w - r / jax.lax.stop_gradient(dr)
