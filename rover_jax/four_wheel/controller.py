"""The two-layer controller of the four-wheel rover (paper section 5, docs/model.md section 9).

Layer 1 (eq 59 on the task x~ = (X, Y, yaw)). The body moves in the horizontal plane with a
constant mass matrix M = diag(m, m, I_z) in world coordinates (four_wheel.model: no Coriolis
terms, no gravity in the plane), and it is fully actuated there: the wheels can put any
planar wrench on it within friction. So J = I, Gamma = I, H~ = M, C~ = G~ = 0, and the
modified multiple impedance law reduces to computed torque on the rigid body,

    Q = M M_des^-1 (M_des x~_d'' + K_d e' + K_p e),   e = x~_d - x~,

which gives M_des e'' + K_d e' + K_p e = 0 (eq 60) when Q is realised. Q (world frame) is
rotated into the body frame: w = (F_X, F_Y, M_z), the paper's (f_T, f_l, N_n).

Allocation (`rover_jax.four_wheel.allocation`): w over the eight unknowns (X_i, Y_i), weighted minimum
norm, then the QP that keeps each wheel inside mu_i F_zi (times `friction_use`); the residual
is reported when w is not achievable.

Steering and longitudinal demand. Eq 70 steers each wheel along its force, delta_i =
atan2(Y_i, X_i), which assumes the wheel's lateral force is negligible (eq 69). That holds when
the force is along the wheel's velocity (a straight crab move), and fails when it is not: a
wheel steered off its velocity by beta makes a side force C_y beta, 175 N per degree with
C_y = 1e4 N/rad, far more than the demand. A wheel on a curve, whose demand is mostly
centripetal, would be steered across its path. `steering="paper"` is eq 70 as written;
`steering="slip"` (default) is its generalisation with the side force counted: delta_i solves

    f_i . n(delta) = -F_y(delta) = C_y beta_i(delta),   n = (-sin delta, cos delta),

so the tyre's side slip supplies the demand's component across the wheel (linear tyre,
beta from the model's own regularised side slip). With F_y = 0 it is eq 70; at standstill
(beta = 0 for every delta) it is eq 70; at speed it steers along the velocity plus
|f_perp| / C_y. A few Newton steps from the previous angle solve it. The longitudinal demand
is then eq 44 inverted exactly for whatever delta is applied, F_xi^des = X_i cos delta +
Y_i sin delta (eq 69's sqrt(X^2 + Y^2) when delta = atan2(Y, X)).

Angle conventions (both laws). The tyre is symmetric front to back, so delta and delta + pi
give the same forces with F_x reversed; the angle is taken nearest to the previous one
(atan2 would swing a braking wheel through 180 degrees, and jump by 2 pi at its branch cut),
and the steering rate is limited (`steer_rate`): the model's steering is kinematic, so an
unlimited steer would turn a wheel across its path within one control period. Near zero
force the direction is undefined (eq 70) or the Newton step is (standstill, f ~ 0): the
previous angle is held.

Layer 2: the per-wheel explicit force loop T_i = K_F,i (F_i^des - F_xi) inside every
integrator stage (ideal sensor, `four_wheel.ForceLoop4`), with the demands limited at the
friction limit (by the allocation) and at T_max,i / R_i (counted).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import rovers
from ..closed_loop import ClosedLoopResult, Gains
from ..rollout import rollout, uniform_inputs
from ..terrain import Terrain
from ..trajectories import Trajectory, evaluate
from . import model as M4
from .actuators import ForceLoop4
from .allocation import allocate
from .statics import initial_state

__all__ = ["four_wheel_gains", "paper_four_wheel_gains", "FourWheelConfig", "Command4",
           "FourWheelForceLoop", "Stats4", "layer1", "body_wrench_demand", "steer_paper",
           "steer_slip", "longitudinal_demand", "make_policy", "closed_loop_rollout",
           "tracking_loss", "DEFAULT_T_MAX"]

# Motor torque limits [N m] (fl, fr, rl, rr): about 1.4 R_i mu F_zi at the static load split
# of the paper preset (F_z = 594 N), as the planar controller's limits.
DEFAULT_T_MAX = (75.0, 75.0, 225.0, 225.0)


def four_wheel_gains(M_des=1.0, K_d=20.0, K_p=200.0, K_F=200.0, dtype=None) -> Gains:
    """Diagonal gains for (X, Y, yaw) and four force loops (the `Gains` pytree
    (M_des, K_d, K_p (3, 3); K_F (4,) [m]), so tune/'s transforms apply unchanged."""
    dtype = dtype or jnp.result_type(float)
    d3 = lambda v: jnp.diag(jnp.broadcast_to(jnp.asarray(v, dtype), (3,)))
    return Gains(d3(M_des), d3(K_d), d3(K_p), jnp.broadcast_to(jnp.asarray(K_F, dtype), (4,)))


def paper_four_wheel_gains(dtype=None) -> Gains:
    """The paper's gains (section 4, reused in section 5): M_des = I, K_d = 20 I,
    K_p = 200 I, K_F = 200."""
    return four_wheel_gains(1.0, 20.0, 200.0, 200.0, dtype)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FourWheelConfig:
    """T_max (4,) [N m] torque limits (the demands are kept below T_max / R); friction_use:
    fraction of mu F_z given to the allocation; steer_rate [rad/s]; hold_force [N]: below it
    the steering holds its angle; steering: "slip" or "paper" (module doc); steer_iterations:
    Newton steps of the slip law; load_transfer: the model variant (its normal loads are the
    controller's friction limits too)."""

    T_max: jax.Array = dataclasses.field(default_factory=lambda: jnp.array(DEFAULT_T_MAX))
    friction_use: jax.Array = dataclasses.field(default_factory=lambda: jnp.asarray(0.9))
    steer_rate: jax.Array = dataclasses.field(default_factory=lambda: jnp.asarray(3.0))
    hold_force: jax.Array = dataclasses.field(default_factory=lambda: jnp.asarray(1.0))
    steering: str = dataclasses.field(default="slip", metadata=dict(static=True))
    steer_iterations: int = dataclasses.field(default=4, metadata=dict(static=True))
    load_transfer: bool = dataclasses.field(default=False, metadata=dict(static=True))


class Command4(NamedTuple):
    """Held over one control period. force (4,) F_x^des [N]; delta (4,) steering [rad]; t [s];
    x, x_d (3,) task and desired task at t; wrench (3,) demanded body wrench (F_X, F_Y, M_z);
    residual (3,) of its allocation; utilisation (4,) |f_i| / (friction_use mu F_zi)."""

    force: jax.Array
    delta: jax.Array
    t: jax.Array
    x: jax.Array
    x_d: jax.Array
    wrench: jax.Array
    residual: jax.Array
    utilisation: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FourWheelForceLoop:
    """Actuator law for `rollout`: the force loop of `four_wheel.ForceLoop4` on a Command4."""

    K_F: jax.Array
    T_max: jax.Array

    def wheel_torques(self, command: Command4, traction):
        return ForceLoop4(K_F=self.K_F, T_max=self.T_max).wheel_torques(command.force, traction)

    def steering(self, command: Command4):
        return command.delta


class Stats4(NamedTuple):
    """Policy state accumulated over a run (counts in control periods, as floats)."""

    friction_saturations: jax.Array  # (4,) periods a wheel's allocated force sat at its limit
    infeasible: jax.Array  # periods the demanded wrench could not be met
    torque_saturations: jax.Array  # (4,) periods a demand was cut at T_max / R
    steer_rate_limited: jax.Array  # (4,) periods the steering rate limit bound
    max_residual: jax.Array  # (3,) largest |allocation residual| [N, N, N m]
    sq_residual: jax.Array  # (3,) integral of the squared residual [N^2 s, ..]
    sq_error: jax.Array  # (3,) integral of the squared task error [m^2 s, m^2 s, rad^2 s]
    periods: jax.Array
    prev_delta: jax.Array  # (4,) steering held over the last period


def init_stats(dtype) -> Stats4:
    z3, z4, z = jnp.zeros((3,), dtype), jnp.zeros((4,), dtype), jnp.zeros((), dtype)
    return Stats4(z4, z, z4, z4, z3, z3, z3, z, z4)


# ---------------------------------------------------------------------------- layer 1


def layer1(params, gains: Gains, x, xd, x_d, xd_d, xdd_d):
    """Eq 59 with H~ = M = diag(m, m, I_z), C~ = G~ = 0: Q (3,) world-frame (F_X, F_Y, M_z)."""
    e, ed = x_d - x, xd_d - xd
    accel = xdd_d + jnp.linalg.solve(gains.M_des, gains.K_d @ ed + gains.K_p @ e)
    return M4.mass_diagonal(params) * accel


def to_body(yaw, Q):
    """World-frame (F_X, F_Y, M_z) to the body frame (the paper's f_T, f_l, N_n)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * Q[0] + s * Q[1], -s * Q[0] + c * Q[1], Q[2]])


def to_world(yaw, w):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * w[0] - s * w[1], s * w[0] + c * w[1], w[2]])


def wheel_positions(params):
    """(4, 2) contact points (a_i, b_i) from the CoM, body frame [m]."""
    a, b = M4.wheel_positions(params)
    return jnp.stack([a, b], axis=-1)


def body_wrench_demand(params, gains: Gains, q, qd, x_d, xd_d, xdd_d):
    """Layer 1 at a state: the demanded body-frame wrench (3,)."""
    return to_body(q[2], layer1(params, gains, q[:3], qd[:3], x_d, xd_d, xdd_d))


# ---------------------------------------------------------------------------- steering


def _nearest_turn(delta, ref):
    """delta + k pi closest to ref (the tyre is symmetric front to back)."""
    return delta + jnp.pi * jnp.round((ref - delta) / jnp.pi)


def steer_paper(force, prev_delta, hold_force):
    """Eq 70: delta_i = atan2(Y_i, X_i), taken modulo pi nearest to the previous angle, and
    held where |f_i| < hold_force (no direction). force: (4, 2) body frame [N]."""
    X, Y = force[:, 0], force[:, 1]
    mag2 = X * X + Y * Y
    safe = mag2 > hold_force**2
    delta = jnp.arctan2(jnp.where(safe, Y, 0.0), jnp.where(safe, X, 1.0))
    return jnp.where(safe, _nearest_turn(delta, prev_delta), prev_delta)


def wheel_body_velocities(params, yaw, v):
    """(vx, vy) (4,) each: body-frame velocity of each contact point (eq 38 before the steer
    rotation), from the world-frame twist v = (X', Y', yaw')."""
    a, b = M4.wheel_positions(params)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    u, w = v[0] * c + v[1] * s, -v[0] * s + v[1] * c
    return u - v[2] * b, w + v[2] * a


def steer_slip(params, force, vx, vy, prev_delta, hold_force, iterations: int = 4):
    """Steering that lets the side slip supply the lateral part of each wheel's force (module
    doc): Newton on g(delta) = f . n(delta) + C_y beta(delta) from the previous angle, steps
    clipped to 0.3 rad, held where |f_i| < hold_force (no force asked: no reason to turn) or
    g' is below hold_force per rad (a wheel at rest with its force across it). force (4, 2) body frame [N]; vx, vy (4,) wheel velocities [m/s]."""
    X, Y = force[:, 0], force[:, 1]

    def body(_, delta):
        c, s = jnp.cos(delta), jnp.sin(delta)
        V, V_l = c * vx + s * vy, -s * vx + c * vy
        Vt = jnp.sqrt(V * V + params.v_eps**2)
        beta = M4.side_slip(V_l, V, params.v_eps)
        g = -X * s + Y * c + params.C_y * beta
        dg = -(X * c + Y * s) - params.C_y * V / Vt
        decisive = (jnp.abs(dg) > hold_force) & (X * X + Y * Y > hold_force**2)
        step = jnp.clip(-g / jnp.where(decisive, dg, 1.0), -0.3, 0.3)
        return delta + jnp.where(decisive, step, 0.0)

    delta = jax.lax.fori_loop(0, iterations, body, prev_delta)
    return _nearest_turn(delta, prev_delta)


def longitudinal_demand(force, delta):
    """Eq 44 inverted for the applied steering: F_x = X cos delta + Y sin delta (4,)."""
    return force[:, 0] * jnp.cos(delta) + force[:, 1] * jnp.sin(delta)


# ---------------------------------------------------------------------------- policy


def make_policy(gains: Gains, trajectory: Trajectory, config: FourWheelConfig, dt):
    """policy(params, ref, terrain, state, t, u, stats) -> (Command4, stats) for `rollout`."""

    def policy(params, ref, terrain, state, t, u, stats: Stats4):
        del u
        x_d, xd_d, xdd_d = evaluate(trajectory, t)
        q, qd = state.q, state.qd
        w = body_wrench_demand(params, gains, q, qd, x_d, xd_d, xdd_d)
        F_z = M4.normal_loads(params, ref, state.acc, config.load_transfer)
        mu = M4.wheel_friction(params, terrain, q)
        alloc = allocate(w, wheel_positions(params), config.friction_use * mu * F_z)
        prev = stats.prev_delta
        if config.steering == "paper":
            target = steer_paper(alloc.force, prev, config.hold_force)
        elif config.steering == "slip":
            vx, vy = wheel_body_velocities(params, q[2], qd[:3])
            target = steer_slip(params, alloc.force, vx, vy, prev, config.hold_force,
                                config.steer_iterations)
        else:
            raise ValueError(f"unknown steering law '{config.steering}' (known: slip, paper)")
        max_turn = config.steer_rate * dt
        delta = prev + jnp.clip(target - prev, -max_turn, max_turn)
        F_raw = longitudinal_demand(alloc.force, delta)
        F_cap = config.T_max / M4.radii(params)
        F_des = jnp.clip(F_raw, -F_cap, F_cap)
        e = x_d - q[:3]
        res = alloc.residual
        stats = Stats4(
            friction_saturations=stats.friction_saturations + (alloc.utilisation > 1.0 - 1e-6),
            infeasible=stats.infeasible + (1.0 - alloc.feasible),
            torque_saturations=stats.torque_saturations + (jnp.abs(F_raw) > F_cap),
            steer_rate_limited=stats.steer_rate_limited
            + (jnp.abs(target - prev) > max_turn * (1.0 + 1e-9)),
            max_residual=jnp.maximum(stats.max_residual, jnp.abs(res)),
            sq_residual=stats.sq_residual + res * res * dt,
            sq_error=stats.sq_error + e * e * dt,
            periods=stats.periods + 1.0,
            prev_delta=delta)
        cmd = Command4(force=F_des, delta=delta, t=t, x=q[:3], x_d=x_d, wrench=w, residual=res,
                       utilisation=alloc.utilisation)
        return cmd, stats

    return policy


def _recorder(load_transfer: bool):
    def record(params, ref, terrain, law, command: Command4, state):
        f = M4.evaluate(params, ref, terrain, law, command, state, load_transfer)
        return {"x": state.q[:3], "xd": state.qd[:3], "force_des": command.force,
                "delta": command.delta, "traction": f.F_x, "lateral": f.F_y,
                "normal_load": f.F_z, "torque": f.T, "omega": state.qd[3:],
                "wrench": command.wrench, "residual": command.residual,
                "utilisation": command.utilisation, "t_command": command.t}

    return record


def closed_loop_rollout(params, gains: Gains, terrain: Terrain, trajectory: Trajectory,
                        duration: float, dt: float = 1e-3, *,
                        config: FourWheelConfig | None = None, state0=None, substeps: int = 1,
                        record: bool = True, record_every: int = 1, scheme: str = "imex",
                        ref=None) -> ClosedLoopResult:
    """Run the four-wheel two-layer controller for `duration` [s] at control period dt [s]
    (zero-order hold) on the four-wheel model with `config.load_transfer`.

    duration, dt, substeps, record, record_every, scheme and the config's static fields are
    static; params, gains, terrain, trajectory and the limits may be traced, batched and
    differentiated. state0 defaults to rest at the origin heading yaw 0. substeps: integrator
    steps per period (default 1: dt = 1 ms). Until the spin solve of the four-wheel step got
    the bisection safeguard and convergence test of `rover_jax.newton`, it stopped short
    when a force loop switched on at rest, the loop torques chattered to 1e5 N m at 1 ms and
    this default was 2; now 1 and 8 substeps give the same peak torques (30.5 / 91.5 N m)
    and rms task errors within 0.2% on the short crab move of tune. Records (every
    record_every-th period, at its end): t, x, x_d, xd, force_des, delta, traction, lateral,
    normal_load, torque, omega, wrench, residual, utilisation.
    """
    config = FourWheelConfig() if config is None else config
    dtype = params.m.dtype
    rover = rovers.for_params(params).with_options(load_transfer=config.load_transfer)
    ref = rover.reference(params) if ref is None else ref
    state0 = initial_state(params, 0.0, dtype) if state0 is None else state0
    K = int(round(duration / dt))
    K -= K % record_every
    inputs = uniform_inputs(jnp.zeros((K, 1), dtype), dt)
    # The loop itself is unlimited; T_max limits the demands (as the planar controller: a
    # tanh inside the loop has a linear zone T_max / K_F < 1 N wide, which the spin solve does
    # not resolve).
    law = FourWheelForceLoop(K_F=gains.K_F, T_max=jnp.full((4,), jnp.inf, dtype))
    policy = make_policy(gains, trajectory, config, dt)
    final, stats, recs = rollout(params, terrain, state0, inputs, law=law, policy=policy,
                                 policy_state=init_stats(dtype), substeps=substeps,
                                 scheme=scheme, record=_recorder(config.load_transfer) if record
                                 else None, record_every=record_every, ref=ref, rover=rover)
    if record:
        t_end = recs["t_command"] + dt
        recs = dict(recs, t=t_end, x_d=jax.vmap(lambda t: evaluate(trajectory, t)[0])(t_end))
    return ClosedLoopResult(final, stats, recs)


def tracking_loss(result: ClosedLoopResult, weights=(1.0, 1.0, 1.0)):
    """Weighted integral of the squared task error (X [m^2 s], Y [m^2 s], yaw [rad^2 s])."""
    return jnp.sum(jnp.asarray(weights, result.stats.sq_error.dtype) * result.stats.sq_error)


# ---------------------------------------------------------------------------- manoeuvres


def crab_manoeuvre(dX=3.0, dY=2.0, t0=0.5, duration=6.0, dtype=None) -> Trajectory:
    """The horizontal-plane manoeuvre of `rover-jax reproduce` (paper Figs 14-15, which give
    no numbers): from rest at the origin, quintic moves of X by dX and Y by dY [m] over the
    same [t0, t0 + duration] (the planar Fig 8's timing), yaw held at 0. The path is a
    straight diagonal travelled by steering all four wheels to atan(dY / dX) (a crab move)."""
    from ..trajectories import polynomial_move

    return polynomial_move([0.0, 0.0, 0.0], [dX, dY, 0.0], t0, duration, dtype)


def quarter_turn(radius_min=2.0, straight=1.5, t0=0.5, duration=10.0, knot_dt=0.1,
                 t_end=12.0, dtype=None) -> Trajectory:
    """A curved path that needs steering: a straight, a 90-degree left turn whose heading
    follows a quintic in arc length (curvature rises smoothly from 0 to 1/radius_min [1/m]
    and back, no jump), a straight; travelled along a quintic arc-length profile over
    [t0, t0 + duration], yaw = path heading (the rover faces where it goes, as a car).
    Sampled every knot_dt [s] and splined (C^2)."""
    import numpy as np

    from ..trajectories import sampled

    turn = 1.875 * (np.pi / 2) * radius_min  # arc length giving peak curvature 1/radius_min
    total = 2 * straight + turn
    s = np.linspace(0.0, total, 20001)
    u = np.clip((s - straight) / turn, 0.0, 1.0)
    heading = (np.pi / 2) * u**3 * (10 - 15 * u + 6 * u * u)
    ds = np.diff(s)
    X = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(heading[1:]) + np.cos(heading[:-1])) * ds)])
    Y = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(heading[1:]) + np.sin(heading[:-1])) * ds)])
    t = np.arange(0.0, t_end + 0.5 * knot_dt, knot_dt)
    v = np.clip((t - t0) / duration, 0.0, 1.0)
    s_t = total * v**3 * (10 - 15 * v + 6 * v * v)
    pts = np.stack([np.interp(s_t, s, X), np.interp(s_t, s, Y), np.interp(s_t, s, heading)], 1)
    return sampled(t, pts, dtype)
