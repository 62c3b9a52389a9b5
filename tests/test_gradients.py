"""Gradients of rollouts (float64): reverse mode against central finite differences, forward
against reverse mode, and vmap-of-grad against grad-of-vmap.

One loss, one compiled value-and-grad: parameters (K_F, C_F, C_x, mu) and the initial speed v0
are one vector, inputs and terrain are arguments, so every scenario reuses the compilation
(reverse mode through the IMEX rollout compiles for tens of seconds)."""

from __future__ import annotations

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import pytest

import rover_jax
from bench.workloads import closed_loop_workload

from _scenarios import FLAT, P, REF, SINE, parabola

DT = 1e-3
K = 300
NAMES = ("K_F", "C_F", "C_x", "mu", "v0")


def _record(params, ref, terrain, law, command, state):
    return state.q[0], state.q[2], state.qd[4]


def loss(theta, u, terrain):
    """Mean of x^2 + 1e3 pitch^2 + 1e-2 omega_F^2 over a 0.3 s IMEX rollout."""
    p = P.replace(K_F=theta[0], C_F=theta[1], C_x=theta[2], mu=theta[3])
    state0 = rover_jax.initial_state(p, theta[4])
    _, _, (x, pitch, omega_f) = rover_jax.rollout(p, terrain, state0,
                                                  rover_jax.uniform_inputs(u, DT), record=_record)
    return jnp.mean(x**2 + 1e3 * pitch**2 + 1e-2 * omega_f**2)


def _theta(v0):
    return jnp.array([P.K_F, P.C_F, P.C_x, P.mu, v0])


def _inputs(T_F, T_R):
    t = jnp.arange(K) * DT
    return jnp.stack([T_F + 10.0 * jnp.sin(2 * np.pi * 3 * t), T_R + 10.0 * jnp.cos(15.0 * t),
                      REF.tau_hold + 5.0 * jnp.sin(20.0 * t)], axis=-1)


MODERATE = _inputs(20.0, 30.0)
SATURATING = _inputs(200.0, 400.0)  # tractions of 2 and 1.3 kN against mu F_z ~ 1 kN


@pytest.fixture(scope="module")
def batched_value_and_grad():
    """vmap of value-and-grad over theta (batch of 2 n + 1: a point and its central
    differences), so one call gives the gradient and every finite difference, and one
    compilation serves all the scenarios and the vmap/grad commutation test."""
    return jax.jit(jax.vmap(jax.value_and_grad(loss), in_axes=(0, None, None)))


def _fd_points(theta):
    n = theta.shape[0]
    h = 1e-5 * jnp.maximum(jnp.abs(theta), 1.0)
    E = jnp.diag(h)
    return jnp.concatenate([theta[None], theta + E, theta - E]), h, n


def _check_against_fd(vg, theta, u, terrain, rtol=1e-5, label=""):
    points, h, n = _fd_points(theta)
    L, G = vg(points, u, terrain)
    L, g = np.asarray(L), np.asarray(G[0])
    fd = (L[1:n + 1] - L[n + 1:]) / (2 * np.asarray(h))
    L0 = float(L[0])
    scale = np.maximum(np.abs(np.asarray(theta)), 1.0)
    # Relative to each component, with a floor at 1e-9 of the loss per unit relative change
    # (the FD round-off is ~1e-11 of it).
    tol = rtol * np.abs(g) + 1e-9 * abs(L0) / scale
    rel = np.abs(g - fd) / np.maximum(np.abs(g), 1e-300)
    print(f"\n{label}: loss {L0:.6g}")
    for name, gi, fi, ri in zip(NAMES, g, fd, rel):
        print(f"  d/d{name:4s} AD {gi: .10e}  FD {fi: .10e}  rel {ri:.1e}")
    np.testing.assert_array_less(np.abs(g - fd), tol)
    return L0, g


def test_grad_matches_fd_rolling_on_flat(batched_value_and_grad):
    _check_against_fd(batched_value_and_grad, _theta(1.0), MODERATE, FLAT, label="flat, v0 = 1")


def test_grad_matches_fd_rolling_on_curved_c2_terrain(batched_value_and_grad):
    _check_against_fd(batched_value_and_grad, _theta(1.0), MODERATE, parabola(),
                      label="parabola")


@pytest.mark.xfail(strict=True, reason="known limitation: sampled terrain is C^2; a step map "
                   "that is C^1 needs C^3 terrain (h-triple-prime jumps at grid nodes)")
def test_grad_matches_fd_rolling_on_sine_terrain(batched_value_and_grad):
    """Known limitation, kept as a strict xfail so that it is noticed when fixed. The
    accelerations contain h'' at the contacts, so the Jacobian of a step contains the third
    derivative of h, which the C^2 quintic interpolant of a sampled terrain lets jump at every
    grid node: the rollout is C^1 only piecewise, and AD and central differences differ by
    1.9e-3 (K_F), 1.2e-4 (C_F), 3.3e-5 (v0) relative here, against 1e-8 on flat and on C^3
    (parabola) ground (5.9e-3 with the earlier C^1 interpolant). A C^3 interpolant would
    remove it."""
    _check_against_fd(batched_value_and_grad, _theta(1.0), MODERATE, SINE, label="sine")


