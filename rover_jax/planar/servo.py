"""The arm's PD servo of open-loop drives (`rover-jax simulate`, `rover-jax design`).

The paper's model has no arm controller for runs without the two-layer law; a test drive
holds the arm on a servo about a reference angle: tau_arm = tau_hold + K (psi_ref - psi) -
D psi'. With the arm's inertia about its joint, about 6.7 kg m^2 for the preset, that is a
17 rad/s, well-damped loop.
"""

from __future__ import annotations

import jax.numpy as jnp

SERVO_K = 2000.0  # [N m / rad]
SERVO_D = 300.0  # [N m s / rad]
# The servo is sampled once per log interval; its damping term D h / J must stay well below
# 2 for the sampled loop to be stable, which bounds the log interval when it is used.
SERVO_MAX_INTERVAL = 0.02  # [s]


def arm_servo(params, ref, terrain, state, t, u, pstate):
    """A rollout policy: u = (T_F, T_R, psi_ref - psi0) -> command (T_F, T_R, tau_arm)."""
    psi_ref = params.psi0 + u[2]
    tau = ref.tau_hold + SERVO_K * (psi_ref - state.q[3]) - SERVO_D * state.qd[3]
    return jnp.stack([u[0], u[1], tau]), pstate
