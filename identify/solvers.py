"""Least-squares solvers: Levenberg-Marquardt on the autodiff Jacobian (default), and an
optax first-order phase followed by L-BFGS on the same loss.

Both minimise 0.5 |r(x)|^2 over a chosen subset of the unknowns (`free`) and of the residual
rows (`rows`), so one compiled problem serves the fit, a states-only validation refit and
any fixed-parameter variant without recompiling.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import os

import numpy as np

from .jacobian import gram, restrict, rmatvec

_DEBUG = bool(os.environ.get("ROVER_JAX_LM_DEBUG"))


@dataclasses.dataclass
class SolveResult:
    x: np.ndarray
    cost: float
    iterations: int
    converged: bool
    message: str
    history: list  # (iteration, cost, seconds since start)
    jacobian: np.ndarray | None = None  # at the solution, rows x free columns
    residual: np.ndarray | None = None


def _restrict(r, J, rows, free):
    """The rows and free columns of (r, J)."""
    return (r if rows is None else r[rows]), restrict(J, rows, free)


def levenberg_marquardt(residual_and_jacobian: Callable, residual: Callable, x0: np.ndarray,
                        free: np.ndarray, rows: np.ndarray | None = None, max_iter: int = 50,
                        ftol: float = 1e-6, xtol: float = 1e-9, progress: Callable | None = None
                        ) -> SolveResult:
    """Levenberg-Marquardt with Marquardt's diagonal scaling and Nielsen's damping update.

    residual_and_jacobian(x) -> (r, J) over all rows and all columns, J dense or in blocks
    (`SegmentJacobian`); residual(x) -> r, which evaluates the trial points (a rejected one
    then costs no Jacobian).
    Columns with no sensitivity (a parameter the data cannot see) get a floor on their
    scaling so the step stays finite; they simply do not move.
    """
    x = np.array(x0, dtype=float)
    free = np.asarray(free)
    rows = None if rows is None else np.asarray(rows)
    sel = slice(None) if rows is None else rows
    start = time.perf_counter()
    r, J = _restrict(*residual_and_jacobian(x), rows, free)
    cost = 0.5 * float(r @ r)
    lam, nu = 1e-3, 2.0
    history = [(0, cost, time.perf_counter() - start)]
    converged, message, it = False, "maximum iterations reached", 0
    stalled = False
    for it in range(1, max_iter + 1):
        A = gram(J)
        g = rmatvec(J, r)
        d = np.diag(A).copy()
        d = np.maximum(d, 1e-12 * max(float(d.max()), 1e-300))
        while True:
            try:
                step = -np.linalg.solve(A + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                lam *= nu
                nu *= 2
                continue
            x_new = x.copy()
            x_new[free] += step
            r_new = residual(x_new)[sel]
            cost_new = 0.5 * float(r_new @ r_new) if np.all(np.isfinite(r_new)) else np.inf
            predicted = -(g @ step) - 0.5 * step @ A @ step
            rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
            if predicted <= ftol * cost and (rho <= 0 or cost - cost_new <= ftol * cost):
                # The Gauss-Newton model promises a relative decrease below ftol and the
                # function gives no more (MINPACK's ftol test, on every trial): more damping
                # only shrinks the promise. Without this test a converged solve spends a
                # dozen more evaluations raising the damping until no step is left.
                stalled = True
                break
            if rho > 0:
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                break
            if _DEBUG:
                print(f"    lm: rejected rho={rho:.3g} lambda={lam:.3g}")
            lam *= nu
            nu *= 2.0
            if lam > 1e16:
                message = "damping exhausted: no step reduces the cost"
                break
        if lam > 1e16:
            converged = True  # at a (numerically) stationary point
            break
        if stalled:
            converged, message = True, "predicted and actual relative decrease below ftol"
            if not cost_new < cost:
                break
        x_prev_cost = cost
        x = x_new
        r, J = _restrict(*residual_and_jacobian(x), rows, free)
        cost = 0.5 * float(r @ r)
        if stalled:
            break  # at the last, slightly better point
        history.append((it, cost, time.perf_counter() - start))
        if progress is not None:
            progress(it, cost)
        if _DEBUG:
            print(f"    lm: rho={rho:.3f} lambda={lam:.3g} |step|={np.linalg.norm(step):.3g}")
        if abs(x_prev_cost - cost) <= ftol * max(cost, 1e-300):
            converged, message = True, "relative cost change below ftol"
            break
        if np.linalg.norm(step) <= xtol * (np.linalg.norm(x[free]) + xtol):
            converged, message = True, "step below xtol"
            break
    return SolveResult(x=x, cost=cost, iterations=it, converged=converged, message=message,
                       history=history, jacobian=J, residual=r)


def optax_then_lbfgs(loss: Callable, x0: np.ndarray, free: np.ndarray,
                     adam_steps: int = 100, lbfgs_steps: int = 100, learning_rate: float = 1e-2,
                     tol: float = 1e-10, progress: Callable | None = None) -> SolveResult:
    """First-order phase (Adam) then L-BFGS with optax's zoom line search, on 0.5 |r|^2.

    loss(x) is a JAX-traceable function of the full unknown vector; only `free` entries move.
    Gradients are reverse mode through the checkpointed rollouts.
    """
    import jax
    import jax.numpy as jnp
    import optax

    free_idx = jnp.asarray(np.asarray(free))
    x_full = jnp.asarray(np.array(x0, dtype=float))
    start = time.perf_counter()

    def f(z):
        return loss(x_full.at[free_idx].set(z))

    z = x_full[free_idx]
    history = []
    adam = optax.adam(learning_rate)
    value_and_grad = jax.jit(jax.value_and_grad(f))

    @jax.jit
    def adam_step(z, state):
        val, g = jax.value_and_grad(f)(z)
        updates, state = adam.update(g, state, z)
        return optax.apply_updates(z, updates), state, val

    state = adam.init(z)
    for k in range(adam_steps):
        z, state, val = adam_step(z, state)
        history.append((k, float(val), time.perf_counter() - start))
        if progress is not None and k % 10 == 0:
            progress(k, float(val))
    solver = optax.lbfgs()
    vg_state = optax.value_and_grad_from_state(f)

    @jax.jit
    def lbfgs_step(z, state):
        val, g = vg_state(z, state=state)
        updates, state = solver.update(g, state, z, value=val, grad=g, value_fn=f)
        return optax.apply_updates(z, updates), state, val

    state = solver.init(z)
    converged, it = False, adam_steps
    for k in range(lbfgs_steps):
        z_new, state, val = lbfgs_step(z, state)
        it += 1
        history.append((it, float(val), time.perf_counter() - start))
        if progress is not None:
            progress(it, float(val))
        done = float(jnp.linalg.norm(z_new - z)) <= tol * (1 + float(jnp.linalg.norm(z)))
        z = z_new
        if done:
            converged = True
            break
    val, _ = value_and_grad(z)
    return SolveResult(x=np.asarray(x_full.at[free_idx].set(z)), cost=float(val), iterations=it,
                       converged=converged, message="optax adam + lbfgs", history=history)
