"""Four-wheel rover in the horizontal plane (docs/model.md section 9, paper eq 37-44).

Generalised coordinates q = (X, Y, yaw, phi_fl, phi_fr, phi_rl, phi_rr): CoM position and
heading in the world frame, absolute wheel spin angles. State = (q, qd, acc): qd their rates,
acc (2,) the lagged body-frame CoM acceleration that drives the optional load transfer.
The steering angles delta_i are inputs (kinematically prescribed, no steering inertia).

Kinetic energy T = 1/2 m (X'^2 + Y'^2) + 1/2 I_z yaw'^2 + 1/2 sum_i J_wi phi_i'^2 has a
constant mass matrix, so Lagrange's equations are

    m X'' = Q_X,  m Y'' = Q_Y,  I_z yaw'' = Q_yaw,  J_wi phi_i'' = T_i - R_i F_xi,

with Q = sum_i G_i^T (F_xi, F_yi): each tyre's wheel-frame force through the Jacobian G_i of
its contact point's wheel-frame velocity (V_i, V_li) w.r.t. (X', Y', yaw'). That is eq 38
(body twist to wheel velocity) and eq 43-44 (wheel forces to body forces) in one matrix, so
Q . qd = sum_i F_xi V_i + F_yi V_li exactly and power balance holds by construction:

    dT/dt = sum_i T_i phi_i' + sum_i [F_xi (V_i - R_i phi_i') + F_yi V_li]
            (motors)              (tyre slip, <= 0)

The wheel motors' reaction acts about the horizontal spin axis, which has no degree of
freedom in the plane, so (unlike the planar rover) it does no work on the body.

Wheel order fl, fr, rl, rr; wheel i sits at (a_i, b_i) in the body frame (x forward, y
left): (L_F, W_L), (L_F, -W_R), (-L_B, W_L), (-L_B, -W_R). The paper numbers them fr, fl,
rr, rl (eq 38-a..d: wheel 1 has +W_R yaw' in v_x).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ..terrain import Terrain, friction_scale
from ..tyre import dugoff_forces, slip_ratio
from .params import FourWheelParams

WHEELS = ("fl", "fr", "rl", "rr")
# Scale [N] of the smooth max(., 0) on the normal load (as the planar model): gradients stay
# finite at lift-off.
_LIFTOFF_EPS = 1.0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FourWheelState:
    """q: (7,) (X, Y, yaw, phi_fl, phi_fr, phi_rl, phi_rr) [m, m, rad, rad x4];
    qd: (7,) their rates [m/s, m/s, rad/s, rad/s x4];
    acc: (2,) lagged body-frame CoM acceleration (a_x, a_y) [m/s^2] (zero unless load
    transfer is on)."""

    q: jax.Array
    qd: jax.Array
    acc: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FourWheelRef:
    """Static reference: normal loads (4,) [N] of the level rover at rest (static split)."""

    normal_load: jax.Array


def wheel_positions(p: FourWheelParams):
    """(a, b): (4,) each, body-frame wheel positions [m] (x forward, y left)."""
    a = jnp.stack([p.L_F, p.L_F, -p.L_B, -p.L_B])
    b = jnp.stack([p.W_L, -p.W_R, p.W_L, -p.W_R])
    return a, b


def radii(p: FourWheelParams):
    return jnp.stack([p.R_F, p.R_F, p.R_R, p.R_R])


def spin_inertias(p: FourWheelParams):
    return jnp.stack([p.J_wF, p.J_wF, p.J_wR, p.J_wR])


def static_normal_loads(p: FourWheelParams):
    """(4,) static load split [N]: m g times the lever fractions of both axes."""
    L, W = p.L_F + p.L_B, p.W_L + p.W_R
    long = jnp.stack([p.L_B, p.L_B, p.L_F, p.L_F]) / L
    lat = jnp.stack([p.W_R, p.W_L, p.W_R, p.W_L]) / W
    return p.m * p.g * long * lat


def _smooth_positive(x, eps=_LIFTOFF_EPS):
    return 0.5 * (x + jnp.sqrt(x * x + eps * eps))


def normal_loads(p: FourWheelParams, ref: FourWheelRef, acc, load_transfer: bool):
    """(4,) normal loads [N]. Without load transfer: the static split. With it, the rigid
    body's quasi-static transfer from the lagged body-frame acceleration acc = (a_x, a_y):
    each front wheel loses m h a_x / (2 L) (the rear gains it), each left wheel loses
    m h a_y / (2 W); the total stays m g and the moments balance m h (a_x, a_y). The split
    between axles of the lateral transfer is even (no roll-stiffness distribution in a
    rigid planar body). Smoothly floored at zero (lift-off)."""
    F_z = ref.normal_load
    if not load_transfer:
        return F_z
    L, W = p.L_F + p.L_B, p.W_L + p.W_R
    s_long = jnp.array([-1.0, -1.0, 1.0, 1.0], dtype=F_z.dtype)
    s_lat = jnp.array([-1.0, 1.0, -1.0, 1.0], dtype=F_z.dtype)
    dF = p.m * p.h_cg * (s_long * acc[0] / (2 * L) + s_lat * acc[1] / (2 * W))
    return _smooth_positive(F_z + dF)


def wheel_friction(p: FourWheelParams, terrain: Terrain, q):
    """(4,) friction coefficient under each wheel: mu times the terrain's friction scale at
    the wheel's world X (the height profile is ignored: the rover moves in the plane)."""
    a, b = wheel_positions(p)
    c, s = jnp.cos(q[2]), jnp.sin(q[2])
    x = q[0] + a * c - b * s
    # The terrain's dtype does not decide the model's (a float64 terrain with float32 params).
    return p.mu * jax.vmap(lambda xi: friction_scale(terrain, xi))(x).astype(p.mu.dtype)


