"""Dugoff tyre (docs/model.md section 4, paper eq 37-44), regularised at standstill."""

from __future__ import annotations

import jax.numpy as jnp

# Guard on the resultant tyre force: keeps lambda = mu F_z / (2 F_R) and its gradient finite
# when both slips vanish (f = 1 there, so the value does not depend on it).
_FORCE_FLOOR = 1e-6
# The classic form divides by (1 - |s|); near full slip that blows up, so it is floored.
_CLASSIC_FLOOR = 0.05


def slip_ratio(V, R_omega, v_eps):
    """Longitudinal slip (eq 39, both branches in one), regularised at standstill.

    s = (V - R w) / max(sqrt(V^2 + v_eps^2), sqrt((R w)^2 + v_eps^2)).
    The max switches where |V| = |R w|; for forward rolling that is where the numerator is
    zero, so s stays C^1 through the switch and finite (|s| < 1) when the rover starts from rest.
    V: tread forward speed over ground [m/s]; R_omega: wheel rim speed R*w [m/s].
    """
    denom = jnp.maximum(jnp.sqrt(V**2 + v_eps**2), jnp.sqrt(R_omega**2 + v_eps**2))
    return (V - R_omega) / denom


def side_slip(v_y, v_x, delta, v_eps):
    """Side slip beta = atan2(v_y, v_x) - delta (eq 37-38), regularised near standstill.

    The regularisation fades the angle out below v_eps, so a wheel at rest has beta -> 0
    rather than an undefined angle.
    """
    speed = jnp.sqrt(v_x**2 + v_y**2 + v_eps**2)
    fade = (speed**2 - v_eps**2) / speed**2
    return (jnp.arctan2(v_y, jnp.sqrt(v_x**2 + 1e-30) * jnp.sign(v_x + 1e-30)) - delta) * fade


def dugoff_reduction(lam):
    """f(lambda) of eq 41: 1 for lambda >= 1, (2 - lambda) lambda below; C^1 at 1."""
    return jnp.where(lam >= 1.0, 1.0, (2.0 - lam) * lam)


def dugoff_forces(s, beta, F_z, mu, C_x, C_y, classic: bool = False):
    """Tyre forces (F_x, F_y) of eq 40-42 for slip s, side slip beta, normal load F_z.

    Paper form (default): F_R = sqrt((C_x s)^2 + (C_y beta)^2), lambda = mu F_z / (2 F_R),
    F_x = -f C_x s, F_y = -f C_y beta. `classic=True` uses the textbook Dugoff that also
    divides the stiffness terms by (1 - |s|) and multiplies lambda by (1 - |s|).
    """
    if classic:
        one_minus = jnp.maximum(1.0 - jnp.abs(s), _CLASSIC_FLOOR)
        kx = C_x * s / one_minus
        ky = C_y * jnp.tan(beta) / one_minus
        F_R = jnp.sqrt(kx**2 + ky**2 + _FORCE_FLOOR**2)
        lam = mu * F_z * one_minus / (2.0 * F_R)
    else:
        kx = C_x * s
        ky = C_y * beta
        F_R = jnp.sqrt(kx**2 + ky**2 + _FORCE_FLOOR**2)
        lam = mu * F_z / (2.0 * F_R)
    f = dugoff_reduction(lam)
    return -f * kx, -f * ky


def longitudinal_force(V, R_omega, F_z, mu, C_x, v_eps, classic: bool = False):
    """Planar tyre traction F_x [N] (positive forward on the chassis) with zero side slip."""
    s = slip_ratio(V, R_omega, v_eps)
    F_x, _ = dugoff_forces(s, jnp.zeros_like(s), F_z, mu, C_x, jnp.ones_like(C_x), classic)
    return F_x
