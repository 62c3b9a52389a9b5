"""Sensor channels of the planar model (docs/interfaces.md, Sensor channels): the chassis
accelerometer at rest and against differences of the simulated velocities."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import rover_jax
from rover_jax.planar.actuators import OpenLoop
from rover_jax.planar import measurements

from _scenarios import FLAT, P, REF, parabola


def test_accelerometer_at_rest_reads_gravity_in_the_chassis_frame():
    state = rover_jax.initial_state(P, 0.0)
    command = jnp.stack([0.0, 0.0, REF.tau_hold])
    m = jax.jit(measurements, static_argnums=3)(P, REF, FLAT, OpenLoop(), command, state)
    g, theta0 = float(P.g), float(REF.theta0)
    assert abs(float(m["acc_z"]) - g * np.cos(theta0)) < 1e-9
    assert abs(float(m["acc_x"]) - g * np.sin(theta0)) < 1e-9
    assert abs(theta0) > 1e-4  # the static pitch is not zero, so acc_x is a real check


def _acceleration_error(h: float, duration: float = 0.6) -> float:
    """Largest gap [m/s^2] between the accelerometer turned back into the CoM's world-frame
    acceleration and central differences of the simulated X', Z' at step h, rolling on a
    curved valley under constant torques (smooth motion, no slip-sign change)."""
    K = int(round(duration / h))
    u = jnp.broadcast_to(jnp.stack([25.0, 35.0, REF.tau_hold]), (K, 3))
    state0 = rover_jax.initial_state(P, 0.3)
    _, _, rec = rover_jax.rollout(P, parabola(), state0, rover_jax.uniform_inputs(u, h))
    vx, vz = np.asarray(rec["vx"]), np.asarray(rec["vz"])
    a = float(REF.theta0) + np.asarray(rec["pitch"])
    fx, fz = np.asarray(rec["acc_x"]), np.asarray(rec["acc_z"])
    ax = fx * np.cos(a) - fz * np.sin(a)
    az = fx * np.sin(a) + fz * np.cos(a) - float(P.g)
    dvx = (vx[2:] - vx[:-2]) / (2 * h)
    dvz = (vz[2:] - vz[:-2]) / (2 * h)
    # The first 0.1 s are left out: the start's suspension transient is the fastest motion.
    skip = int(round(0.1 / h))
    return float(max(np.max(np.abs(ax[1:-1] - dvx)[skip:]), np.max(np.abs(az[1:-1] - dvz)[skip:])))


def test_accelerometer_agrees_with_differences_of_the_velocities_to_second_order():
    # Both the scheme (second order) and the central difference err as h^2 once h is in the
    # asymptotic range (below 1 ms here; test_integrators fits its order there too).
    coarse, fine = _acceleration_error(2.5e-4), _acceleration_error(1.25e-4)
    assert fine < 3e-3, (coarse, fine)
    assert coarse / fine > 3.0, (coarse, fine)
