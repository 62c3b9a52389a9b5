"""Planar rover: kinematics, Lagrangian dynamics and power terms (docs/model.md section 3).

Generalised coordinates q = (X, Z, theta, psi, phi_F, phi_R), state = (q, qdot), 12 numbers.
Every point's position is one function of q_b = (X, Z, theta, psi) (`points`); its Jacobian
and the velocity-product term of its acceleration come from forward-mode autodiff of that
one function, so the mass matrix, the Coriolis terms and every generalised force use the
same kinematics and power balance is exact by construction:

    M_b(q_b) q_b'' + sum_k m_k J_k^T kappa_k + dV_g/dq_b = Q_b                (chassis + arm)
    J_wi phi_i'' = T_i - R_i F_xi                                               (wheel spin)

with kappa_k = (d/dt J_k) q_b' and Q_b the struts, tyres, motor reactions and arm torque,
each through the transpose of the Jacobian of the point or joint it acts on.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from ..linalg import entries, small_sum, solve_spd4, unstack, vecmat
from ..newton import SOLVED
from ..terrain import Terrain, friction_scale, height_taylor
from ..trig import cos_sin
from ..tyre import longitudinal_force
from .params import Params

# Terrain reads that place the expansion point of the terrain at each contact
# (local_terrain): the first at the strut's attach point, each later one at the contact on
# the previous read's local quadratic.
_CONTACT_READS = 3
# Scale [N] of the smooth max(., 0) on the normal load: gradients stay finite at lift-off and
# the load is changed by at most eps^2/(4 F_z), 2e-4 N at 1 kN.
_LIFTOFF_EPS = 1.0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """q: (6,) (X, Z, theta, psi, phi_F, phi_R) [m, m, rad, rad, rad, rad]; qd: (6,) rates."""

    q: jax.Array
    qd: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StaticRef:
    """Static equilibrium on flat ground (eq 1-4): CoM height z_s [m], pitch theta0 [rad],
    arm holding torque [N m]. Z and theta of the state are measured from z_s and theta0."""

    z_s: jax.Array
    theta0: jax.Array
    tau_hold: jax.Array


def _attach_points(params: Params, ref: StaticRef, qb):
    X, Z, theta = qb[0], qb[1], qb[2]
    a = ref.theta0 + theta
    z_c = ref.z_s + Z
    half = 0.5 * params.L0
    ca, sa = cos_sin(a)
    A_x = X + jnp.stack([half, -half]) * ca
    A_z = z_c + jnp.stack([half, -half]) * sa
    return A_x, A_z, a


def local_terrain(params: Params, ref: StaticRef, terrain: Terrain, qb, guess=None):
    """Taylor coefficients (x_c, h, h', h'') of the terrain at each wheel's contact, (2,) each.

    The contact abscissa x_c is found on the primal values only (it is an expansion point,
    not a model quantity). Each read gives the terrain's quadratic about a point, and the
    wheel's contact on that quadratic (`_strut_length`, exact) is the next point: the first
    read is at the attach point, delta = l sin(a) (a few cm at most) from the contact, and
    each read leaves an error of about h''' delta^3 / 6, so the third read is at the contact
    to rounding. The kinematics then use the quadratic about x_c, which has the terrain's
    value, slope and curvature at the contact to that precision, so positions, Jacobians and
    velocity-product terms are exact, while every derivative pass reuses the same reads.

    guess: (2,) abscissae near the contacts (a nearby configuration's wheel centres). The
    first read is then there instead of at the attach point, and the second read is at the
    contact to rounding: a millimetre from the contact the first read leaves the terrain's
    third derivative times delta^3 / 6, about 1e-10 m on a 2 cm, 2 m sine.
    """
    A_x, A_z, a = _attach_points(params, ref, jax.lax.stop_gradient(qb))
    A_x, A_z, a = jax.lax.stop_gradient((A_x, A_z, a))
    R = jax.lax.stop_gradient(radii(params))
    ca, sa = cos_sin(a)
    taylor = jax.vmap(lambda x: height_taylor(terrain, x))
    # A loop, not unrolled: XLA on CPU would fuse the reads into one kernel and, since each
    # read's gather index comes from the previous read, recompute that chain once per
    # gathered coefficient. The loop carry keeps one x_c per read (docs/design/performance.md).
    def better_contact(_, x_c):
        x_new = A_x + _strut_length(A_x, A_z, ca, sa, R, (x_c,) + taylor(x_c)) * sa
        return x_new.astype(A_x.dtype)  # a float64 terrain under a float32 rover

    if guess is None:
        x_c = jax.lax.fori_loop(0, _CONTACT_READS - 1, better_contact, A_x)
    else:
        x_c = jax.lax.fori_loop(0, 1, better_contact, jax.lax.stop_gradient(guess))
    x_c = checkpoint_name(jax.lax.stop_gradient(x_c), SOLVED)
    return (x_c,) + taylor(x_c)


def _strut_length(A_x, A_z, ca, sa, R, local):
    """Strut length l that puts the wheel centre W = A - l e2 at height R above the local
    quadratic terrain h(x) = h0 + h1 (x - x_c) + h2 (x - x_c)^2 / 2, in closed form.

    W_z - R = h(W_x) with W_x = A_x + l sin a, W_z = A_z - l cos a is the quadratic
    alpha l^2 + beta l + gamma = 0 with alpha = h2 sin^2(a) / 2,
    beta = cos a + sin a (h1 + h2 u), gamma = h(A_x) + R - A_z and u = A_x - x_c. Its root
    near -gamma / beta is taken in the form that stays exact as alpha -> 0 (straight ground,
    level chassis).
    """
    x_c, h0, h1, h2 = local
    u = A_x - x_c
    alpha = 0.5 * h2 * sa * sa
    beta = ca + sa * (h1 + h2 * u)
    gamma = h0 + h1 * u + 0.5 * h2 * u * u + R - A_z
    # The discriminant is beta^2 (1 - O(h2 l sin^2 a)); the floor only keeps an impossible
    # geometry (a ground curvature radius below the strut's sideways offset) finite.
    disc = jnp.maximum(beta * beta - 4.0 * alpha * gamma, 0.25 * beta * beta)
    return -2.0 * gamma / (beta + jnp.sqrt(disc))


def strut_lengths_and_points(params: Params, ref: StaticRef, local, qb):
    """Positions of every point as a function of q_b = (X, Z, theta, psi).

    local: the terrain's Taylor coefficients near each contact (`local_terrain`).
    Returns a (10,) vector: chassis CoM (x, z), arm CoM (x, z), front wheel centre (x, z),
    rear wheel centre (x, z), strut lengths (l_F, l_R).
    """
    X, Z, psi = qb[0], qb[1], qb[3]
    A_x, A_z, a = _attach_points(params, ref, qb)
    z_c = ref.z_s + Z
    b = a + psi
    ca, sa = jnp.cos(a), jnp.sin(a)
    half_arm = 0.5 * params.L
    R = radii(params)
    # Wheel centre W = A - l e2, e2 = (-sin a, cos a); l keeps W_z = h(W_x) + R.
    l = _strut_length(A_x, A_z, ca, sa, R, local)
    W_x = A_x + l * sa
    W_z = A_z - l * ca
    return jnp.stack([X, z_c, X + half_arm * jnp.cos(b), z_c + half_arm * jnp.sin(b),
                      W_x[0], W_z[0], W_x[1], W_z[1], l[0], l[1]])


def _smooth_positive(x, eps=_LIFTOFF_EPS):
    return 0.5 * (x + jnp.sqrt(x * x + eps * eps))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Kinematics:
    """Everything about a configuration and its rates that does not depend on wheel spin."""

    pos: jax.Array  # (10,) see strut_lengths_and_points
    vel: jax.Array  # (10,) time derivatives
    jac: jax.Array  # (10, 4) d pos / d q_b
    kappa: jax.Array  # (10,) velocity-product accelerations (d/dt J) q_b'
    strut_force: jax.Array  # (2,) f_i = K_i d_i - C_i l_i' [N], pushes apart
    compression: jax.Array  # (2,) d_i = l_ni - l_i [m]
    normal_load: jax.Array  # (2,) F_zi [N] (eq 30, smooth max with 0)
    tread_speed: jax.Array  # (2,) V_i = W_i,x' [m/s]
    mu: jax.Array  # (2,) friction coefficient under each wheel
    # (13,) configuration quantities the velocity-product terms need (see `_kappa`):
    # signed half wheelbase (2), terrain slope (2) and curvature (2) at the wheels, the
    # constraint factor D (2), cos a, sin a, cos b, sin b, L/2.
    curv: jax.Array


def kinematics_autodiff(params: Params, ref: StaticRef, terrain: Terrain, q, qd) -> Kinematics:
    """Reference kinematics: Jacobian and velocity-product terms by forward-mode autodiff of
    `strut_lengths_and_points`. `kinematics` (hand-derived, much smaller to compile) must
    equal it; a test checks."""
    qb, qbd = q[:4], qd[:4]
    local = local_terrain(params, ref, terrain, qb)
    f = lambda x: strut_lengths_and_points(params, ref, local, x)
    jac = jax.jacfwd(f)(qb)
    (pos, _), (_, kappa) = jax.jvp(lambda x: jax.jvp(f, (x,), (qbd,)), (qb,), (qbd,))
    kin = kinematics(params, ref, terrain, q, qd)
    return dataclasses.replace(kin, pos=pos, jac=jac, kappa=kappa, vel=jac @ qbd)


def _finish(params, terrain, qbd, pos, jac, curv) -> Kinematics:
    p = unstack(pos)
    wheel_x = jnp.stack([p[4], p[6]])
    mu = params.mu * friction_scale(terrain, wheel_x)
    zero2 = jnp.zeros((2,), pos.dtype)
    kin = Kinematics(pos, pos, jac, pos, zero2, zero2, zero2, zero2, mu, curv)
    return with_rates(params, kin, qbd)


@jax.custom_jvp
def _velocities(jac, qbd):
    """(10,) point velocities jac @ qbd, with the Jacobian's structure used as in
    `mass_matrix` (unit rows for the chassis CoM, no psi entry in the wheel and strut rows).
    Its tangent (`_velocities_jvp`) is written as dense sums over the (10, 4) Jacobian, which
    reverse mode transposes into a few fused loops; the two agree on the Jacobians that
    `chassis_kinematics` builds, whose structural entries are constants and whose arm row
    repeats one entry (checked in `tests/test_physics.py`)."""
    J, (v_X, v_Z, v_th, v_psi) = entries(jac), unstack(qbd)
    arm = v_th + v_psi
    rows = [J[r][0] * v_X + J[r][1] * v_Z + J[r][2] * v_th for r in range(4, 10)]
    return jnp.stack([v_X, v_Z, v_X + J[2][2] * arm, v_Z + J[3][2] * arm] + rows)


@_velocities.defjvp
def _velocities_jvp(primals, tangents):
    (jac, qbd), (t_jac, t_qbd) = primals, tangents
    return _velocities(jac, qbd), jnp.sum(t_jac * qbd + jac * t_qbd, axis=-1)


def _kappa(curv, l, qbd, ld, Wd_x):
    """Velocity-product accelerations (the acceleration of every point with q'' = 0) for
    rates qbd (strut length rates ld, wheel centres' x velocities Wd_x) at a configuration
    with strut lengths l and the terms `curv` of `with_rates`; derivation in `kinematics`."""
    (c, h1, h2, D), (ca, sa, cb, sb, half_arm) = curv
    _, _, thd, psid = unstack(qbd)
    bd = thd + psid
    k_Ax, k_Az = -c * ca * thd**2, -c * sa * thd**2
    k_l = ((k_Az - h1 * k_Ax + 2 * ld * thd * (sa - h1 * ca) - h2 * Wd_x**2) / D
           + l * thd**2)
    k_Wx = k_Ax + k_l * sa + 2 * ld * ca * thd - l * sa * thd**2
    k_Wz = k_Az - k_l * ca + 2 * ld * sa * thd + l * ca * thd**2
    zero = jnp.zeros_like(thd)
    (k_Wx0, k_Wx1), (k_Wz0, k_Wz1), (k_l0, k_l1) = unstack(k_Wx), unstack(k_Wz), unstack(k_l)
    return jnp.stack([zero, zero, -half_arm * cb * bd**2, -half_arm * sb * bd**2,
                      k_Wx0, k_Wz0, k_Wx1, k_Wz1, k_l0, k_l1])


def kinematics(params: Params, ref: StaticRef, terrain: Terrain, q, qd) -> Kinematics:
    """Positions, Jacobians and velocity-product accelerations of all points at the state
    (q, qd) (6,) each; see `chassis_kinematics`."""
    (qb, _), (qbd, _) = jnp.split(q, [4]), jnp.split(qd, [4])
    return chassis_kinematics(params, ref, terrain, qb, qbd)


def chassis_kinematics(params: Params, ref: StaticRef, terrain: Terrain, qb, qbd,
                       contact_guess=None) -> Kinematics:
    """`kinematics` from the chassis and arm block alone, q_b = (X, Z, theta, psi) and its
    rates (4,) each: the wheel angles and spin rates do not enter. Hand-derived.

    Wheel i: attach point A, wheel centre W = A - l e2 with the constraint
    Phi = W_z - h(W_x) - R = 0. Differentiating Phi once and twice (D = cos a + h' sin a):
        l'     = [A_z' - h' A_x' + l theta' (sin a - h' cos a)] / D
        kappa_l = [kappa_Az - h' kappa_Ax + 2 l' theta' (sin a - h' cos a) - h'' W_x'^2] / D
                  + l theta'^2
    where kappa is the part of the acceleration with q'' = 0.
    """
    X, Z, theta, psi = unstack(qb)
    x_c, h0, h1c, h2 = local_terrain(params, ref, terrain, qb, contact_guess)
    a = ref.theta0 + theta
    # Cosines and sines as arithmetic that fuses (`rover_jax.trig`): XLA's own are evaluated
    # again in every fusion that uses them, about a dozen here.
    ca, sa = cos_sin(a)
    z_c = ref.z_s + Z
    b = a + psi
    cb, sb = cos_sin(b)
    half_arm = 0.5 * params.L
    one, zero = jnp.ones_like(X), jnp.zeros_like(X)

    side = jnp.stack([one, -one])
    c = 0.5 * params.L0 * side  # signed half wheelbase (2,)
    R = radii(params)
    A_x = X + c * ca
    A_z = z_c + c * sa
    # Strut length on the local quadratic terrain (closed form, as in the reference).
    l = _strut_length(A_x, A_z, ca, sa, R, (x_c, h0, h1c, h2))
    W_x = A_x + l * sa
    W_z = A_z - l * ca
    h1 = h1c + h2 * (W_x - x_c)
    D = ca + h1 * sa
    # Jacobians (rows over q_b = X, Z, theta, psi), per wheel (2, 4).
    e_th = jnp.stack([zero, zero, one, zero])
    J_Ax = jnp.stack([jnp.ones_like(c), jnp.zeros_like(c), -c * sa, jnp.zeros_like(c)], -1)
    J_Az = jnp.stack([jnp.zeros_like(c), jnp.ones_like(c), c * ca, jnp.zeros_like(c)], -1)
    J_l = (J_Az - h1[:, None] * J_Ax + (l * (sa - h1 * ca))[:, None] * e_th) / D[:, None]
    J_Wx = J_Ax + sa * J_l + (l * ca)[:, None] * e_th
    J_Wz = J_Az - ca * J_l + (l * sa)[:, None] * e_th
    J_C = jnp.stack([jnp.stack([one, zero, zero, zero]), jnp.stack([zero, one, zero, zero])])
    J_P = jnp.stack([jnp.stack([one, zero, -half_arm * sb, -half_arm * sb]),
                     jnp.stack([zero, one, half_arm * cb, half_arm * cb])])
    (J_Wx0, J_Wx1), (J_Wz0, J_Wz1) = unstack(J_Wx), unstack(J_Wz)
    jac = jnp.concatenate([J_C, J_P, jnp.stack([J_Wx0, J_Wz0, J_Wx1, J_Wz1]), J_l])
    (W_x0, W_x1), (W_z0, W_z1), (l0, l1) = unstack(W_x), unstack(W_z), unstack(l)
    pos = jnp.stack([X, z_c, X + half_arm * cb, z_c + half_arm * sb,
                     W_x0, W_z0, W_x1, W_z1, l0, l1])
    curv = jnp.concatenate([c, h1, jnp.broadcast_to(h2, (2,)), D,
                            jnp.stack([ca, sa, cb, sb, half_arm + zero])])
    return _finish(params, terrain, qbd, pos, jac, curv)


def with_rates(params: Params, kin: Kinematics, qbd) -> Kinematics:
    """The rate-dependent parts of `kin` (velocities, velocity-product accelerations, strut
    forces, normal loads, tread speeds) for new chassis rates qbd at the same configuration;
    exact, and cheap: the configuration (its terrain lookups, and the cosines and sines in
    kin.curv) is reused."""
    c, h1, h2, D, rest = jnp.split(kin.curv, [2, 4, 6, 8])
    curv = (c, h1, h2, D), unstack(rest)
    ca = curv[1][0]  # cos(theta0 + theta)
    vel = _velocities(kin.jac, qbd)
    v = unstack(vel)
    l, ld = jnp.split(kin.pos, [8])[1], jnp.stack(v[8:10])
    tread = jnp.stack([v[4], v[6]])  # the wheel centres' x velocities
    K = jnp.stack([params.K_F, params.K_R])
    C = jnp.stack([params.C_F, params.C_R])
    d = jnp.stack([params.l_nF, params.l_nR]) - l
    f_strut = K * d - C * ld
    F_z = _smooth_positive(f_strut * ca + params.m_w * params.g)
    return dataclasses.replace(kin, vel=vel, kappa=_kappa(curv, l, qbd, ld, tread),
                               strut_force=f_strut, compression=d, normal_load=F_z,
                               tread_speed=tread)


def radii(params: Params):
    return jnp.stack([params.R_F, params.R_R])


def wheel_inertias(params: Params):
    return jnp.stack([params.J_wF, params.J_wR])


def tyre_traction(params: Params, kin: Kinematics, omega, classic: bool = False):
    """F_x (2,) [N] for wheel spin rates omega (2,) [rad/s]."""
    R = radii(params)
    return longitudinal_force(kin.tread_speed, R * omega, kin.normal_load, kin.mu, params.C_x,
                              params.v_eps, classic)


def _body_masses(params: Params):
    return jnp.stack([params.m0, params.m_arm, params.m_w, params.m_w])


def mass_matrix(params: Params, kin: Kinematics):
    """(4, 4) mass matrix of q_b = (X, Z, theta, psi), wheel masses included:
    sum_k m_k J_k^T J_k + J0 e_theta e_theta^T + J_arm e_arm e_arm^T over the point masses k
    (chassis CoM, arm CoM, two wheel centres), written from the structure of their Jacobians
    (`kinematics`): the chassis CoM's rows are the unit vectors of X and Z, the arm CoM's are
    (1, 0, s, s) and (0, 1, c, c) with (s, c) = L/2 (-sin b, cos b), and no wheel row has a
    psi entry. The dense sum multiplied every structural zero (XLA keeps x * 0 for floats)
    and was 10% of an open-loop step; `tests/test_physics.py` checks the two agree."""
    m0, ma, mw = params.m0, params.m_arm, params.m_w
    J = entries(kin.jac)
    s, c = J[2][2], J[3][2]
    w = J[4:8]  # the wheel centres' rows (their psi entries are 0)
    W = {(i, j): sum(row[i] * row[j] for row in w) for i in range(3) for j in range(i, 3)}
    arm_inertia = params.J_arm + ma * (s * s + c * c)
    M00 = m0 + ma + mw * W[0, 0]
    M01 = mw * W[0, 1]
    M02 = ma * s + mw * W[0, 2]
    M03 = ma * s
    M11 = m0 + ma + mw * W[1, 1]
    M12 = ma * c + mw * W[1, 2]
    M13 = ma * c
    M22 = params.J0 + arm_inertia + mw * W[2, 2]
    return jnp.stack([jnp.stack([M00, M01, M02, M03]),
                      jnp.stack([M01, M11, M12, M13]),
                      jnp.stack([M02, M12, M22, arm_inertia]),
                      jnp.stack([M03, M13, arm_inertia, arm_inertia])])


def bias_forces(params: Params, kin: Kinematics):
    """(4,) Coriolis/centripetal terms plus gravity: sum_k m_k J_k^T (kappa_k + g e_z), with
    the Jacobians' structure used as in `mass_matrix`."""
    m0, ma, mw, g = params.m0, params.m_arm, params.m_w, params.g
    zero = jnp.zeros_like(m0)
    masses = jnp.stack([m0, m0, ma, ma, mw, mw, mw, mw, zero, zero])
    return _bias(masses, g, kin.kappa, kin.jac)


_UP = (0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0)  # the z rows of the points


@jax.custom_jvp
def _bias(masses, g, kappa, jac):
    """`bias_forces` from the points' masses (10,) (0 for the strut rows), written from the
    Jacobian's structure; its tangent as dense sums over the (10, 4) Jacobian (see
    `_velocities`; the masses must repeat as `bias_forces` spreads them)."""
    m0, ma, mw = masses[0], masses[2], masses[4]
    J = entries(jac)
    s, c = J[2][2], J[3][2]
    k = unstack(kappa)
    acc_arm_x, acc_arm_z = k[2], k[3] + g
    acc = [k[4], k[5] + g, k[6], k[7] + g]  # wheel centres: x, z of front, then rear
    w = [sum(acc[r] * J[4 + r][i] for r in range(4)) for i in range(3)]
    arm_pitch = ma * (s * acc_arm_x + c * acc_arm_z)
    return jnp.stack([m0 * k[0] + ma * acc_arm_x + mw * w[0],
                      m0 * (k[1] + g) + ma * acc_arm_z + mw * w[1],
                      arm_pitch + mw * w[2],
                      arm_pitch])


@_bias.defjvp
def _bias_jvp(primals, tangents):
    (masses, g, kappa, jac), (t_m, t_g, t_kappa, t_jac) = primals, tangents
    up = jnp.asarray(_UP, kappa.dtype)
    acc = kappa + g * up
    t_acc = masses * (t_kappa + t_g * up) + t_m * acc
    tangent = jnp.sum(t_acc[:, None] * jac + (masses * acc)[:, None] * t_jac, axis=0)
    return _bias(masses, g, kappa, jac), tangent


def strut_forces(kin: Kinematics):
    """(4,) generalised force of the two struts (spring and damper) on q_b."""
    return vecmat(kin.strut_force, jnp.split(kin.jac, [8])[1])


def traction_forces(kin: Kinematics, traction):
    """(4,) generalised force of the tyre tractions on q_b through the wheel centres."""
    rows = unstack(kin.jac)
    return vecmat(traction, jnp.stack([rows[4], rows[6]]))


def motor_forces(torques, tau_arm):
    """(4,) reaction of the wheel motors on the chassis pitch and the arm torque on psi."""
    zero = jnp.zeros_like(tau_arm)
    return jnp.stack([zero, zero, small_sum(torques) + zero, tau_arm])


def generalized_forces(params: Params, kin: Kinematics, traction, torques, tau_arm):
    """(4,) Q_b from struts, tyre tractions, motor reactions and the arm motor."""
    return strut_forces(kin) + traction_forces(kin, traction) + motor_forces(torques, tau_arm)


def spin_reaction_force(params: Params, spin_acceleration):
    """(4,) generalised force on q_b of the motors' reaction J_wi phi_i'' on the chassis: the
    part of T_i = J_wi phi_i'' + R_i F_xi that does not pass through the tyre."""
    J = small_sum(wheel_inertias(params) * spin_acceleration)
    zero = jnp.zeros_like(J)
    return jnp.stack([zero, zero, J, zero])


def body_acceleration(params: Params, kin: Kinematics, traction, torques, tau_arm):
    """q_b'' (4,) given the tyre tractions (2,), wheel torques (2,) and arm torque."""
    M = mass_matrix(params, kin)
    rhs = generalized_forces(params, kin, traction, torques, tau_arm) - bias_forces(params, kin)
    return solve_spd4(M, rhs)


def wheel_acceleration(params: Params, traction, torques):
    """phi_i'' (2,) = (T_i - R_i F_xi) / J_wi."""
    return (torques - radii(params) * traction) / wheel_inertias(params)


def energy(params: Params, ref: StaticRef, terrain: Terrain, state: State):
    """Kinetic plus potential energy T + V [J] (gravity and springs)."""
    kin = kinematics(params, ref, terrain, state.q, state.qd)
    qbd = state.qd[:4]
    M = mass_matrix(params, kin)
    T = 0.5 * qbd @ M @ qbd + 0.5 * jnp.sum(wheel_inertias(params) * state.qd[4:] ** 2)
    m = _body_masses(params)
    z = kin.pos[jnp.array([1, 3, 5, 7])]
    K = jnp.stack([params.K_F, params.K_R])
    V = params.g * jnp.sum(m * z) + 0.5 * jnp.sum(K * kin.compression**2)
    return T + V


def power_terms(params: Params, kin: Kinematics, state: State, traction, torques, tau_arm):
    """Instantaneous power [W] of (motors, dampers, tyre slip)."""
    omega = state.qd[4:]
    motors = jnp.sum(torques * (omega + state.qd[2])) + tau_arm * state.qd[3]
    ld = kin.vel[8:10]
    C = jnp.stack([params.C_F, params.C_R])
    dampers = -jnp.sum(C * ld**2)
    slip = jnp.sum(traction * (kin.tread_speed - radii(params) * omega))
    return motors, dampers, slip
