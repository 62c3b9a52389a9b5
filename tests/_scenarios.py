"""Shared scenarios for the physics, integrator, gradient and batching tests.

Everything here is pure set-up: parameter sets, terrains, input sequences, and one custom
integration loop whose sub-step count is a traced value, so that a convergence study (many
step sizes) compiles once instead of once per step size (`rollout`'s `substeps` is static).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import rover_jax
from rover_jax import terrain as terrain_lib
from rover_jax.planar.integrators import SCHEMES

P = rover_jax.paper_params()
REF = rover_jax.static_equilibrium(P)
FLAT = terrain_lib.flat()
SINE = terrain_lib.sine(0.05, 2.0)


def parabola(curvature=0.2, x_low=0.5):
    """A valley h = curvature/2 (x - x_low)^2 on the standard grid (same N as FLAT and SINE,
    so it shares their compilations). Catmull-Rom reproduces a quadratic exactly, so unlike
    a sampled sine this terrain is C^2: curved ground whose accelerations have no jumps at
    the grid nodes."""
    x = np.asarray(FLAT.x0) + np.asarray(FLAT.dx) * np.arange(FLAT.heights.shape[0])
    return rover_jax.Terrain(x0=FLAT.x0, dx=FLAT.dx,
                             heights=jnp.asarray(0.5 * curvature * (x - x_low) ** 2),
                             mu_scale=FLAT.mu_scale)


def smooth_torques(t, tau_hold):
    """Open-loop commands (T_F, T_R, tau_arm) [N m] at times t (K,): smooth, a few tens of
    N m, always driving (positive) so the slip never changes sign."""
    t = jnp.asarray(t)
    return jnp.stack([20.0 + 10.0 * jnp.sin(2 * np.pi * t),
                      30.0 + 10.0 * jnp.cos(3.0 * t),
                      tau_hold + 5.0 * jnp.sin(4.0 * t)], axis=-1)


def arm_pd_policy(Kp=2000.0, Kd=300.0):
    """Holds the arm at psi0 with tau = tau_hold + Kp (psi0 - psi) - Kd psi'; the wheel
    commands (F_des_F, F_des_R) pass through from the input row."""

    def policy(params, ref, terrain, state, t, u, pstate):
        tau = ref.tau_hold + Kp * (params.psi0 - state.q[3]) - Kd * state.qd[3]
        return u.at[2].set(tau), pstate

    return policy


def make_integrator(scheme, law, policy=None):
    """jit(integrate(params, terrain, state0, u, interval, n_sub)) -> final State.

    K = u.shape[0] control intervals of length `interval` [s], each held over n_sub equal
    steps of `scheme`; n_sub and interval are traced, so one compilation serves every step
    size. The policy (if any) is evaluated once per interval, as in `rollout`.
    """
    step = SCHEMES[scheme]

    @jax.jit
    def integrate(params, terrain, state0, u, interval, n_sub):
        ref = rover_jax.static_equilibrium(params)
        h = interval / n_sub

        def one_interval(k, state):
            if policy is None:
                command = u[k]
            else:
                command, _ = policy(params, ref, terrain, state, k * interval, u[k], None)
            return jax.lax.fori_loop(
                0, n_sub, lambda i, s: step(params, ref, terrain, law, command, s, h), state)

        return jax.lax.fori_loop(0, u.shape[0], one_interval, state0)

    return integrate


def state_vector(state):
    return jnp.concatenate([state.q, state.qd])


def cast_tree(tree, dtype):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), tree)
