"""Desired task trajectories x~_d(t) = (X_d, theta_d, z_ee,d) as data (docs/model.md section 6).

A `Trajectory` is a pytree of arrays: a constant offset plus a sum of primitives, each acting
on the three task coordinates at once, and an optional sampled curve:

- polynomial moves: a quintic (minimum-jerk) transition by `delta` between `t0` and
  `t0 + duration`, zero velocity and acceleration at both ends, so x_d is C^2 everywhere;
- smoothed steps: the same quintic centred on the step time, `duration` = the smoothing time;
- sinusoids: amplitude, angular frequency and phase per coordinate;
- a sampled curve: knots t_k and values x_k, interpolated by a natural cubic spline (C^2),
  held constant outside the knots.

`evaluate(traj, t)` returns (x_d, x_d', x_d'') in closed form (no autodiff), each (3,).
Every leaf is an array, so `jax.vmap` batches trajectories (same number of moves and knots)
and `jax.grad` differentiates through their parameters. Coordinates: X [m] from the start,
theta [rad] above the static pitch theta0 (as in the state), z_ee [m] the end effector's
absolute height above flat ground.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Trajectory", "evaluate", "constant", "polynomial_move", "smoothed_step",
           "sinusoid", "sampled", "combine"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """offset (3,); moves: delta, t0, duration (k, 3); sines: amplitude, omega, phase (s, 3);
    spline: knots (N,), values (N, 3), second derivatives (N, 3) (N = 0: no curve)."""

    offset: jax.Array
    move_delta: jax.Array
    move_t0: jax.Array
    move_duration: jax.Array
    sine_amplitude: jax.Array
    sine_omega: jax.Array
    sine_phase: jax.Array
    knots: jax.Array
    knot_values: jax.Array
    knot_curvature: jax.Array


def _as3(v, dtype):
    return jnp.broadcast_to(jnp.asarray(v, dtype), (3,))


def _empty(dtype):
    z = jnp.zeros((0, 3), dtype)
    return dict(move_delta=z, move_t0=z, move_duration=z, sine_amplitude=z, sine_omega=z,
                sine_phase=z, knots=jnp.zeros((0,), dtype), knot_values=z, knot_curvature=z)


def constant(value, dtype=None) -> Trajectory:
    """x_d(t) = value (3,) for all t."""
    dtype = dtype or jnp.result_type(float)
    return Trajectory(offset=_as3(value, dtype), **_empty(dtype))


def polynomial_move(start, end, t0, duration, dtype=None) -> Trajectory:
    """Quintic move from `start` to `end` (3,) over [t0, t0 + duration] (scalars or (3,))."""
    dtype = dtype or jnp.result_type(float)
    start, end = _as3(start, dtype), _as3(end, dtype)
    base = constant(start, dtype)
    return dataclasses.replace(base, move_delta=(end - start)[None],
                               move_t0=_as3(t0, dtype)[None],
                               move_duration=_as3(duration, dtype)[None])


def smoothed_step(start, end, t_step, smoothing, dtype=None) -> Trajectory:
    """A step from `start` to `end` at t_step, smoothed by a quintic over `smoothing` [s]."""
    t_step = jnp.asarray(t_step)
    return polynomial_move(start, end, t_step - 0.5 * jnp.asarray(smoothing), smoothing, dtype)


def sinusoid(offset, amplitude, frequency, phase=0.0, dtype=None) -> Trajectory:
    """x_d = offset + amplitude sin(2 pi frequency t + phase), per coordinate; frequency [Hz]."""
    dtype = dtype or jnp.result_type(float)
    base = constant(offset, dtype)
    return dataclasses.replace(base, sine_amplitude=_as3(amplitude, dtype)[None],
                               sine_omega=(2 * jnp.pi * _as3(frequency, dtype))[None],
                               sine_phase=_as3(phase, dtype)[None])


def _natural_spline_curvature(t, y):
    """Second derivatives M (N, 3) of the natural cubic spline through (t, y): the tridiagonal
    system h_{k-1} M_{k-1} + 2 (h_{k-1} + h_k) M_k + h_k M_{k+1} = 6 (slope_k - slope_{k-1}),
    M_0 = M_{N-1} = 0. Solved densely (N is small), differentiable in the samples."""
    N = t.shape[0]
    if N < 3:
        return jnp.zeros_like(y)
    h = jnp.diff(t)
    slope = jnp.diff(y, axis=0) / h[:, None]
    rhs = 6.0 * (slope[1:] - slope[:-1])
    n = N - 2
    A = (jnp.diag(2.0 * (h[:-1] + h[1:])) + jnp.diag(h[1:-1], 1) + jnp.diag(h[1:-1], -1)
         if n > 1 else jnp.diag(2.0 * (h[:-1] + h[1:])))
    M_inner = jnp.linalg.solve(A, rhs)
    z = jnp.zeros((1, y.shape[1]), y.dtype)
    return jnp.concatenate([z, M_inner, z], axis=0)


def sampled(t, x, dtype=None) -> Trajectory:
    """A sampled curve: knots t (N,) strictly increasing [s], values x (N, 3); natural cubic
    spline between the knots, constant (first/last value) outside them."""
    dtype = dtype or jnp.result_type(float)
    t = jnp.asarray(t, dtype)
    x = jnp.asarray(x, dtype)
    if t.ndim != 1 or x.shape != (t.shape[0], 3) or t.shape[0] < 2:
        raise ValueError("sampled: expected t (N,) with N >= 2 and x (N, 3)")
    if not bool(np.all(np.diff(np.asarray(t)) > 0)):
        raise ValueError("sampled: knot times must be strictly increasing")
    base = constant(jnp.zeros(3, dtype), dtype)
    return dataclasses.replace(base, knots=t, knot_values=x,
                               knot_curvature=_natural_spline_curvature(t, x))


def combine(*parts: Trajectory) -> Trajectory:
    """Sum of trajectories: offsets add, moves and sines are concatenated (at most one of the
    parts may carry a sampled curve)."""
    curves = [p for p in parts if p.knots.shape[0] > 0]
    if len(curves) > 1:
        raise ValueError("combine: at most one sampled curve")
    cat = lambda name: jnp.concatenate([getattr(p, name) for p in parts], axis=0)
    out = Trajectory(
        offset=sum(p.offset for p in parts),
        move_delta=cat("move_delta"), move_t0=cat("move_t0"), move_duration=cat("move_duration"),
        sine_amplitude=cat("sine_amplitude"), sine_omega=cat("sine_omega"),
        sine_phase=cat("sine_phase"),
        knots=parts[0].knots, knot_values=parts[0].knot_values,
        knot_curvature=parts[0].knot_curvature)
    if curves:
        out = dataclasses.replace(out, knots=curves[0].knots, knot_values=curves[0].knot_values,
                                  knot_curvature=curves[0].knot_curvature)
    return out


def _quintic(s):
    """Minimum-jerk profile p(s) = 10 s^3 - 15 s^4 + 6 s^5 on s in [0, 1] and its derivatives."""
    s = jnp.clip(s, 0.0, 1.0)
    p = s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
    dp = 30.0 * s**2 * (1.0 - s) ** 2
    ddp = 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s)
    return p, dp, ddp


def _spline(traj: Trajectory, t):
    tk, y, M = traj.knots, traj.knot_values, traj.knot_curvature
    N = tk.shape[0]
    inside = (t >= tk[0]) & (t <= tk[-1])
    tc = jnp.clip(t, tk[0], tk[-1])
    k = jnp.clip(jnp.searchsorted(tk, tc, side="right") - 1, 0, N - 2)
    h = tk[k + 1] - tk[k]
    a = (tk[k + 1] - tc) / h
    b = (tc - tk[k]) / h
    x = a * y[k] + b * y[k + 1] + ((a**3 - a) * M[k] + (b**3 - b) * M[k + 1]) * h * h / 6.0
    xd = (y[k + 1] - y[k]) / h + ((1.0 - 3.0 * a * a) * M[k] + (3.0 * b * b - 1.0) * M[k + 1]) * h / 6.0
    xdd = a * M[k] + b * M[k + 1]
    return x, jnp.where(inside, xd, 0.0), jnp.where(inside, xdd, 0.0)


def evaluate(traj: Trajectory, t):
    """(x_d, x_d', x_d'') at time t [s], each (3,) (X [m], theta [rad], z_ee [m])."""
    x = traj.offset
    xd = jnp.zeros_like(x)
    xdd = jnp.zeros_like(x)
    if traj.move_delta.shape[0]:
        T = traj.move_duration
        p, dp, ddp = _quintic((t - traj.move_t0) / T)
        x = x + jnp.sum(traj.move_delta * p, axis=0)
        xd = xd + jnp.sum(traj.move_delta * dp / T, axis=0)
        xdd = xdd + jnp.sum(traj.move_delta * ddp / T**2, axis=0)
    if traj.sine_amplitude.shape[0]:
        A, w = traj.sine_amplitude, traj.sine_omega
        arg = w * t + traj.sine_phase
        x = x + jnp.sum(A * jnp.sin(arg), axis=0)
        xd = xd + jnp.sum(A * w * jnp.cos(arg), axis=0)
        xdd = xdd - jnp.sum(A * w * w * jnp.sin(arg), axis=0)
    if traj.knots.shape[0]:
        s, sd, sdd = _spline(traj, t)
        x, xd, xdd = x + s, xd + sd, xdd + sdd
    return x, xd, xdd