def wheel_velocities(p: FourWheelParams, yaw, v, delta):
    """Wheel-frame velocities of the four contact points (eq 38, then the steer rotation).

    v = (X', Y', yaw') world-frame body rates; delta (4,) steering [rad].
    Returns (V, V_l): (4,) forward and leftward speeds over ground of each wheel [m/s].
    Linear in v: (V_i, V_li) = G_i v (see `generalized_forces`).
    """
    a, b = wheel_positions(p)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    u = v[0] * c + v[1] * s  # body-frame CoM velocity
    w = -v[0] * s + v[1] * c
    vx = u - v[2] * b
    vy = w + v[2] * a
    cd, sd = jnp.cos(delta), jnp.sin(delta)
    return cd * vx + sd * vy, -sd * vx + cd * vy


def side_slip(V_l, V, v_eps):
    """Side slip beta = atan2(v_y, v_x) - delta (eq 37) in the wheel frame, regularised:
    beta = atan2(V_l, sqrt(V^2 + v_eps^2)).

    Why not tyre.side_slip: the wheel-frame form is the same angle for forward rolling
    (to v_eps^2 / (2 V^2): 0.06% at 1.5 m/s), but uses |V|, so reversing gives the small
    angle that opposes the lateral velocity instead of one near pi, and at standstill it
    is a smooth linear function of V_l (a lateral damper of rate C_y / v_eps) with finite
    gradients everywhere, which starts from rest need.
    """
    return jnp.arctan2(V_l, jnp.sqrt(V**2 + v_eps**2))


def tyre_forces(p: FourWheelParams, V, V_l, omega, F_z, mu, classic: bool = False):
    """Combined-slip Dugoff forces (eq 39-42), wheel frame: F_x forward, F_y leftward, (4,)
    each [N], from wheel-frame velocities, spin rates omega (4,) and normal loads."""
    s = slip_ratio(V, radii(p) * omega, p.v_eps)
    beta = side_slip(V_l, V, p.v_eps)
    return dugoff_forces(s, beta, F_z, mu, p.C_x, p.C_y, classic)


