"""Safeguarded scalar Newton with implicit-function-theorem gradients (elementwise).

The planar integrator's `solve_spin` specialised this to its wheels; the four-wheel model
needs the same solve with combined slip, so the generic part lives here (a later tidy-up
can express `solve_spin` through it; integrators.py is left as it is).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def safeguarded_newton(residual, args, lo, hi, guess, iterations: int):
    """Solve residual(w, args) = 0 elementwise for w in the bracket [lo, hi].

    residual must be increasing in w (elementwise, each component depending on its own w
    only) with residual(lo) <= 0 <= residual(hi). Each iteration takes the Newton step when
    it stays inside the current bracket and bisects otherwise, so it cannot diverge on a
    saturating curve, where plain Newton overshoots by orders of magnitude.

    The loop runs on stop-gradient inputs; one differentiable Newton step from its converged
    value carries the exact first derivative w.r.t. args (the residual vanishes there), so
    forward and reverse mode never differentiate the loop.
    """
    args_sg = jax.lax.stop_gradient(args)
    lo, hi = jax.lax.stop_gradient((lo, hi))
    ones = jnp.ones_like(lo)

    def body(_, carry):
        w, lo, hi = carry
        r, dr = jax.jvp(lambda x: residual(x, args_sg), (w,), (ones,))
        lo = jnp.where(r < 0, w, lo)
        hi = jnp.where(r > 0, w, hi)
        w_new = w - r / dr
        inside = (w_new >= lo) & (w_new <= hi)
        return jnp.where(inside, w_new, 0.5 * (lo + hi)), lo, hi

    w0 = jnp.clip(jax.lax.stop_gradient(guess), lo, hi)
    w, _, _ = jax.lax.fori_loop(0, iterations, body, (w0, lo, hi))
    w = jax.lax.stop_gradient(w)
    r, dr = jax.jvp(lambda x: residual(x, args), (w,), (ones,))
    return w - r / jax.lax.stop_gradient(dr)
