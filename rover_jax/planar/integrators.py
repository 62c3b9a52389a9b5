"""Fixed-step integrators for the rover: an L-stable IMEX scheme (default) and classic RK4.

Why IMEX (docs/model.md section 8). The wheel-spin equation J_w w' = T(F_x) - R F_x(w) is stiff:
the tyre alone gives a rate R^2 C_x / (J_w V), 3e3 1/s at 1 m/s and 6e4 1/s at the slip
regularisation speed, and a local force loop T = K_F (F_des - F_x) multiplies it by
(K_F + R) / R, to about 6e6 1/s. Explicit RK4 needs dt < 2.8 / rate, i.e. microseconds. All
the other dynamics (suspension near 10 rad/s, chassis, arm) are slow. The mass matrix is
block diagonal in (q_b, phi) and each wheel's spin acceleration depends on its own spin rate
only, so the stiff part is two decoupled scalar equations per stage.

The scheme is ARS(2,2,2) of Ascher, Ruuth & Spiteri (1997): second order, the implicit part
L-stable and stiffly accurate, so the fast mode is damped in one step instead of chattering.
Positions, chassis and arm rates are explicit; the two wheel spin rates are implicit, each
solved by a safeguarded scalar Newton iteration whose bracket comes from |F_x| <= mu F_z.
Per step: two kinematics evaluations and two 4x4 Cholesky factorisations (the first stage's
are the previous step's last: first same as last, `imex_step_from`), four scalar solves per
wheel (two coupling sweeps in each implicit stage).

Gradients of the implicit solve use the implicit function theorem rather than the Newton
loop (`rover_jax.newton.safeguarded_newton`'s custom JVP): the loop's result is the
solution, and its derivative is -(dr/dp) / (dr/dw) of the residual r there, so neither mode
differentiates the loop, reverse mode stores nothing of it, and a forward pass evaluates no
tyre beyond the loop's own.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp

from .. import linalg
from ..newton import safeguarded_newton
from ..tyre import longitudinal_force
from . import model
from .model import State

_GAMMA = 1.0 - 2.0**-0.5
_DELTA = 1.0 - 1.0 / (2.0 * _GAMMA)
# Iteration budget of each spin Newton loop (`rover_jax.newton`: a loop stops once every
# wheel has converged, in one to three iterations from a warm start). The budget binds on a
# start from the saturated branch of a stiff tyre, whose linear zone is a small part of the
# bracket, so the solve bisects its way in: at 50x the paper's C_x near standstill, 13
# iterations left residuals of 3e-4 of the spin rate, and the rollout's end state became a
# discontinuous function of its start (a change of 1e-14 moved it by 45 continuity scales),
# which a fit's Jacobian cannot follow. 40 bisections shrink any bracket to the tolerance.
NEWTON_ITERATIONS = 40
_COUPLING_SWEEPS = 2
# Stages 2-3 are traced once (a scan) but unrolled when lowered: XLA on CPU then fuses across
# them instead of copying the loop carry every iteration. Forward-mode Jacobians compile and
# run faster with the stages as a loop, so identification uses `ROLLED_STAGES`
# (docs/design/performance.md). The coupling sweeps after the first are a Python loop: a loop
# primitive of one iteration only adds a level of nesting for every transformation to walk.
_UNROLL_STAGES = 2


def _spin_rate_fn(params, kin, law, command, classic):
    """Returns g(omega, args) = omega' and the args it closes over (as explicit inputs, so a
    stop-gradient copy can be taken)."""
    args = (kin.tread_speed, kin.normal_load, kin.mu, model.radii(params),
            model.wheel_inertias(params), params.C_x, params.v_eps, law, command)

    def g(omega, a):
        V, F_z, mu, R, J_w, C_x, v_eps, law_, cmd = a
        F = longitudinal_force(V, R * omega, F_z, mu, C_x, v_eps, classic)
        return (law_.wheel_torques(cmd, F) - R * F) / J_w

    def g_of_force(F, a):
        V, F_z, mu, R, J_w, C_x, v_eps, law_, cmd = a
        return (law_.wheel_torques(cmd, F) - R * F) / J_w

    return g, g_of_force, args


def solve_spin(params, kin, law, command, base, h, guess, classic=False,
               iterations=NEWTON_ITERATIONS):
    """Solve omega = base + h * omega'(omega) per wheel (backward-Euler-like stage), by
    `rover_jax.newton.safeguarded_newton`.

    omega'(omega) is decreasing in omega (the traction grows with spin and the torque law does
    not), so the residual is increasing and bracketed by the extreme tractions +-mu F_z.
    """
    g, g_of_force, args = _spin_rate_fn(params, kin, law, command, classic)

    def residual(w, consts):
        a, b, hh = consts
        return w - b - hh * g(w, a)

    def bracket(consts):
        a, b, hh = consts
        F_lim = a[1] * a[2]
        return b + hh * g_of_force(F_lim, a), b + hh * g_of_force(-F_lim, a)

    return safeguarded_newton(residual, bracket, (args, base, h), guess, iterations)


def _forces(params, kin, law, command, omega, classic):
    F = model.tyre_traction(params, kin, omega, classic)
    T = law.wheel_torques(command, F)
    tau_arm = law.arm_torque(command)
    return F, T, tau_arm


def _implicit_stage(params, ref, terrain, law, command, q, qbd_explicit, base, h, guess,
                    react_guess, contact_guess, classic):
    """One implicit stage: the spin rates omega = base + h omega'(omega) and the chassis rates
    qbd = qbd_explicit + h * M^-1 Q_w, solved together, where Q_w is every generalised force
    that depends on the spin rates: the tyre tractions (through the wheel centres, and as
    R_i F_xi of motor reaction) and the motors' reaction J_wi omega_i' on the chassis.

    The two are coupled through the tread speed, with contraction factor about
    h (dF_x/dV) / m, 0.007 at 1 m/s and 0.13 at standstill for dt = 1 ms: block Gauss-Seidel
    sweeps, each an exact scalar solve per wheel, converge it. The sweeps start from
    react_guess: for stage 3 stage 2's reaction, for stage 2 the reaction of the tractions at
    the step's start, so the first sweep is already off by only what the reaction changes
    over h, and two sweeps suffice. Measured (float64, 1 ms, against 6 sweeps and against
    dt = 25 us): on a 3 s open-loop run on a sine terrain, two sweeps from these guesses
    leave 8e-6 of relative error where 1 ms itself leaves 1.2e-5, while three sweeps from a
    zero stage-2 guess (the earlier scheme) left 2.2e-5 and two 2.5e-4; on the stiff
    force-loop case from rest, 8e-9 (three from zero: 1.1e-7).
    Returns (omega, omega', qbd, kin, `linalg.factor4` of M, reaction acceleration).
    """
    qbd = qbd_explicit + h * react_guess
    # The chassis block only: a full state assembled from qbd and the guess would be split
    # again inside, a concatenate and a split more for reverse mode to transpose.
    kin = model.chassis_kinematics(params, ref, terrain, jnp.split(q, [4])[0], qbd,
                                   contact_guess)
    Mf = linalg.factor4(model.mass_matrix(params, kin))

    def sweep(carry, iterations):
        omega, _, _, kin = carry
        omega = solve_spin(params, kin, law, command, base, h, omega, classic, iterations)
        spin_acc = (omega - base) / h
        F = model.tyre_traction(params, kin, omega, classic)
        react = linalg.spd_solve4(Mf, _spin_dependent_forces(params, kin, F, spin_acc))
        kin = model.with_rates(params, kin, qbd_explicit + h * react)
        return omega, spin_acc, react, kin

    # Later sweeps start next to the solution (the coupling moves it by ~1%): their loops
    # stop after an iteration or two, and the budget binds only where the first one's did.
    carry = sweep((guess, jnp.zeros_like(guess), react_guess, kin), NEWTON_ITERATIONS)
    for _ in range(_COUPLING_SWEEPS - 1):
        carry = sweep(carry, NEWTON_ITERATIONS)
    omega, spin_acc, react, kin = carry
    return omega, spin_acc, qbd_explicit + h * react, kin, Mf, react


def _spin_dependent_forces(params, kin, traction, spin_acc):
    """(4,) generalised force on q_b of everything that depends on the spin rates: the tyre
    tractions through the wheel centres and as motor reaction R_i F_xi, and the motors'
    reaction J_wi omega_i'."""
    return (model.traction_forces(kin, traction)
            + model.motor_forces(model.radii(params) * traction, jnp.zeros_like(traction[0]))
            + model.spin_reaction_force(params, spin_acc))


def _slow_acceleration(params, kin, Mf, tau_arm):
    """Chassis acceleration from the forces that do not depend on the spin rates: struts,
    gravity, Coriolis terms and the arm motor."""
    Q = model.strut_forces(kin) + model.motor_forces(jnp.zeros((2,), kin.pos.dtype), tau_arm)
    return linalg.spd_solve4(Mf, Q - model.bias_forces(params, kin))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepStart:
    """What a step evaluates at the state it starts from and does not depend on the command or
    the spin rates: the kinematics and the factored mass matrix (`linalg.factor4`). A step
    returns the next one, computed at the new state by its last stage (`imex_step_from`)."""

    kin: model.Kinematics
    Mf: tuple


def imex_start(params, ref, terrain, state: State) -> StepStart:
    """The `StepStart` of a state, evaluated from scratch."""
    kin = model.kinematics(params, ref, terrain, state.q, state.qd)
    return StepStart(kin, linalg.factor4(model.mass_matrix(params, kin)))


def imex_step(params, ref, terrain, law, command, state: State, dt, classic: bool = False) -> State:
    """One ARS(2,2,2) step of length dt with the command held (see `imex_step_from`)."""
    start = imex_start(params, ref, terrain, state)
    return imex_step_from(params, ref, terrain, law, command, state, start, dt, classic)[0]


def imex_step_from(params, ref, terrain, law, command, state: State, start: StepStart, dt,
                   classic: bool = False, unroll: int = _UNROLL_STAGES):
    """One ARS(2,2,2) step of length dt with the command held, from the state's `StepStart`.
    Returns (new state, its StepStart). unroll: 2 lowers stages 2-3 unrolled, 1 as a loop
    (see `_UNROLL_STAGES`).

    Partition: explicit = positions, and the chassis acceleration from struts, gravity,
    Coriolis terms and the arm motor; implicit = the wheel spin rates and everything that
    depends on them: the tyre tractions and the motors' reaction on the chassis, written as
    T_i = J_wi omega_i' + R_i F_xi. Treating the reaction implicitly matters: a force loop's
    torque far off its equilibrium (6e4 N m for one step from rest with K_F = 200) would
    otherwise kick the chassis for a whole step, whereas its true impulse is only J_w times
    the jump in spin rate; and with the tractions implicit a step that starts off the
    slip equilibrium (after a command change) sees the new tractions, not the old ones.

    First same as last: the scheme is stiffly accurate, so its last stage is the new state,
    and that stage's kinematics (after its last coupling sweep, at the final chassis rates)
    and factored mass matrix are the next step's first-stage ones. A rollout that carries
    them (`rover_jax.rollout`) evaluates two kinematics a step instead of three.
    """
    q, qd = state.q, state.qd
    qbd_n, w_n = jnp.split(qd, [4])
    h = _GAMMA * dt
    tau_arm = law.arm_torque(command)

    # Stage 1: explicit evaluation at the old state.
    kin1, Mf1 = start.kin, start.Mf
    a1 = _slow_acceleration(params, kin1, Mf1, tau_arm)
    # First guess of stage 2's reaction acceleration: that of the tractions at the old state
    # (with no spin acceleration). Its error is what changes over h, not the whole reaction,
    # so two sweeps converge the coupling (see `_implicit_stage`).
    F1 = model.tyre_traction(params, kin1, w_n, classic)
    r1 = linalg.spd_solve4(Mf1, _spin_dependent_forces(params, kin1, F1, jnp.zeros_like(w_n)))
    dq1 = qd
    p1 = linalg.unstack(kin1.pos)
    W_x1, X_n = jnp.stack([p1[4], p1[6]]), jnp.split(q, [1])[0]

    # Stages 2 and 3 have one structure; a two-iteration scan traces it once (half the
    # compiled code). Row i of the coefficients combines stage 1 and the previous implicit
    # stage: q_i = q_n + dt (c1 dq1 + c2 dq_prev), qbd_i^E = qbd_n + dt (c1 a1 + c2 a_prev +
    # c3 r_prev), base_i = w_n + dt c3 g_prev. The stage's kinematics and factor ride in the
    # carry, so the last stage's come out as the next step's start.
    dtype = q.dtype
    coeffs = jnp.array([[_GAMMA, 0.0, 0.0], [_DELTA, 1.0 - _DELTA, 1.0 - _GAMMA]], dtype=dtype)

    def stage(carry, c):
        dq_prev, a_prev, r_prev, g_prev, w_prev, _ = carry
        q_i = q + dt * (c[0] * dq1 + c[1] * dq_prev)
        qbd_explicit = qbd_n + dt * (c[0] * a1 + c[1] * a_prev + c[2] * r_prev)
        base = w_n + dt * c[2] * g_prev
        # The wheels' contacts are near the step's start ones, moved with the chassis.
        contact_guess = W_x1 + (jnp.split(q_i, [1])[0] - X_n)
        w_i, g_i, qbd_i, kin_i, Mf_i, r_i = _implicit_stage(
            params, ref, terrain, law, command, q_i, qbd_explicit, base, h, w_prev, r_prev,
            contact_guess, classic)
        a_i = _slow_acceleration(params, kin_i, Mf_i, tau_arm)
        dq_i = jnp.concatenate([qbd_i, w_i])
        return (dq_i, a_i, r_i, g_i, w_i, StepStart(kin_i, Mf_i)), q_i

    # Stage 2 multiplies the previous implicit stage's terms by zero (c2 = c3 = 0 in its row),
    # and r_prev enters it only as its sweeps' first guess, so any finite values do there:
    # stage 1's. Unlike zeros, they carry the tangents and batch axes that stage 3's values
    # have, so jvp and vmap transform the stage once instead of again after finding that the
    # carry's outputs differ from its inputs (the identification Jacobian traced in 3.3 s
    # against 4.0 s).
    init = (dq1, a1, r1, w_n, w_n, start)
    (dq3, _, _, _, _, start3), qs = jax.lax.scan(stage, init, coeffs, unroll=unroll)
    # Stage 3 is the new state (both tableaus are stiffly accurate).
    return State(linalg.unstack(qs)[1], dq3), start3


def rates(params, ref, terrain, law, command, state: State, classic: bool = False):
    """Full state derivative (q', q'') for explicit schemes and diagnostics."""
    kin = model.kinematics(params, ref, terrain, state.q, state.qd)
    omega = state.qd[4:]
    F, T, tau = _forces(params, kin, law, command, omega, classic)
    qbdd = model.body_acceleration(params, kin, F, T, tau)
    wdd = model.wheel_acceleration(params, F, T)
    return state.qd, jnp.concatenate([qbdd, wdd])


def rk4_step(params, ref, terrain, law, command, state: State, dt, classic: bool = False) -> State:
    """Classic explicit RK4 (a reference for non-stiff cases; unstable for stiff wheel spin)."""
    f = lambda s: rates(params, ref, terrain, law, command, s, classic)
    add = lambda s, k, c: State(s.q + c * k[0], s.qd + c * k[1])
    k1 = f(state)
    k2 = f(add(state, k1, 0.5 * dt))
    k3 = f(add(state, k2, 0.5 * dt))
    k4 = f(add(state, k3, dt))
    return State(state.q + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
                 state.qd + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]))


SCHEMES: dict[str, Callable] = {"imex": imex_step, "rk4": rk4_step}
# Schemes that can carry their first stage over from the previous step's last one:
# (start(params, ref, terrain, state), step_from(params, ref, terrain, law, command, state,
# start, dt, classic) -> (state, start)).
FIRST_SAME_AS_LAST: dict[str, tuple] = {"imex": (imex_start, imex_step_from)}
# The same with stages 2-3 lowered as a loop: faster to compile and to run under forward-mode
# Jacobians (`_UNROLL_STAGES`; `planar.rover.PLANAR_ROLLED`, which identification uses).
ROLLED_STAGES: dict[str, tuple] = {"imex": (imex_start, functools.partial(imex_step_from,
                                                                           unroll=1))}
ORDER = {"imex": 2, "rk4": 4}
