"""The two-layer controller of docs/model.md section 6 (paper section 3, eq 45-68).

Layer 1, modified multiple impedance control (eq 45-60), computes the actuated generalised
forces Q_act = (F_X, tau_theta, tau_arm) for the task x~ = (X, theta, z_ee) from the
controller model H q_b'' + C + G = Gamma^T Q_act of the chassis+arm block q_b = (X, Z, theta,
psi), with H, C, G taken from the simulator's own kinematics at the measured state (C holds the
Coriolis terms minus the strut spring and damper forces, G gravity).

Layer 2, local explicit force control (eq 61, 67): desired tractions from B^-1 (F_X, tau_theta)
with B from the model's kinematics, limited at the friction limit mu F_z, then the P force loop
T_i = K_F,i (F_i^des - F_xi). With the ideal sensor the loop runs inside every integrator stage
(`actuators.ForceLoop`, the stiff part the IMEX scheme handles); with the estimator of eq 35-36
it is a discrete loop closed once per control period.

Two places where the paper's formulas cannot be used as written, both options here:

1. J# (eq 53). The paper substitutes q_b'' = J# (x~'' - J' q_b') into the equations of motion,
   the minimum-norm joint acceleration. But Z is passive: its acceleration is set by the
   suspension, not chosen by the controller, so the true q_b'' differs from J#(.) by a
   null-space motion and eq 60 then holds only approximately. `inverse="consistent"` (default)
   replaces J# by the inverse that also satisfies the passive row of the dynamics,
   [J; H_Z] q_b'' = [x~'' - J' q_b'; -(C_Z + G_Z)], which makes eq 60 exact on the controller
   model; `inverse="paper"` is eq 53 verbatim.
2. B (eq 61). On level ground both tractions act at nearly the CoM height (the moment arm of a
   traction about the CoM through wheel centre and motor reaction is the CoM height above the
   contact, which differs between the wheels only by L0 sin(theta0 + theta), about 1 mm), so B
   is close to singular: cond(B) ~ 4e3. An exact inverse asks for huge opposing tractions that
   saturate at mu F_z and wreck the X force. The split here gives the X force priority and
   regularises only the nearly-singular "difference" mode (see `traction_split`); with it the
   pitch moment realised is essentially h F_X: pitch is not controllable through traction on
   level ground, as the metrics and docs/controller.md report.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import linalg
from ..closed_loop import ClosedLoopResult, Gains
from ..linalg import small_matmul as mm
from ..rollout import rollout, uniform_inputs
from ..terrain import Terrain
from ..trajectories import Trajectory, evaluate
from . import model
from .actuators import ForceLoop
from .model import State, StaticRef
from .params import Params
from .statics import initial_state, static_equilibrium

# Gamma (eq 45, 50): the actuated coordinates (X, theta, psi) of q_b = (X, Z, theta, psi).
GAMMA = ((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def diagonal_gains(M_des=1.0, K_d=20.0, K_p=200.0, K_F=200.0, dtype=None) -> Gains:
    """Diagonal gains from scalars or (3,)/(2,) vectors."""
    dtype = dtype or jnp.result_type(float)
    d3 = lambda v: jnp.diag(jnp.broadcast_to(jnp.asarray(v, dtype), (3,)))
    return Gains(d3(M_des), d3(K_d), d3(K_p), jnp.broadcast_to(jnp.asarray(K_F, dtype), (2,)))


def paper_gains(dtype=None) -> Gains:
    """The paper's gains (section 4): M_des = I, K_d = 20 I, K_p = 200 I, K_F = 200."""
    return diagonal_gains(1.0, 20.0, 200.0, 200.0, dtype)