def test_grad_matches_fd_from_rest(batched_value_and_grad):
    _, g = _check_against_fd(batched_value_and_grad, _theta(0.0), MODERATE, FLAT,
                             label="from rest")
    assert np.all(np.isfinite(g))


def test_grad_matches_fd_with_saturated_tyres(batched_value_and_grad):
    L, g = _check_against_fd(batched_value_and_grad, _theta(0.5), SATURATING, FLAT,
                             label="saturated")
    # mu matters once the tyres saturate, and has no effect at all in the linear range.
    assert abs(g[3]) * float(P.mu) > 1e-2 * L
    _, G_lin = batched_value_and_grad(_fd_points(_theta(0.5))[0], MODERATE, FLAT)
    assert float(G_lin[0, 3]) == 0.0


def test_forward_and_reverse_mode_agree(batched_value_and_grad):
    theta = _theta(0.5)
    jac = jax.jit(jax.jacfwd(loss))(theta, SATURATING, FLAT)
    _, G = batched_value_and_grad(_fd_points(theta)[0], SATURATING, FLAT)
    np.testing.assert_allclose(np.asarray(jac), np.asarray(G[0]), rtol=1e-9, atol=0)


def test_vmap_of_grad_equals_grad_of_vmap(batched_value_and_grad):
    # A batch (of the compiled size 11) whose members differ in K_F, mu and v0.
    points, _, _ = _fd_points(_theta(0.5))
    rng = np.random.default_rng(0)
    thetas = points * jnp.asarray(rng.uniform(0.7, 1.3, points.shape))
    _, vmap_of_grad = batched_value_and_grad(thetas, SATURATING, FLAT)
    grad_of_vmap = jax.jit(jax.grad(
        lambda th: jnp.sum(jax.vmap(loss, in_axes=(0, None, None))(th, SATURATING, FLAT))))(thetas)
    np.testing.assert_allclose(np.asarray(vmap_of_grad), np.asarray(grad_of_vmap),
                               rtol=1e-10, atol=0)
    assert np.min(np.abs(np.diff(np.asarray(vmap_of_grad)[:, 3]))) > 0  # rows differ


def _loops(jaxpr) -> int:
    """Number of while loops (fori_loop included) in a jaxpr, nested ones counted."""
    count = 0
    for eqn in jaxpr.eqns:
        count += eqn.primitive.name == "while"
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            count += _loops(sub)
    return count


def test_reverse_mode_does_not_rerun_the_solver_loops():
    """The checkpointed interval saves the iterates its loops converged to (the spin rates'
    Newton solves, the contact abscissae), so the gradient's program holds the loops once,
    as the forward's does; without the policy the recomputation holds each a second time."""
    u = MODERATE[:4]
    forward = jax.make_jaxpr(loss)(_theta(1.0), u, SINE).jaxpr
    backward = jax.make_jaxpr(jax.grad(loss))(_theta(1.0), u, SINE).jaxpr
    assert _loops(forward) > 0
    assert _loops(backward) == _loops(forward), (_loops(backward), _loops(forward))


def _pads_in_loops(jaxpr, inside: bool = False) -> int:
    """Number of pad equations inside loops (scan, while) of a jaxpr, nested ones counted."""
    count = 0
    for eqn in jaxpr.eqns:
        count += inside and eqn.primitive.name == "pad"
        loop = eqn.primitive.name in ("scan", "while")
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            count += _pads_in_loops(sub, inside or loop)
    return count


def test_reverse_mode_through_the_step_adds_no_pads():
    """The step takes the entries of its small arrays with jnp.split (`linalg.unstack`,
    `linalg.entries`), whose transpose is one concatenate. Indexing x[i] transposes to a pad
    of the cotangent to x's full shape, one per entry, summed: 367 pads in this open-loop
    gradient's loop and 672 in the closed loop's before, and 1.2-1.25x slower gradients.
    The controller's small eliminations are not differentiated at all (`inverse_small`)."""
    state0 = rover_jax.initial_state(P, 1.0)

    def final_loss(theta):  # the rollout alone: the statics' own derivatives are not at stake
        p = P.replace(K_F=theta[0], C_F=theta[1], C_x=theta[2], mu=theta[3])
        final, _, _ = rover_jax.rollout(p, SINE, state0, rover_jax.uniform_inputs(MODERATE[:4], DT),
                                        record=None, ref=REF)
        return jnp.sum(final.q**2) + jnp.sum(final.qd**2)

    open_loop = jax.make_jaxpr(jax.grad(final_loss))(_theta(1.0)[:4]).jaxpr
    fn, args = closed_loop_workload(batch=2, steps=3, dtype=jnp.float64, grad=True)
    closed_loop = jax.make_jaxpr(fn)(*args).jaxpr
    assert _loops(open_loop) > 0 and _loops(closed_loop) > 0
    assert _pads_in_loops(open_loop) == 0
    assert _pads_in_loops(closed_loop) == 0
