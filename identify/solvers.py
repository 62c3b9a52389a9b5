"""Least-squares solvers: Levenberg-Marquardt on the autodiff Jacobian (default), and an
optax first-order phase followed by L-BFGS on the same loss.

Both minimise 0.5 |r(x)|^2 over a chosen subset of the unknowns (`free`) and of the residual
rows (`rows`), so one compiled problem serves the fit, a states-only validation refit and
any fixed-parameter variant without recompiling.
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable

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


def huber_residuals(r, k):
    """(phi(r), phi'(r)) with phi(r) = r for |r| <= k and sign(r) sqrt(k (2|r| - k)) beyond
    (C^1 at k): least squares on phi(r) minimises the Huber loss of r, and Gauss-Newton on it
    (J scaled by phi'(r)) is iteratively reweighted least squares. k None: r itself."""
    if k is None:
        return r, np.ones_like(r)
    a = np.abs(r)
    s = np.sqrt(k * (2.0 * np.maximum(a, k) - k))
    big = a > k
    return np.where(big, np.sign(r) * s, r), np.where(big, k / s, 1.0)


def column_floor(d):
    """The squared column norms d (the Gram matrix's diagonal) floored at 1e-12 of the largest:
    the Levenberg-Marquardt damping and the L-BFGS Jacobi scaling both divide by them, and a
    column the data hardly see must not make either singular."""
    return np.maximum(d, 1e-12 * max(float(np.max(d)), 1e-300))


def levenberg_marquardt(residual_and_jacobian: Callable, residual: Callable, x0: np.ndarray,
                        free: np.ndarray, rows: np.ndarray | None = None, max_iter: int = 50,
                        ftol: float = 1e-6, xtol: float = 1e-9, progress: Callable | None = None,
                        lower: np.ndarray | None = None, upper: np.ndarray | None = None
                        ) -> SolveResult:
    """Levenberg-Marquardt with Marquardt's diagonal scaling and Nielsen's damping update.

    residual_and_jacobian(x) -> (r, J) over all rows and all columns, J dense or in blocks
    (`SegmentJacobian`); residual(x) -> r, which evaluates the trial points (a rejected one
    then costs no Jacobian).
    Columns with no sensitivity (a parameter the data cannot see) get a floor on their
    scaling so the step stays finite; they simply do not move.
    lower, upper: bounds on x (full length, +-inf where free): a step is projected onto
    them, and the model's predicted decrease is that of the projected step.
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
        d = column_floor(np.diag(A))
        while True:
            try:
                step = -np.linalg.solve(A + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                lam *= nu
                nu *= 2
                continue
            x_new = x.copy()
            x_new[free] += step
            if lower is not None or upper is not None:
                x_new = np.clip(x_new, -np.inf if lower is None else lower,
                                np.inf if upper is None else upper)
                step = x_new[free] - x[free]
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


def optax_then_lbfgs(value_and_grad: Callable, x0: np.ndarray, free: np.ndarray,
                     scale: np.ndarray | None = None, adam_steps: int = 10,
                     lbfgs_steps: int = 100, learning_rate: float = 0.1, ftol: float = 1e-9,
                     gtol: float = 1e-8, progress: Callable | None = None) -> SolveResult:
    """A first-order phase (optax Adam), then optax's L-BFGS with its zoom line search.

    value_and_grad(x) -> (f, g): the cost and its gradient with respect to the `free` entries
    of the full unknown vector x, host arrays (in the fit: one evaluation of the compiled
    Jacobian program, g = J^T r). Only `free` entries move. optax drives it through a
    callback: its update (memory, two-loop recursion, line search) is a small jitted program
    compiled once per solve, and every cost evaluation is the caller's compiled program, so
    nothing heavy is compiled here.

    scale: the free unknowns are optimised as z = scale * (x - x0) (default 1): with the
    Jacobian's column norms (Jacobi preconditioning) every direction has unit curvature in
    the Gauss-Newton model, which Adam's step size and L-BFGS's first step rely on.
    Stops when an iteration lowers the cost by less than ftol (relative) twice running, when
    the largest scaled gradient component is below gtol * max(1, f), or when the line search
    finds no lower point.
    """
    import jax
    import jax.numpy as jnp
    import optax

    free = np.asarray(free)
    x_ref = np.array(x0, dtype=float)
    d = np.ones(free.size) if scale is None else np.asarray(scale, dtype=float)
    start = time.perf_counter()
    count = [0]

    def host(z):
        x = x_ref.copy()
        x[free] += np.asarray(z, dtype=float) / d
        f, g = value_and_grad(x)
        count[0] += 1
        f = float(f)
        g = np.asarray(g, dtype=float) / d
        if not (np.isfinite(f) and np.all(np.isfinite(g))):
            f, g = np.inf, np.zeros_like(g)  # the line search backs off a non-finite point
        return np.float64(f), g

    shapes = (jax.ShapeDtypeStruct((), jnp.float64), jax.ShapeDtypeStruct((free.size,), jnp.float64))

    @jax.custom_vjp
    def f(z):
        return jax.pure_callback(host, shapes, z)[0]

    def f_fwd(z):
        val, g = jax.pure_callback(host, shapes, z)
        return val, g

    f.defvjp(f_fwd, lambda g, ct: (ct * g,))

    z = jnp.zeros(free.size, jnp.float64)
    val, g = host(z)
    history = [(0, float(val), time.perf_counter() - start)]
    if progress is not None:
        progress(0, float(val))
    adam = optax.adam(learning_rate)
    state = adam.init(z)
    it = 0
    for it in range(1, adam_steps + 1):
        updates, state = adam.update(jnp.asarray(g), state, z)
        z_new = optax.apply_updates(z, updates)
        val_new, g_new = host(z_new)
        if not val_new < val:  # a first-order step that does not help: on to L-BFGS
            break
        z, val, g = z_new, val_new, g_new
        history.append((it, float(val), time.perf_counter() - start))
        if progress is not None:
            progress(it, float(val))

    solver = optax.lbfgs()
    value_and_grad_state = optax.value_and_grad_from_state(f)

    @jax.jit
    def lbfgs_step(z, state):
        val, g = value_and_grad_state(z, state=state)
        updates, state = solver.update(g, state, z, value=val, grad=g, value_fn=f)
        return optax.apply_updates(z, updates), state

    state = solver.init(z)
    converged, message, small = False, "maximum iterations reached", 0
    first = it
    for it in range(first + 1, first + lbfgs_steps + 1):
        z_new, state = lbfgs_step(z, state)
        val_new = float(optax.tree_utils.tree_get(state, "value"))
        g_new = np.asarray(optax.tree_utils.tree_get(state, "grad"))
        if not val_new < val:
            converged, message = True, "the line search finds no lower point"
            break
        small = small + 1 if val - val_new <= ftol * max(val, 1e-300) else 0
        z, val, g = z_new, val_new, g_new
        history.append((it, val, time.perf_counter() - start))
        if progress is not None:
            progress(it, val)
        if small >= 2:
            converged, message = True, "relative cost change below ftol twice running"
            break
        if np.max(np.abs(g)) <= gtol * max(1.0, val):
            converged, message = True, "gradient below gtol"
            break
    x = x_ref.copy()
    x[free] += np.asarray(z) / d
    return SolveResult(x=x, cost=float(val), iterations=it, converged=converged,
                       message=f"optax adam + lbfgs: {message} ({count[0]} evaluations)",
                       history=history)
