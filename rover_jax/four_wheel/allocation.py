"""Force allocation of the four-wheel rover (paper section 5, docs/model.md section 9).

Layer 1 asks for a body wrench w = (F_X, F_Y, M_z) in the body frame; each wheel i at
(a_i, b_i) from the CoM (a forward, b to the left) can put a planar force f_i = (X_i, Y_i)
on the body, inside its friction circle |f_i| <= c_i = mu_i F_zi. The wrench is linear in
the eight unknowns,

    F_X = sum_i X_i,   F_Y = sum_i Y_i,   M_z = sum_i (a_i Y_i - b_i X_i),   i.e. w = A u,

three equations for eight unknowns (the paper: "solved by optimisation"). `allocate` solves

    min_u  1/2 sum_i |f_i|^2 / c_i   subject to  A u = w,  |f_i| <= c_i,           (P)

the weighted minimum norm with weights 1/c_i: when no wheel saturates its answer is
f_i = c_i A_i^T y for a multiplier y (3,), so every wheel's share grows with its own friction
limit and a pure force demand uses the same fraction of every wheel's friction. When (P) is
infeasible (the wrench is outside what the friction circles allow) it returns the allocation
of smallest wrench residual |S (w - A u)| (S = diag(1, 1, 1/ell), ell the RMS wheel distance
from the CoM, so a moment counts like a force at that arm), among those the smallest weighted
norm, and reports the residual.

How. The dual of (P) in y is three-dimensional and smooth: the friction circle turns each
wheel's quadratic into a Huber function of |A_i^T y|,

    D(y) = y.w - sum_i c_i hub(|A_i^T y|),  hub(r) = r^2/2 (r <= 1), r - 1/2 (r > 1),

and f_i = c_i z_i / max(1, |z_i|) with z_i = A_i^T y (|z_i| > 1: wheel i saturated, at its
limit along z_i). D is C^1 and piecewise C^2, so a damped (semismooth) Newton method on three
unknowns converges in a handful of iterations; unsaturated wheels give the weighted minimum
norm at the first step. Infeasibility needs care: D is then unbounded. We therefore first solve
the problem with the equality relaxed, min 1/2 u^T W u + |S(Au - w)|^2 / (2 eps) over the
circles (its dual is D - eps/2 |y|^2, always bounded). That relaxed problem is exact for the
infeasible case, not an approximation of it: once every wheel is saturated its optimality
conditions are homogeneous in y, f_i = c_i z_i / |z_i| with y parallel to S^2 r, which are the
conditions of the minimum-residual allocation for any eps > 0. In the feasible case its
residual is eps |y|, so it is then polished by Newton steps on D itself (eps = 0), which
converge to A u = w to rounding; if they do not, the demand is infeasible and the relaxed
result is kept.

Gradients. The iterations run on stop-gradient inputs inside `lax.fori_loop`; one Newton step
from the converged multiplier, taken with gradients, carries the implicit-function-theorem
derivative of the solution (as the integrators do for the wheel-spin solve), so reverse mode
stores nothing of the loop. Its value is added as (step - stop_gradient(step)), so the value
returned is the converged one. The derivative is that of the smooth piece the solution is on;
it jumps where a wheel enters or leaves saturation.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..linalg import spd_solve3

__all__ = ["Allocation", "wrench_matrix", "body_wrench", "weighted_min_norm", "allocate",
           "NEWTON_ITERATIONS", "POLISH_ITERATIONS"]

NEWTON_ITERATIONS = 12
POLISH_ITERATIONS = 8
_LINE_SEARCH = 16  # step sizes 1, 1/2, ..., 2^-15, tried at once
_ARMIJO = 1e-4
_GROWTH = 4.0


class Allocation(NamedTuple):
    """force (4, 2) wheel forces (X_i, Y_i) on the body, body frame [N]; residual (3,)
    w - A u [N, N, N m]; utilisation (4,) |f_i| / c_i; feasible: the demanded wrench was met
    within rounding; multiplier (3,) the dual y (|A_i^T y| > 1: wheel i at its limit)."""

    force: jax.Array
    residual: jax.Array
    utilisation: jax.Array
    feasible: jax.Array
    multiplier: jax.Array


def wrench_matrix(positions) -> jax.Array:
    """A (3, 8): body wrench (F_X, F_Y, M_z) of u = (X_1, Y_1, ..., X_4, Y_4).
    positions: (4, 2) wheel contact points (a_i, b_i) from the CoM, body frame [m]."""
    a, b = positions[:, 0], positions[:, 1]
    one, zero = jnp.ones_like(a), jnp.zeros_like(a)
    cols_x = jnp.stack([one, zero, -b])  # (3, 4): wrench of a unit X_i
    cols_y = jnp.stack([zero, one, a])
    return jnp.stack([cols_x, cols_y], axis=-1).reshape(3, -1)


def body_wrench(forces, positions) -> jax.Array:
    """(F_X, F_Y, M_z) (3,) of wheel forces (4, 2) at positions (4, 2)."""
    return wrench_matrix(positions) @ forces.reshape(-1)


def _norm(z):
    """|z| over the last axis, with a finite gradient at z = 0."""
    zz = jnp.sum(z * z, axis=-1)
    safe = jnp.where(zz > 0, zz, 1.0)
    return jnp.where(zz > 0, jnp.sqrt(safe), 0.0)


class _Problem(NamedTuple):
    """Scaled data: Ab (4, 3, 2) the blocks S A_i; wb (3,) S w; c (4,) limits; eps."""

    Ab: jax.Array
    wb: jax.Array
    c: jax.Array


def _scaled(w, positions, limits, moment_scale):
    A = wrench_matrix(positions)
    ell = (jnp.sqrt(jnp.mean(jnp.sum(positions * positions, axis=-1)))
           if moment_scale is None else jnp.asarray(moment_scale, A.dtype))
    s = jnp.stack([jnp.ones_like(ell), jnp.ones_like(ell), 1.0 / ell])
    Ab = (s[:, None] * A).reshape(3, 4, 2).transpose(1, 0, 2)  # (4, 3, 2)
    return _Problem(Ab, s * w, limits), s


def _wheel_forces(pb: _Problem, y):
    z = jnp.einsum("ikj,k->ij", pb.Ab, y)  # (4, 2) = A_i^T y
    r = _norm(z)
    return pb.c[:, None] * z / jnp.maximum(1.0, r)[:, None], z, r


def _dual(pb: _Problem, eps, y):
    """D(y) - eps/2 |y|^2 (to be maximised)."""
    _, _, r = _wheel_forces(pb, y)
    hub = jnp.where(r <= 1.0, 0.5 * r * r, r - 0.5)
    return y @ pb.wb - 0.5 * eps * (y @ y) - jnp.sum(pb.c * hub)


def _gradient_and_curvature(pb: _Problem, eps, y, floor):
    """Gradient of the dual, S(w - A u) - eps y, and its negated Hessian (3, 3) + floor I."""
    f, z, r = _wheel_forces(pb, y)
    grad = pb.wb - eps * y - jnp.einsum("ikj,ij->k", pb.Ab, f)
    n = z / jnp.maximum(r, 1e-300)[:, None]
    eye2 = jnp.eye(2, dtype=y.dtype)
    sat = (r > 1.0)[:, None, None]
    Hw = jnp.where(sat, (eye2 - n[:, :, None] * n[:, None, :]) / jnp.maximum(r, 1.0)[:, None, None],
                   eye2)
    curv = jnp.einsum("i,ikj,ijl,iml->km", pb.c, pb.Ab, Hw, pb.Ab)
    curv = curv + (eps + floor) * jnp.eye(3, dtype=y.dtype)
    return grad, curv


def _newton(pb: _Problem, eps, y0, iterations: int, floor):
    """Damped Newton ascent on the dual with a vectorised backtracking line search.

    A step size is accepted if it satisfies Armijo's condition on D, or if it reduces the
    gradient norm (the wrench residual, in the polish phase) without lowering D by more than
    its rounding. The second test matters at the end: the last steps change D by less than
    its rounding, so Armijo alone would stall at a residual of about sqrt(rounding), while the
    gradient they remove is still well resolved."""
    alphas = 0.5 ** jnp.arange(_LINE_SEARCH, dtype=y0.dtype)

    def grad_norm(y):
        return _norm(_gradient_and_curvature(pb, eps, y, floor)[0])

    def body(_, y):
        grad, curv = _gradient_and_curvature(pb, eps, y, floor)
        p = spd_solve3(curv, grad)
        # Trust region relative to |y|: on the saturated piece the dual is nearly flat along y
        # itself (curvature eps only), so a Newton step can be many orders of magnitude longer
        # than the scale on which the wheels' directions change. Growing |y| by at most a
        # factor 1 + _GROWTH per iteration reaches the infeasible optimum (|y| ~ |r| / eps) in
        # a few iterations without leaving the line search's range.
        p = p * jnp.minimum(1.0, _GROWTH * (_norm(y) + 1.0) / jnp.maximum(_norm(p), 1e-300))
        D0, g0 = _dual(pb, eps, y), _norm(grad)
        ys = y + alphas[:, None] * p
        trial = jax.vmap(lambda yt: _dual(pb, eps, yt))(ys)
        trial_g = jax.vmap(grad_norm)(ys)
        rounding = 64.0 * jnp.finfo(y.dtype).eps * (jnp.abs(D0) + jnp.abs(trial))
        ok = ((trial >= D0 + _ARMIJO * alphas * (grad @ p))
              | ((trial_g <= (1.0 - _ARMIJO * alphas) * g0) & (trial >= D0 - rounding)))
        k = jnp.argmax(ok)
        return jnp.where(jnp.any(ok), ys[k], y)

    return jax.lax.fori_loop(0, iterations, body, y0)


def weighted_min_norm(w, positions, limits) -> jax.Array:
    """Forces (4, 2) of the weighted minimum norm, friction circles ignored (the first step of
    `allocate`): u = C A^T (A C A^T)^-1 w with C = diag(c_i) per force component.
    Meets A u = w exactly whenever at least two wheels have c_i > 0 (A C A^T invertible)."""
    A = wrench_matrix(positions)
    c2 = jnp.repeat(limits, 2)
    y = spd_solve3((A * c2) @ A.T, w)
    return (c2 * (A.T @ y)).reshape(4, 2)


def allocate(w, positions, limits, *, moment_scale=None, eps: float | None = None,
             iterations: int = NEWTON_ITERATIONS, polish: int = POLISH_ITERATIONS) -> Allocation:
    """Wheel forces for the body wrench w under the friction circles (module doc, problem P).

    w: (3,) demanded (F_X, F_Y, M_z), body frame [N, N, N m]; positions: (4, 2) wheel contact
    points (a_i, b_i) from the CoM [m]; limits: (4,) c_i = mu_i F_zi >= 0 [N].
    moment_scale: ell [m] of the residual metric (default: RMS wheel distance from the CoM);
    eps: final relaxation relative to sum c_i (default 1e-9 in float64, 1e-4 in float32),
    reached from 1e-3 by factors of 100 (warm-started continuation); the result depends on
    it only when the demand is infeasible and the best allocation leaves a wheel below its
    limit (a flat face of the achievable set), with an error of order eps sum c_i;
    iterations: Newton iterations per continuation stage; polish: Newton iterations of the
    exact (eps = 0) phase. All three are static.
    Pure and jittable; vmap over any argument; differentiable in w, positions and limits.
    """
    w = jnp.asarray(w)
    dtype = jnp.result_type(w, positions, limits)
    w, positions, limits = (jnp.asarray(v, dtype) for v in (w, positions, limits))
    if eps is None:
        eps = 1e-9 if dtype == jnp.float64 else 1e-4
    stages = max(1, int(round(math.log10(1e-3 / eps) / 2.0)) + 1)
    schedule = jnp.asarray(eps * 100.0 ** np.arange(stages - 1, -1, -1), dtype)
    pb, s = _scaled(w, positions, limits, moment_scale)
    pb_sg = jax.lax.stop_gradient(pb)
    scale = jnp.maximum(jnp.sum(pb_sg.c), jnp.finfo(dtype).tiny)
    # The polish phase has no relaxation; a floor far below the smallest wheel curvature keeps
    # its Newton system solvable when every wheel is saturated (the dual is then flat along y).
    floor = jnp.finfo(dtype).eps * scale

    y0 = jnp.zeros((3,), dtype)
    y_relaxed = jax.lax.fori_loop(
        0, stages, lambda k, y: _newton(pb_sg, schedule[k] * scale, y, iterations, floor), y0)
    eps_abs = schedule[-1] * scale
    y_polished = _newton(pb_sg, 0.0, y_relaxed, polish, floor)

    def residual(pb_, y):
        f, _, _ = _wheel_forces(pb_, y)
        return pb_.wb - jnp.einsum("ikj,ij->k", pb_.Ab, f)

    # Feasible: the polish met the wrench. Otherwise the relaxed solution is the answer (on an
    # infeasible demand the polish only drifts along the unbounded dual, and its iterate is no
    # stationary point of either problem, so the derivative step below would be wrong there).
    r_polished = _norm(residual(pb_sg, y_polished))
    feasible = r_polished <= 10.0 * jnp.sqrt(jnp.finfo(dtype).eps) * scale
    y_star = jnp.where(feasible, y_polished, y_relaxed)

    # One differentiable Newton step from the solution: its derivative is the implicit one of
    # the problem the solution solves (the exact dual when feasible, the relaxed one if not).
    eps_d = jnp.where(feasible, 0.0, eps_abs)
    y_sg = jax.lax.stop_gradient(y_star)
    grad, curv = _gradient_and_curvature(pb, eps_d, y_sg, floor)
    step = spd_solve3(curv, grad)
    y = y_sg + (step - jax.lax.stop_gradient(step))

    f, _, r = _wheel_forces(pb, y)
    res = w - wrench_matrix(positions) @ f.reshape(-1)
    util = _norm(f) / jnp.maximum(limits, jnp.finfo(dtype).tiny)
    return Allocation(force=f, residual=res, utilisation=util, feasible=feasible, multiplier=y)
