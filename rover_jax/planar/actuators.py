"""Actuator laws: how a held command becomes motor torques inside an integration step.

A law is a pytree (its gains are differentiable leaves) with `wheel_torques(command, traction)`
and `arm_torque(command)`. It is evaluated at every stage of the integrator, because a local
force loop acts far faster than any control period (docs/model.md section 8: with K_F = 200 the
loop's rate is near 6e6 1/s). The implicit wheel-spin solve needs the torque to be a
non-increasing function of the measured traction, which both laws here are.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class OpenLoop:
    """command = (T_F, T_R, tau_arm) [N m], applied as given."""

    def wheel_torques(self, command, traction):
        return command[:2] + 0.0 * traction

    def arm_torque(self, command):
        return command[2]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ForceLoop:
    """Local explicit force loop (eq 61): T_i = K_F,i (F_i^des - F_xi), F_xi the tyre's own
    traction (ideal sensor). command = (F_F^des, F_R^des, tau_arm) [N, N, N m].

    K_F: (2,) loop gains [m]; T_max: (2,) motor torque limits [N m] (smooth saturation,
    infinite by default)."""

    K_F: jax.Array
    T_max: jax.Array = dataclasses.field(default_factory=lambda: jnp.array([jnp.inf, jnp.inf]))

    def wheel_torques(self, command, traction):
        T = self.K_F * (command[:2] - traction)
        finite = jnp.isfinite(self.T_max)
        T_max = jnp.where(finite, self.T_max, 1.0)
        return jnp.where(finite, T_max * jnp.tanh(T / T_max), T)

    def arm_torque(self, command):
        return command[2]
