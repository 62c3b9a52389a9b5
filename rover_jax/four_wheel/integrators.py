"""Integrators for the four-wheel rover: ARS(2,2,2) IMEX (default) and classic RK4.

Stiffness. The wheel spins are as stiff as on the planar rover (rate R^2 C_x / (J_w V),
3e3 1/s at 1 m/s, times (K_F + R) / R under a force loop), so they are implicit. Unlike the
planar chassis, whose slow forces (struts, gravity) dominate, every force on the body here
is a tyre force, and near standstill those are stiff too: the side force is a lateral
damper of rate 4 C_y / (m v_eps) = 1.3e3 1/s on the body, and on yaw the side forces at
a_i and the tractions at b_i give sum_i (C_y a_i^2 + C_x b_i^2) / (I_z v_eps) = 3.8e3 1/s,
so an explicit body would sit at h * rate = 3.8 at dt = 1 ms, outside RK2's stability
interval. Hence the whole velocity (body twist and spins) is implicit and
only the positions and the load-transfer lag are explicit (IMEX partition by component,
as the planar `imex_step`; ARS(2,2,2), second order, L-stable and stiffly accurate).

Each implicit stage solves, for x = (v (3), w (4)) = (X', Y', yaw', spin rates),

    v = v_b + h a(v, w),   w = w_b + h g(v, w),

by Newton on v with the spins eliminated: for every trial v the spins are solved exactly,
wheel by wheel, by the safeguarded scalar Newton of `rover_jax.newton` (bracket from
|F_x| <= mu F_z, as the planar spin solve, with combined slip), and the step for v uses
the Schur complement of the coupled 7x7 Jacobian, i.e. the exact Jacobian of the reduced
residual. v is kept in its own bracket v_b +- h (sum mu F_z) / (m, m, I_z / r) (no tyre
can push harder), which tames the first iterate after a command change. Three Newton
steps on v reach rounding from the explicit predictor (the reduced residual is nearly
linear once the spins follow). Gradients: the loops run on stop-gradient values and one
differentiable Newton step of the full coupled system from the solution carries the exact
first derivatives (implicit function theorem), so reverse mode stores nothing of them.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from ..linalg import solve3
from ..newton import safeguarded_newton
from . import model
from .model import FourWheelState

_GAMMA = 1.0 - 2.0**-0.5
_DELTA = 1.0 - 1.0 / (2.0 * _GAMMA)
# Budgets of the spin solves (each stops once converged, `rover_jax.newton`): the first of
# a stage, and those after each body Newton step. A start on a saturated branch (a force
# loop switching on at rest) needs up to about twenty bisections and Newton steps, since
# the front tyre's linear zone is 1e-4 of the bracket; with 12 and 4 the solve stopped
# short there and the loop torques chattered to 1e5 N m at 1 ms.
SPIN_ITERATIONS = 40
SPIN_WARM_ITERATIONS = 40
BODY_ITERATIONS = 3  # Newton steps on the body twist per stage


def _newton_direction(Jm, r):
    """Full Newton step dx = Jm^-1 r of the coupled 7x7 system through the Schur complement;
    the spin block of Jm is diagonal (each wheel's residual involves its own spin only)."""
    A, B, C = Jm[:3, :3], Jm[:3, 3:], Jm[3:, :3]
    D = jnp.diagonal(Jm[3:, 3:])
    S = A - B @ (C / D[:, None])
    dv = solve3(S, r[:3] - B @ (r[3:] / D))
    dw = (r[3:] - C @ dv) / D
    return jnp.concatenate([dv, dw])


def _stage_solve(p, ref, terrain, law, command, q, acc, base, h, guess, load_transfer,
                 classic):
    """Solve x = base + h f_I(x) at configuration q; returns x (7,) = (v, w)."""
    F_z = model.normal_loads(p, ref, acc, load_transfer)
    mu = model.wheel_friction(p, terrain, q)
    delta = law.steering(command)
    # Everything the residuals depend on, as one explicit argument so that the loops can
    # run on a stop-gradient copy.
    args = (p, F_z, mu, q[2], delta, law, command, base, h)

    def full_residual(x, a):
        p_, F_z_, mu_, yaw, delta_, law_, cmd, base_, h_ = a
        V, V_l = model.wheel_velocities(p_, yaw, x[:3], delta_)
        F_x, F_y = model.tyre_forces(p_, V, V_l, x[3:], F_z_, mu_, classic)
        T = law_.wheel_torques(cmd, F_x)
        vd = model.generalized_forces(p_, yaw, delta_, F_x, F_y) / model.mass_diagonal(p_)
        wd = (T - model.radii(p_) * F_x) / model.spin_inertias(p_)
        return x - base_ - h_ * jnp.concatenate([vd, wd])

    a_sg = jax.lax.stop_gradient(args)
    p_sg, F_z_sg, mu_sg, yaw_sg, delta_sg, law_sg, cmd_sg, base_sg, h_sg = a_sg
    F_lim = mu_sg * F_z_sg

    def spin_rate_of_force(F, p_, law_, cmd_):
        return (law_.wheel_torques(cmd_, F) - model.radii(p_) * F) / model.spin_inertias(p_)

    w_lo = base_sg[3:] + h_sg * spin_rate_of_force(F_lim, p_sg, law_sg, cmd_sg)
    w_hi = base_sg[3:] + h_sg * spin_rate_of_force(-F_lim, p_sg, law_sg, cmd_sg)

    def spin_residual(w, sa):
        # Every traced value comes in through sa: the solver's loop is batched by a rule of
        # its own, which sees only its arguments.
        V, V_l, _, _, p_, F_z_, mu_, base_w, h_, law_, cmd_ = sa
        F_x, _ = model.tyre_forces(p_, V, V_l, w, F_z_, mu_, classic)
        return w - base_w - h_ * spin_rate_of_force(F_x, p_, law_, cmd_)

    def spins(v, w_guess, iterations):
        V, V_l = model.wheel_velocities(p_sg, yaw_sg, v, delta_sg)
        sa = (V, V_l, w_lo, w_hi, p_sg, F_z_sg, mu_sg, base_sg[3:], h_sg, law_sg, cmd_sg)
        return safeguarded_newton(spin_residual, lambda sa: sa[2:4], sa, w_guess, iterations)

    a, b = model.wheel_positions(p_sg)
    F_sum = jnp.sum(F_lim)
    reach = h_sg * jnp.stack([F_sum, F_sum, jnp.sum(F_lim * jnp.sqrt(a * a + b * b))]) \
        / model.mass_diagonal(p_sg)
    v_lo, v_hi = base_sg[:3] - reach, base_sg[:3] + reach
    jac = jax.jacfwd(full_residual)

    guess = jax.lax.stop_gradient(guess)
    v = jnp.clip(guess[:3], v_lo, v_hi)
    w = spins(v, guess[3:], SPIN_ITERATIONS)

    def body(_, vw):
        v, w = vw
        x = jnp.concatenate([v, w])
        dx = _newton_direction(jac(x, a_sg), full_residual(x, a_sg))
        v = jnp.clip(v - dx[:3], v_lo, v_hi)
        return v, spins(v, w, SPIN_WARM_ITERATIONS)

    v, w = jax.lax.fori_loop(0, BODY_ITERATIONS, body, (v, w))
    x = jax.lax.stop_gradient(jnp.concatenate([v, w]))
    # One differentiable Newton step of the coupled system from the solution (IFT).
    Jm = jax.lax.stop_gradient(jac(x, a_sg))
    return x - _newton_direction(Jm, full_residual(x, args))


def imex_step(p, ref, terrain, law, command, state: FourWheelState, dt, classic: bool = False,
              load_transfer: bool = False) -> FourWheelState:
    """One ARS(2,2,2) step of length dt with the command held.

    Explicit: positions q (rate qd) and the load-transfer lag acc. Implicit: the velocities
    qd = (X', Y', yaw', spins), whose rates are all tyre-driven.
    """
    q, qd, acc = state.q, state.qd, state.acc
    h = _GAMMA * dt
    f1 = model.evaluate(p, ref, terrain, law, command, state, load_transfer, classic)
    accd1 = model.acc_rate(p, state, f1.vd, load_transfer)
    imp1 = jnp.concatenate([f1.vd, f1.wd])  # only a predictor for stage 2's solve

    # Stages 2 and 3 share one structure, traced once by a two-row scan (as the planar
    # step): q_i = q_n + dt (c0 qd_n + c1 qd_prev), acc likewise, base_i = qd_n + dt c2 f_prev.
    dtype = q.dtype
    coeffs = jnp.array([[_GAMMA, 0.0, 0.0], [_DELTA, 1.0 - _DELTA, 1.0 - _GAMMA]], dtype=dtype)

    def stage(carry, c):
        qd_prev, accd_prev, imp_prev = carry
        q_i = q + dt * (c[0] * qd + c[1] * qd_prev)
        acc_i = acc + dt * (c[0] * accd1 + c[1] * accd_prev)
        base = qd + dt * c[2] * imp_prev
        x_i = _stage_solve(p, ref, terrain, law, command, q_i, acc_i, base, h,
                           base + h * imp_prev, load_transfer, classic)
        imp_i = (x_i - base) / h
        accd_i = model.acc_rate(p, FourWheelState(q_i, x_i, acc_i), imp_i[:3], load_transfer)
        return (x_i, accd_i, imp_i), (q_i, x_i, acc_i)

    # Stage 2 multiplies the previous stage's rates by zero (c1 = 0 in its row), so any finite
    # values do there: stage 1's, which carry the tangents and batch axes that stage 3's have,
    # so jvp and vmap transform the stage once (as the planar step).
    init = (qd, accd1, imp1)
    _, (qs, xs, accs) = jax.lax.scan(stage, init, coeffs)
    return FourWheelState(q=qs[1], qd=xs[1], acc=accs[1])


def rk4_step(p, ref, terrain, law, command, state: FourWheelState, dt, classic: bool = False,
             load_transfer: bool = False) -> FourWheelState:
    """Classic explicit RK4 (a reference: stable only for dt well below the tyre time scales,
    about 1e-4 s at 1 m/s and 1e-5 s near standstill or under a force loop)."""
    f = lambda s: model.rates(p, ref, terrain, law, command, s, load_transfer, classic)
    add = lambda s, k, c: jax.tree_util.tree_map(lambda a, b: a + c * b, s, k)
    k1 = f(state)
    k2 = f(add(state, k1, 0.5 * dt))
    k3 = f(add(state, k2, 0.5 * dt))
    k4 = f(add(state, k3, dt))
    return jax.tree_util.tree_map(lambda s, a, b, c, d: s + dt / 6 * (a + 2 * b + 2 * c + d),
                                  state, k1, k2, k3, k4)


SCHEMES: dict[str, Callable] = {"imex": imex_step, "rk4": rk4_step}
ORDER = {"imex": 2, "rk4": 4}