def generalized_forces(p: FourWheelParams, yaw, delta, F_x, F_y):
    """(3,) Q on (X, Y, yaw) of wheel-frame tyre forces: G^T F.

    Body-frame components are eq 44 (X_i = F_x cos d - F_y sin d, Y_i = F_x sin d +
    F_y cos d), summed (eq 43) and rotated to the world; the yaw moment is
    sum_i a_i Y_i - b_i X_i. This is exactly the transpose of `wheel_velocities`.
    """
    a, b = wheel_positions(p)
    cd, sd = jnp.cos(delta), jnp.sin(delta)
    X_b = F_x * cd - F_y * sd
    Y_b = F_x * sd + F_y * cd
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    FX, FY = jnp.sum(X_b), jnp.sum(Y_b)
    return jnp.stack([FX * c - FY * s, FX * s + FY * c, jnp.sum(a * Y_b - b * X_b)])


def mass_diagonal(p: FourWheelParams):
    """(3,) diagonal of the (constant) mass matrix of (X, Y, yaw)."""
    return jnp.stack([p.m, p.m, p.I_z])


def body_frame_acceleration(yaw, vd):
    """Body-frame CoM acceleration (a_x, a_y) from world (X'', Y'')."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([vd[0] * c + vd[1] * s, -vd[0] * s + vd[1] * c])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Forces:
    """Everything the tyres do at one state: wheel-frame speeds V, V_l, forces F_x, F_y,
    normal loads F_z, friction mu, torques T, all (4,); body acceleration vd (3,), spin
    acceleration wd (4,)."""

    V: jax.Array
    V_l: jax.Array
    F_x: jax.Array
    F_y: jax.Array
    F_z: jax.Array
    mu: jax.Array
    T: jax.Array
    vd: jax.Array
    wd: jax.Array


def evaluate(p: FourWheelParams, ref: FourWheelRef, terrain: Terrain, law, command,
             state: FourWheelState, load_transfer: bool = False, classic: bool = False) -> Forces:
    """Tyre forces, torques and accelerations at a state under a held command."""
    q, qd = state.q, state.qd
    delta = law.steering(command)
    F_z = normal_loads(p, ref, state.acc, load_transfer)
    mu = wheel_friction(p, terrain, q)
    V, V_l = wheel_velocities(p, q[2], qd[:3], delta)
    F_x, F_y = tyre_forces(p, V, V_l, qd[3:], F_z, mu, classic)
    T = law.wheel_torques(command, F_x)
    vd = generalized_forces(p, q[2], delta, F_x, F_y) / mass_diagonal(p)
    wd = (T - radii(p) * F_x) / spin_inertias(p)
    return Forces(V, V_l, F_x, F_y, F_z, mu, T, vd, wd)


def rates(p: FourWheelParams, ref: FourWheelRef, terrain: Terrain, law, command,
          state: FourWheelState, load_transfer: bool = False, classic: bool = False):
    """The full state derivative as a FourWheelState (q', qd', acc')."""
    f = evaluate(p, ref, terrain, law, command, state, load_transfer, classic)
    acc_d = acc_rate(p, state, f.vd, load_transfer)
    return FourWheelState(q=state.qd, qd=jnp.concatenate([f.vd, f.wd]), acc=acc_d)


def acc_rate(p: FourWheelParams, state: FourWheelState, vd, load_transfer: bool):
    """acc' = (a_body - acc) / tau_lt with load transfer, else 0 (acc stays put)."""
    if not load_transfer:
        return jnp.zeros_like(state.acc)
    return (body_frame_acceleration(state.q[2], vd) - state.acc) / p.tau_lt


def kinetic_energy(p: FourWheelParams, state: FourWheelState):
    """T [J]: body translation and yaw plus the wheel spins (no potential in the plane)."""
    v, w = state.qd[:3], state.qd[3:]
    return 0.5 * jnp.sum(mass_diagonal(p) * v**2) + 0.5 * jnp.sum(spin_inertias(p) * w**2)


def power_terms(p: FourWheelParams, forces: Forces, state: FourWheelState):
    """Instantaneous power [W] of (motors, tyre slip); slip power is <= 0 (dissipation)."""
    omega = state.qd[3:]
    motors = jnp.sum(forces.T * omega)
    slip = jnp.sum(forces.F_x * (forces.V - radii(p) * omega) + forces.F_y * forces.V_l)
    return motors, slip
