"""Four-wheel actuator laws: a held command (8,) = (4 wheel channels, 4 steering angles).

Same protocol as rover_jax/planar/actuators.py (`wheel_torques(command, traction)`, evaluated at
every integrator stage) plus `steering(command)` -> (4,) [rad]. The implicit spin solve needs
each torque to be a non-increasing function of its own wheel's traction; both laws are.
Wheel order fl, fr, rl, rr.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class OpenLoop4:
    """command = (T_fl, T_fr, T_rl, T_rr [N m], delta_fl, delta_fr, delta_rl, delta_rr [rad])."""

    def wheel_torques(self, command, traction):
        return command[:4] + 0.0 * traction

    def steering(self, command):
        return command[4:8]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ForceLoop4:
    """Per-wheel local force loop (eq 61): T_i = K_F,i (F_i^des - F_xi), F_xi the tyre's own
    longitudinal force (ideal sensor). command = (F^des (4,) [N], delta (4,) [rad]).

    K_F: (4,) gains [m]; T_max: (4,) motor torque limits [N m] (smooth tanh saturation,
    infinite by default)."""

    K_F: jax.Array
    T_max: jax.Array = dataclasses.field(default_factory=lambda: jnp.full((4,), jnp.inf))

    def wheel_torques(self, command, traction):
        T = self.K_F * (command[:4] - traction)
        finite = jnp.isfinite(self.T_max)
        T_max = jnp.where(finite, self.T_max, 1.0)
        return jnp.where(finite, T_max * jnp.tanh(T / T_max), T)

    def steering(self, command):
        return command[4:8]
