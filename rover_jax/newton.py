"""Safeguarded scalar Newton with implicit-function-theorem gradients (elementwise).

`safeguarded_newton` is the one root finder of the wheel-spin solves of both rovers (each
integrator's implicit stage solves its spin rates with it): bracketed Newton steps that fall
back to bisection, run as a lockstep loop under vmap (`lockstep_while`), and its derivative
as a custom JVP at the solution, so that no transformation differentiates the loop.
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
    `safeguarded_newton` does), so that each lane's result does not depend on how long
    the others take. Under vmap the loop then runs the batch in lockstep: one test of `done`
    over every lane per iteration, and the step applied to all of them. `lax.while_loop`
    batched by vmap instead carries a per-lane predicate and iteration count and selects
    between the old and new value of every carried array in every iteration: in the planar
    spin solves at batch 512 those selects, counters and copies were 17 of the 259 fused loops
    a step ran there. Gradients: none pass through the loop (callers give it no tangents:
    `safeguarded_newton` runs it inside a custom JVP)."""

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


def newton_tolerance(dtype) -> float:
    """Relative step [1] below which a solve stops: eps^(2/3) of the dtype (4e-11 in float64,
    2e-5 in float32). The step that moved a component by less than that leaves an error of
    its square (quadratic convergence), below the dtype's rounding, and a loop that stops
    early saves most of its budget: from a warm start Newton typically needs one to three
    iterations."""
    return float(jnp.finfo(dtype).eps) ** (2.0 / 3.0)


def safeguarded_newton(residual, bracket, args, guess, iterations: int):
    """Solve residual(w, args) = 0 elementwise for w in the bracket (lo, hi) = bracket(args)
    (at most `iterations` iterations), from `guess`.

    residual must be increasing in w (elementwise, each component depending on its own w
    only) with residual(lo) <= 0 <= residual(hi). Each iteration takes the Newton step when
    it stays inside the current bracket and at least halves the last step, and bisects
    otherwise (Numerical Recipes' rtsafe), so it cannot diverge on a saturating curve, where
    plain Newton overshoots by orders of magnitude, nor stall on one: from a saturated branch
    (residual' = 1) the Newton step lands on the far end of the bracket, and from there back,
    so Newton alone can alternate between the two ends without ever shrinking the bracket.
    That happened at a force-loop start from rest on the four-wheel rover, whose tyre's
    linear zone (0.025 rad/s of front-wheel spin) is 1e-4 of the bracket.

    A component stops (keeps its value) on the Newton step that moved it by at most
    `newton_tolerance` relative: its error is then of order the tolerance squared. The loop
    is `lockstep_while`, so under vmap each lane's result is what it would be alone.

    Derivatives: a custom JVP by the implicit function theorem at the solution (w' =
    -(dr/dargs args') / (dr/dw)); the loop is never differentiated, and the tangents of
    `guess` are ignored. Everything traced must come in through `args` (residual and bracket
    close over nothing traced).
    """
    tol = newton_tolerance(jnp.result_type(guess))

    def step(state, a):
        # A component whose iteration has converged keeps its value (`frozen`), so under
        # vmap, where the loop runs until every lane has converged, each result is what it
        # would be alone, whatever its neighbours do.
        w, lo, hi, last, frozen = state
        r, dr = jax.jvp(lambda x: residual(x, a), (w,), (jnp.ones_like(w),))
        lo = jnp.where(r < 0, w, lo)
        hi = jnp.where(r > 0, w, hi)
        w_newton = w - r / dr
        newton = (w_newton >= lo) & (w_newton <= hi) & (2.0 * jnp.abs(w_newton - w) <= last)
        w_new = jnp.where(newton, w_newton, 0.5 * (lo + hi))
        moved = jnp.abs(w_new - w)
        frozen_new = frozen | (newton & (moved <= tol * (1.0 + jnp.abs(w))))
        return ((jnp.where(frozen, w, w_new), lo, hi, jnp.where(frozen, last, moved),
                 frozen_new), frozen_new)

    @jax.custom_jvp
    def solved(a, w_guess):
        lo, hi = bracket(a)
        w0 = jnp.clip(w_guess, lo, hi)
        # The first Newton step inside the bracket is always taken (it moves less than the
        # bracket is wide).
        state = (w0, lo, hi, 2.0 * (hi - lo), jnp.zeros(w0.shape, bool))
        return lockstep_while(step, state, a, iterations)[0]

    @solved.defjvp
    def _solved_jvp(primals, tangents):
        a, w_guess = primals
        t_a, _ = tangents
        # Named for the rollout's checkpoint policy: reverse mode keeps the solution instead
        # of running the loop again when it recomputes an interval.
        w = checkpoint_name(solved(a, w_guess), SOLVED)
        _, dr_dw = jax.jvp(lambda x: residual(x, a), (w,), (jnp.ones_like(w),))
        _, dr_da = jax.jvp(lambda a_: residual(w, a_), (a,), (t_a,))
        return w, -dr_da / dr_dw

    return solved(args, guess)