# Motor torque limits [N m] (front, rear). The paper gives none; these are about 1.4 times the
# friction-limited torque R_i mu F_z,i at rest. They limit the demands (|F_i^des| <= T_max,i /
# R_i, the torque at the slip equilibrium) rather than the loop's instantaneous torque: a
# smooth saturation inside the loop (`smooth_torque_limit=True`, actuators.ForceLoop's tanh)
# has a linear zone only T_max / K_F = 0.75 N wide, which the integrator's fixed 8-iteration
# bracketed Newton solve of the spin rate does not resolve; the torques then bang between the
# limits from the first step (see docs/controller.md).
DEFAULT_T_MAX = (150.0, 450.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Limits and options. T_max (2,) [N m] motor torque limits (smooth tanh, inf = none);
    friction_use: fraction of mu F_z the demanded tractions are clipped to (0.9: the paper
    Dugoff force reaches mu F_z only at infinite slip); split_damping [m]: regularisation
    length lambda of the traction split (0 = exact B^-1, which diverges on level ground; 1 m
    gives the nearly-singular difference mode at most beta/lambda^2 ~ 1e-3 N per N m of pitch
    demand, so it does not eat the friction budget of the X force); inverse: "consistent"
    or "paper" (see module doc); sensor: "ideal" (continuous force loop on the model's tyre
    force) or "estimator" (eq 35-36, discrete, once per control period)."""

    T_max: jax.Array = dataclasses.field(default_factory=lambda: jnp.array(DEFAULT_T_MAX))
    friction_use: jax.Array = dataclasses.field(default_factory=lambda: jnp.asarray(0.9))
    split_damping: jax.Array = dataclasses.field(default_factory=lambda: jnp.asarray(1.0))
    inverse: str = dataclasses.field(default="consistent", metadata=dict(static=True))
    sensor: str = dataclasses.field(default="ideal", metadata=dict(static=True))
    smooth_torque_limit: bool = dataclasses.field(default=False, metadata=dict(static=True))


class Command(NamedTuple):
    """What the controller holds over one control period (a pytree, so the rollout can
    record it). force: (2,) F^des [N]; tau_arm [N m]; torque: (2,) wheel torques [N m] (used
    by the estimator mode only); t [s] start of the period; cond_B; x, x_d: (3,) task and
    desired task at t."""

    force: jax.Array
    tau_arm: jax.Array
    torque: jax.Array
    t: jax.Array
    cond_B: jax.Array
    x: jax.Array
    x_d: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TwoLayerLaw:
    """Actuator law for `rollout`: the layer-2 force loop (ideal sensor) inside every stage,
    or the held torques of the discrete estimator loop."""

    K_F: jax.Array
    T_max: jax.Array
    sensor: str = dataclasses.field(default="ideal", metadata=dict(static=True))

    def wheel_torques(self, command: Command, traction):
        if self.sensor == "estimator":
            return command.torque + 0.0 * traction
        loop = ForceLoop(K_F=self.K_F, T_max=self.T_max)
        return loop.wheel_torques(command.force, traction)

    def arm_torque(self, command: Command):
        return command.tau_arm


class ControllerStats(NamedTuple):
    """Policy state, accumulated over the run. Counts are floats (control periods)."""

    friction_saturations: jax.Array  # (2,) periods in which a demand hit the friction limit
    torque_saturations: jax.Array  # (2,) periods a torque limit bound (demand limit, or the
    #                               settled loop torque > 90% of T_max with the smooth limit)
    cond_min: jax.Array
    cond_max: jax.Array
    sq_error: jax.Array  # (3,) integral of the squared task error [unit^2 s]
    periods: jax.Array
    prev_force: jax.Array  # (2,) last F^des
    prev_torque: jax.Array  # (2,) last wheel torque command (estimator)
    prev_omega: jax.Array  # (2,) wheel rates at the last period (estimator)


def init_stats(state0: State) -> ControllerStats:
    dtype = state0.q.dtype
    z2 = jnp.zeros((2,), dtype)
    return ControllerStats(z2, z2, jnp.asarray(jnp.inf, dtype), jnp.asarray(0.0, dtype),
                           jnp.zeros((3,), dtype), jnp.asarray(0.0, dtype), z2, z2,
                           state0.qd[4:])


# ---------------------------------------------------------------------------- layer 1


def solve_small(A, b):
    """A^-1 b for a small (n, n) A, b (n,) or (n, k), through `inverse_small`."""
    return mm(inverse_small(A), b)


@jax.custom_jvp
def inverse_small(A):
    """A^-1 of a small (n, n) A: Gauss-Jordan with partial pivoting, unrolled. Batched LAPACK
    calls for 3x3 and 4x4 systems cost more than the arithmetic, on CPU and GPU alike, and
    they dominate a vmapped control step.

    Its derivative is -A^-1 A' A^-1 (products only), not that of the elimination: reverse
    mode through the pivoting's row gathers (scatters) and divisions was 15% of a closed-loop
    gradient; the same derivative through `lax.custom_linear_solve` (one more elimination
    for the tangent and one for the cotangent) was no faster."""
    return _eliminate(A, jnp.eye(A.shape[0], dtype=A.dtype))


@inverse_small.defjvp
def _inverse_small_jvp(primals, tangents):
    (A,), (dA,) = primals, tangents
    X = inverse_small(A)
    return X, -mm(mm(X, dA), X)


def _eliminate(A, b):
    """Gauss-Jordan elimination of [A | b] with partial pivoting (see `inverse_small`)."""
    n = A.shape[0]
    vec = b.ndim == 1
    M = jnp.concatenate([A, b[:, None] if vec else b], axis=1)
    rows = jnp.arange(n)
    for k in range(n):
        piv = k + jnp.argmax(jnp.abs(M[k:, k]))
        perm = jnp.where(rows == k, piv, jnp.where(rows == piv, k, rows))
        M = M[perm]
        pivot_row = M[k] / M[k, k]
        factor = jnp.where(rows == k, 0.0, M[:, k])
        M = M - factor[:, None] * pivot_row[None, :]
        M = M.at[k].set(pivot_row)
    x = M[:, n:]
    return x[:, 0] if vec else x


def controller_model(params: Params, ref: StaticRef, terrain: Terrain, q, qd, start=None):
    """Kinematics and the controller model (H, C, G) of q_b at the measured state (eq 22, 51).

    H (4,4) the mass matrix (wheel masses included); C (4,) Coriolis/centripetal terms minus
    the strut spring and damper forces; G (4,) gravity. start: the integrator's evaluation at
    this state (`integrators.StepStart`), whose kinematics and mass matrix are then reused.
    """
    if start is None:
        kin = model.kinematics(params, ref, terrain, q, qd)
        H = model.mass_matrix(params, kin)
    else:
        kin, H = start.kin, start.Mf[0]
    G = model.bias_forces(params, dataclasses.replace(kin, kappa=jnp.zeros_like(kin.kappa)))
    C = model.bias_forces(params, kin) - G - model.strut_forces(kin)
    return kin, H, C, G


def task(kin: model.Kinematics, q, qd):
    """Task x~ = (X, theta, z_ee) (3,), J = dx~/dq_b (3, 4) and J' q_b' (3,).

    The end effector is at distance L along the arm and the arm CoM at L/2, so
    z_ee = 2 z_arm - z_c: its Jacobian and velocity-product term come from the model's own.
    """
    pos, jac, kappa = linalg.unstack(kin.pos), linalg.unstack(kin.jac), linalg.unstack(kin.kappa)
    z_ee = 2.0 * pos[3] - pos[1]
    x = jnp.stack([pos[0], linalg.unstack(q)[2], z_ee])
    e_theta = jnp.array([0.0, 0.0, 1.0, 0.0], kin.jac.dtype)
    J = jnp.stack([jac[0], e_theta, 2.0 * jac[3] - jac[1]])
    Jd_qd = jnp.stack([kappa[0], jnp.zeros_like(kappa[0]), 2.0 * kappa[3] - kappa[1]])
    return x, J, Jd_qd


def generalised_inverse(J, H, inverse: str = "consistent"):
    """(P (4,3), p (4,)) with q_b'' = P (x~'' - J' q_b') - p (C_Z + G_Z).

    "paper": P = J# = J^T (J J^T)^-1 (eq 53), p = 0.
    "consistent": [P | p] = [J; H_Z]^-1, so q_b'' also satisfies the passive Z row.
    """
    if inverse == "paper":
        P = mm(J.T, inverse_small(mm(J, J.T)))
        return P, jnp.zeros((4,), J.dtype)
    if inverse == "consistent":
        H_Z = linalg.unstack(H)[1]
        A_inv = inverse_small(jnp.concatenate([J, H_Z[None]], axis=0))
        P, p = jnp.split(A_inv, [3], axis=1)
        return P, p[:, 0]
    raise ValueError(f"unknown inverse '{inverse}' (known: consistent, paper)")


class TaskModel(NamedTuple):
    """H~ (3,3), C~ (3,), G~ (3,) of eq 55-58 and Gamma J^T (3,3) (eq 49)."""

    H: jax.Array
    C: jax.Array
    G: jax.Array
    Gamma_JT: jax.Array


def structured_inverses(J, H):
    """(P, p) of `generalised_inverse` ("consistent") and W = (Gamma J^T)^-1 Gamma, in closed
    form for this task's Jacobian.

    The task rows are X, theta and z_ee = 2 z_arm - z_c, so J = [[1, 0, 0, 0], [0, 0, 1, 0],
    [0, 1, l, l]] with l = L cos(theta0 + theta + psi), whatever the state. Solving
    [J; H_Z] y = r row by row: y_X = r_0, y_theta = r_1, y_Z = r_2 - l r_1 - l y_psi and
    y_psi = (r_3 - H_ZX r_0 + (l H_ZZ - H_Ztheta) r_1 - H_ZZ r_2) / (H_Zpsi - l H_ZZ);
    Gamma J^T = [[1, 0, 0], [0, 1, l], [0, 0, l]] has the inverse [[1, 0, 0], [0, 1, -1],
    [0, 0, 1/l]]. Both are singular only where the general ones are (l = 0: an upright arm
    cannot move z_ee). Replaces two pivoted eliminations, whose derivatives were the largest
    part of the closed-loop gradient (`test_structured_inverses_equal_the_eliminations`)."""
    l = linalg.entries(J)[2][2]
    H_ZX, H_ZZ, H_Zth, H_Zpsi = linalg.unstack(linalg.unstack(H)[1])
    inv = 1.0 / (H_Zpsi - l * H_ZZ)
    y_psi = (-H_ZX * inv, (l * H_ZZ - H_Zth) * inv, -H_ZZ * inv)
    one, zero = jnp.ones_like(l), jnp.zeros_like(l)
    P = jnp.stack([jnp.stack([one, zero, zero]),
                   jnp.stack([-l * y_psi[0], -l - l * y_psi[1], one - l * y_psi[2]]),
                   jnp.stack([zero, one, zero]),
                   jnp.stack(y_psi)])
    p = jnp.stack([zero, -l * inv, zero, inv])
    W = jnp.stack([jnp.stack([one, zero, zero, zero]), jnp.stack([zero, zero, one, -one]),
                   jnp.stack([zero, zero, zero, 1.0 / l])])
    return P, p, W


def task_model(H, C, G, J, Jd_qd, inverse: str = "consistent") -> TaskModel:
    """Eq 56-58: H~ = (Gamma J^T)^-1 Gamma H P, C~ = (Gamma J^T)^-1 Gamma (C - H p C_Z) - H~ J'q',
    G~ = (Gamma J^T)^-1 Gamma (G - H p G_Z), with (P, p) from `generalised_inverse` (in closed
    form for the consistent inverse, `structured_inverses`)."""
    Gamma = jnp.asarray(GAMMA, H.dtype)
    Gamma_JT = mm(Gamma, J.T)
    if inverse == "consistent":
        P, p, W = structured_inverses(J, H)
    else:
        P, p = generalised_inverse(J, H, inverse)
        W = solve_small(Gamma_JT, Gamma)
    Hp = mm(H, p)
    H_t = mm(mm(W, H), P)
    C_t = mm(W, C - Hp * linalg.unstack(C)[1]) - mm(H_t, Jd_qd)
    G_t = mm(W, G - Hp * linalg.unstack(G)[1])
    return TaskModel(H_t, C_t, G_t, Gamma_JT)


def impedance_force(gains: Gains, tm: TaskModel, x, xd, x_d, xd_d, xdd_d):
    """Eq 59: Q~ = H~ M_des^-1 (M_des x~_d'' + K_d e' + K_p e) + C~ + G~, e = x~_d - x~;
    returns Q_act = Gamma J^T Q~ = (F_X, tau_theta, tau_arm)."""
    e, ed = x_d - x, xd_d - xd
    accel = xdd_d + solve_small(gains.M_des, mm(gains.K_d, ed) + mm(gains.K_p, e))
    Q_t = mm(tm.H, accel) + tm.C + tm.G
    return mm(tm.Gamma_JT, Q_t)


def layer1(params: Params, ref: StaticRef, terrain: Terrain, gains: Gains, state: State,
           x_d, xd_d, xdd_d, inverse: str = "consistent", start=None):
    """Q_act (3,) at the measured state, with the kinematics and task it used (start: see
    `controller_model`)."""
    kin, H, C, G = controller_model(params, ref, terrain, state.q, state.qd, start)
    x, J, Jd_qd = task(kin, state.q, state.qd)
    xd = mm(J, jnp.split(state.qd, [4])[0])
    tm = task_model(H, C, G, J, Jd_qd, inverse)
    return impedance_force(gains, tm, x, xd, x_d, xd_d, xdd_d), kin, x, xd


# ---------------------------------------------------------------------------- layer 2


def traction_matrix(params: Params, kin: model.Kinematics):
    """B (2,2) of eq 61 from the model's kinematics: column i is the (force on X, moment on
    theta) of a unit traction at wheel i, through its wheel centre plus the motor reaction
    R_i (T_i = R_i F_i at the slip equilibrium), i.e. traction_forces + motor_forces: the X
    and theta entries of the wheel centre's x row of the Jacobian, plus R_i on theta."""
    J = linalg.entries(kin.jac)
    R_F, R_R = linalg.unstack(model.radii(params))
    return jnp.stack([jnp.stack([J[4][0], J[6][0]]),
                      jnp.stack([J[4][2] + R_F, J[6][2] + R_R])])


def condition_number(B):
    """2-norm condition number of a 2x2 matrix (closed form)."""
    fro2 = linalg.small_sum(linalg.small_sum(B * B))
    (B00, B01), (B10, B11) = linalg.entries(B)
    det = B00 * B11 - B01 * B10
    disc = jnp.sqrt(jnp.maximum(fro2 * fro2 - 4.0 * det * det, 0.0))
    return (fro2 + disc) / (2.0 * jnp.abs(det) + 1e-300)


def traction_split(B, F_X, tau_theta, normal_load, split_damping):
    """Desired tractions (2,) from (F_X, tau_theta): B^-1 with the X force given priority.

    F = alpha s + delta n, s = F_z / sum F_z (the load split: equal use of friction),
    n = (1, -1) (the difference mode). alpha meets the X row exactly; delta minimises
    (moment residual)^2 + lambda^2 delta^2 (damped least squares on the one nearly-singular
    mode; lambda = split_damping [m]), so delta = beta r / (beta^2 + lambda^2) with beta the
    difference mode's moment arm (~1 mm on level ground) and r the moment not given by alpha s.
    lambda = 0 gives B^-1 exactly.
    """
    s = normal_load / linalg.small_sum(normal_load)
    n = jnp.array([1.0, -1.0], B.dtype)
    B0, B1 = linalg.unstack(B)
    b0s, b0n = mm(B0, s), mm(B0, n)
    b1s, b1n = mm(B1, s), mm(B1, n)
    beta = b1n - b1s * b0n / b0s
    r = tau_theta - b1s * F_X / b0s
    delta = beta * r / (beta * beta + split_damping**2)
    alpha = (F_X - b0n * delta) / b0s
    return alpha * s + delta * n


def _saturate(T, T_max):
    finite = jnp.isfinite(T_max)
    T_max_ = jnp.where(finite, T_max, 1.0)
    return jnp.where(finite, T_max_ * jnp.tanh(T / T_max_), T)


def _binds(T_raw, T_max):
    """A torque limit binds when the smooth saturation delivers over 90% of T_max."""
    return jnp.abs(_saturate(T_raw, T_max)) > 0.9 * T_max


def make_policy(gains: Gains, trajectory: Trajectory, config: ControllerConfig, dt):
    """policy(params, ref, terrain, state, t, u, stats) -> (Command, stats) for `rollout`."""
    def policy(params, ref, terrain, state, t, u, stats: ControllerStats, start=None):
        del u
        x_d, xd_d, xdd_d = evaluate(trajectory, t)
        Q_act, kin, x, _ = layer1(params, ref, terrain, gains, state, x_d, xd_d, xdd_d,
                                  config.inverse, start)
        B = traction_matrix(params, kin)
        cond_B = condition_number(B)
        F_X, tau_theta, tau_arm = linalg.unstack(Q_act)
        F_raw = traction_split(B, F_X, tau_theta, kin.normal_load, config.split_damping)
        limit = config.friction_use * kin.mu * kin.normal_load
        torque_limit = config.T_max / model.radii(params)
        F_des = jnp.clip(F_raw, -jnp.minimum(limit, torque_limit), jnp.minimum(limit, torque_limit))
        omega = jnp.split(state.qd, [4])[1]
        F_meas = model.tyre_traction(params, kin, omega)
        R, J_w = model.radii(params), model.wheel_inertias(params)
        if config.sensor == "estimator":
            # Eq 35-36 once per period: F^ = (T - J_w w')/R with w' the backward difference of
            # the measured spin rates over the last period and T the torque held over it.
            F_hat = (stats.prev_torque - J_w * (omega - stats.prev_omega) / dt) / R
            torque = _saturate(gains.K_F * (F_des - F_hat), config.T_max)
            settled = gains.K_F * (stats.prev_force - F_hat)
        else:
            torque = jnp.zeros((2,), F_des.dtype)
            settled = gains.K_F * (stats.prev_force - F_meas)
            if not config.smooth_torque_limit:
                # the loop itself is unlimited: count the demand limit instead
                settled = jnp.where(jnp.abs(F_raw) > torque_limit, jnp.inf, 0.0)
        e = x_d - x
        stats = ControllerStats(
            friction_saturations=stats.friction_saturations + (jnp.abs(F_raw) > limit),
            torque_saturations=stats.torque_saturations + _binds(settled, config.T_max),
            cond_min=jnp.minimum(stats.cond_min, cond_B),
            cond_max=jnp.maximum(stats.cond_max, cond_B),
            sq_error=stats.sq_error + e * e * dt,
            periods=stats.periods + 1.0,
            prev_force=F_des, prev_torque=torque, prev_omega=omega)
        cmd = Command(force=F_des, tau_arm=tau_arm, torque=torque, t=t, cond_B=cond_B,
                      x=x, x_d=x_d)
        return cmd, stats

    # The rollout hands it the integrator's evaluation at the period's start (the same
    # kinematics and mass matrix the step's first stage uses) instead of it computing its own.
    policy.uses_start = True
    return policy


def _record(params, ref, terrain, law, command: Command, state: State, start=None):
    kin = (model.kinematics(params, ref, terrain, state.q, state.qd) if start is None
           else start.kin)
    F = model.tyre_traction(params, kin, state.qd[4:])
    x, _, _ = task(kin, state.q, state.qd)
    return {"x": x, "force_des": command.force, "traction": F,
            "torque": law.wheel_torques(command, F), "tau_arm": command.tau_arm,
            "cond_B": command.cond_B, "normal_load": kin.normal_load,
            "t_command": command.t, "q": state.q, "qd": state.qd}


_record.uses_start = True


def closed_loop_rollout(params: Params, gains: Gains, terrain: Terrain, trajectory: Trajectory,
                        duration: float, dt: float = 1e-3, *, config: ControllerConfig | None = None,
                        state0: State | None = None, substeps: int = 1, record: bool = True,
                        record_every: int = 1, scheme: str = "imex",
                        ref: StaticRef | None = None, rover=None) -> ClosedLoopResult:
    """Run the two-layer controller for `duration` [s] at control period dt [s] (ZOH).

    duration, dt, substeps, record, record_every, scheme and the config's strings are static;
    everything else (params, gains, terrain, trajectory, limits) may be traced, batched by
    vmap and differentiated. state0 defaults to rest at the static equilibrium. rover: the
    planar model variant to roll out (default: the registered planar model). The records
    (record=True): t, x, x_d, force_des, traction, torque, tau_arm, cond_B, normal_load, q, qd.
    """
    config = ControllerConfig() if config is None else config
    dtype = params.m0.dtype
    ref = static_equilibrium(params) if ref is None else ref
    state0 = initial_state(params, 0.0, dtype) if state0 is None else state0
    K = int(round(duration / dt))
    K -= K % record_every
    inputs = uniform_inputs(jnp.zeros((K, 1), dtype), dt)
    loop_limit = (jnp.asarray(config.T_max, dtype) if config.smooth_torque_limit
                  or config.sensor == "estimator" else jnp.full((2,), jnp.inf, dtype))
    law = TwoLayerLaw(K_F=gains.K_F, T_max=loop_limit, sensor=config.sensor)
    policy = make_policy(gains, trajectory, config, dt)
    final, stats, recs = rollout(params, terrain, state0, inputs, law=law, policy=policy,
                                 policy_state=init_stats(state0), substeps=substeps,
                                 scheme=scheme, record=_record if record else None,
                                 record_every=record_every, ref=ref, rover=rover)
    if record:
        t_end = recs["t_command"] + dt
        recs = dict(recs, t=t_end, x_d=jax.vmap(lambda t: evaluate(trajectory, t)[0])(t_end))
    return ClosedLoopResult(final, stats, recs)


def tracking_loss(result: ClosedLoopResult, weights=(1.0, 100.0, 10.0)):
    """Weighted integral of the squared task error (X [m^2 s], theta [rad^2 s], z_ee [m^2 s])
    accumulated by the policy; needs no records."""
    return jnp.sum(jnp.asarray(weights, result.stats.sq_error.dtype) * result.stats.sq_error)


def lyapunov(gains: Gains, e, ed):
    """Eq 62: V = 1/2 e'^T M_des e' + 1/2 e^T K_p e."""
    return 0.5 * ed @ gains.M_des @ ed + 0.5 * e @ gains.K_p @ e


