"""Static equilibrium on flat ground (paper eq 1-4), solved on the full model.

The equilibrium minimises the potential V(z_c, a) of docs/model.md section 3 with the arm held at
psi0 and both wheels on the ground: gravity of chassis, arm and wheels plus the two springs,
whose lengths follow the same strut geometry as the dynamics (l_i = (A_i,z - R_i) / cos a).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .model import State, StaticRef
from .params import Params

_NEWTON_ITERATIONS = 12


def _potential(params: Params, x):
    z_c, a = x[0], x[1]
    b = a + params.psi0
    V = params.g * (params.m0 * z_c + params.m_arm * (z_c + 0.5 * params.L * jnp.sin(b))
                    + params.m_w * (params.R_F + params.R_R))
    for side, K, R, l_n in ((1.0, params.K_F, params.R_F, params.l_nF),
                            (-1.0, params.K_R, params.R_R, params.l_nR)):
        l = (z_c + side * 0.5 * params.L0 * jnp.sin(a) - R) / jnp.cos(a)
        V = V + 0.5 * K * (l_n - l) ** 2
    return V


def _newton_step(params: Params, x):
    """x - H^-1 dV/dx for the 2 x 2 Hessian H of V in (z_c, a), solved in closed form."""
    g = jax.grad(_potential, argnums=1)(params, x)
    H = jax.hessian(_potential, argnums=1)(params, x)
    det = H[0, 0] * H[1, 1] - H[0, 1] * H[1, 0]
    return x - jnp.stack([H[1, 1] * g[0] - H[0, 1] * g[1],
                          H[0, 0] * g[1] - H[1, 0] * g[0]]) / det


@jax.jit
def static_equilibrium(params: Params) -> StaticRef:
    """z_s, theta0 and the arm holding torque of the static rover on flat ground.

    Newton on dV = 0 from the unloaded level chassis; V is nearly quadratic, so it converges
    in a few iterations. The iterations run in a loop on stop-gradient parameters, and one
    differentiable Newton step from the converged point carries the exact first derivatives
    in every parameter (implicit function theorem: dV = 0 there), as for the wheel-spin
    solve. Traced once instead of twelve times: unrolled, the Hessians of this solve were
    half of the identification Jacobian's program.
    """
    fixed = jax.lax.stop_gradient(params)
    z0 = unloaded_height(fixed)
    x = jnp.stack([z0, jnp.zeros_like(z0)])
    x = jax.lax.fori_loop(0, _NEWTON_ITERATIONS, lambda k, x: _newton_step(fixed, x), x)
    x = _newton_step(params, jax.lax.stop_gradient(x))
    z_s, theta0 = x[0], x[1]
    tau_hold = params.m_arm * params.g * 0.5 * params.L * jnp.cos(theta0 + params.psi0)
    return StaticRef(z_s=z_s, theta0=theta0, tau_hold=tau_hold)


def unloaded_height(params: Params):
    """CoM height of the level chassis with both springs at their natural length [m]."""
    return 0.5 * (params.R_F + params.l_nF + params.R_R + params.l_nR)


def initial_state(params: Params, v0=0.0, dtype=None) -> State:
    """The static equilibrium (Z = theta = 0, arm at psi0), rolling forward at speed v0 without
    slip (v0 = 0: at rest)."""
    dtype = dtype or params.m0.dtype
    v0 = jnp.asarray(v0, dtype=dtype)
    zero = jnp.zeros((), dtype)
    q = jnp.stack([zero, zero, zero, params.psi0.astype(dtype), zero, zero])
    qd = jnp.stack([v0, zero, zero, zero, v0 / params.R_F, v0 / params.R_R])
    return State(q=q, qd=qd)
