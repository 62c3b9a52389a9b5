"""Integrator accuracy: convergence order of RK4 and the IMEX scheme on a smooth, non-stiff
run, and the stiff force-loop case of docs/model.md section 8 at the natural 1 ms control
period."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rover_jax
from rover_jax.planar import controller as C
from rover_jax.planar import integrators, model
from rover_jax import trajectories as T
from rover_jax.planar.actuators import ForceLoop, OpenLoop

from _scenarios import (FLAT, P, REF, SINE, arm_pd_policy, make_integrator, parabola,
                        state_vector)

# --------------------------------------------------------------------------------------------
# Convergence order (fit log error against log dt, as diffrax's test_ode_order)

CONV_T = 0.5
CONV_INTERVALS = 10  # commands held over 50 ms intervals; every step size divides them


def _conv_commands():
    t = jnp.arange(CONV_INTERVALS) * (CONV_T / CONV_INTERVALS)
    return jnp.stack([20.0 + 10.0 * jnp.sin(2 * np.pi * t), 30.0 + 10.0 * jnp.cos(3.0 * t),
                      REF.tau_hold + 5.0 * jnp.sin(4.0 * t)], axis=-1)


TERRAINS = {"parabola": parabola(), "sine": SINE}


@pytest.fixture(scope="module")
def convergence():
    integrators = {s: make_integrator(s, OpenLoop()) for s in ("rk4", "imex")}
    refs = {}

    def final(scheme, terrain_name, n_sub):
        interval = CONV_T / CONV_INTERVALS
        s = integrators[scheme](P, TERRAINS[terrain_name], rover_jax.initial_state(P, 1.0),
                                _conv_commands(), interval, n_sub)
        return np.asarray(state_vector(s))

    def reference(terrain_name):
        if terrain_name not in refs:  # RK4 at dt = 6.25e-6, shared by both schemes
            refs[terrain_name] = final("rk4", terrain_name, 8000)
        return refs[terrain_name]

    def order(scheme, terrain_name, subs):
        ref = reference(terrain_name)
        dts = np.array([CONV_T / CONV_INTERVALS / n for n in subs])
        # Relative to each component's scale, so positions, angles and spin rates weigh alike.
        scale = np.maximum(np.abs(ref), 1.0)
        errs = np.array([np.max(np.abs(final(scheme, terrain_name, n) - ref) / scale)
                         for n in subs])
        # The order is asymptotic: fit the three finest steps (coarse steps can converge
        # faster than the order for a while, as the IMEX scheme does at 1e-3 on the sine).
        slope = np.polyfit(np.log(dts[1:]), np.log(errs[1:]), 1)[0]
        print(f"\n{scheme} on {terrain_name}: dt {dts} errors {errs} slope {slope:.2f}")
        return slope, errs

    order.final, order.reference = final, reference
    return order


# dt <= 2e-4 keeps the tyre's rate R^2 C_x/(J_w V) dt <= 0.6, well inside RK4's region.
RK4_SUBS = (250, 500, 1000, 2000)  # dt = 2e-4 .. 2.5e-5
IMEX_SUBS = (50, 100, 200, 400)  # dt = 1e-3 .. 1.25e-4


def test_rk4_is_fourth_order(convergence):
    slope, errs = convergence("rk4", "parabola", RK4_SUBS)
    assert slope >= 3.5
    assert errs[-1] < 1e-12


def test_imex_is_second_order(convergence):
    """Second order on curved ground. This caught a stale velocity-product term: kappa
    (quadratic in the rates, h'' W_x'^2 on curved ground) must be re-evaluated at the stage's
    solved rates (model.with_rates does), else the stage value is O(h) off and the scheme
    first order (slope 1.06 measured before the fix)."""
    slope, errs = convergence("imex", "parabola", IMEX_SUBS)
    assert slope >= 1.7 and slope <= 2.5


def test_convergence_order_holds_on_sampled_sine_terrain(convergence):
    """Orders hold on a sampled terrain. This caught a C^1 interpolant (Catmull-Rom): h'' and
    with it the wheels' accelerations jumped at every grid node and both schemes fell to order
    ~1 (1.1 and 1.3 measured); the quintic Hermite interpolant is C^2."""
    # dt from 4e-4 (tyre rate x dt = 1.2, inside RK4's region): at 2.5e-5 RK4 on the sine
    # reaches the float64 rounding floor of this 0.5 s run (2.5e-13), which flattens a fit.
    slope_rk4, _ = convergence("rk4", "sine", (125, 250, 500, 1000))
    slope_imex, _ = convergence("imex", "sine", IMEX_SUBS)
    assert slope_rk4 >= 3.5 and 1.7 <= slope_imex <= 2.5


def test_coupling_sweeps_converge_the_stage_below_the_step_error(convergence, monkeypatch):
    """The implicit stages' Gauss-Seidel sweeps (spin rates against chassis rates) are
    converged well enough that the 1 ms result is the scheme's own: against eight sweeps it
    moves by under half of what the step itself leaves against the reference. This caught
    the earlier start of stage 2 from a zero reaction: its three sweeps left 1.05e-5 of
    coupling error against 3.6e-6 of step error (2.9x); from the tractions' reaction at the
    step's start two sweeps leave 7.9e-7 (0.22x)."""
    n_sub = 50  # dt = 1 ms
    default = convergence.final("imex", "sine", n_sub)
    ref = convergence.reference("sine")
    monkeypatch.setattr(integrators, "_COUPLING_SWEEPS", 8)
    converged = np.asarray(state_vector(make_integrator("imex", OpenLoop())(
        P, SINE, rover_jax.initial_state(P, 1.0), _conv_commands(), CONV_T / CONV_INTERVALS,
        n_sub)))
    scale = np.maximum(np.abs(ref), 1.0)
    step_error = np.max(np.abs(converged - ref) / scale)
    coupling_error = np.max(np.abs(default - converged) / scale)
    print(f"\nstep error {step_error:.3g}, coupling error {coupling_error:.3g}")
    assert step_error > 1e-7  # the comparison means something: 1 ms leaves a visible error
    assert coupling_error < 0.5 * step_error


# --------------------------------------------------------------------------------------------
# The stiff case (docs/model.md section 8): local force loop K_F = 200 on both wheels

STIFF_INTERVAL = 1e-3
STIFF_T = 5.0
STIFF_LAW = ForceLoop(K_F=jnp.array([200.0, 200.0]))
STIFF_POLICY = arm_pd_policy(Kp=2000.0, Kd=300.0)


def _stiff_inputs():
    K = int(round(STIFF_T / STIFF_INTERVAL))
    return jnp.tile(jnp.array([300.0, 300.0, 0.0]), (K, 1))  # tau_arm set by the policy


def _stiff_outputs(state):
    """(X, omega_F, omega_R) at the end."""
    return np.array([float(state.q[0]), float(state.qd[4]), float(state.qd[5])])


@pytest.fixture(scope="module")
def stiff_reference():
    """IMEX at dt = 2.5e-5 and 5e-5 (40 and 20 steps per 1 ms control interval), computed
    once; the policy still acts once per millisecond, so it is the same sampled system."""
    integrate = make_integrator("imex", STIFF_LAW, STIFF_POLICY)
    state0 = rover_jax.initial_state(P, 0.0)
    out = {n: integrate(P, FLAT, state0, _stiff_inputs(), STIFF_INTERVAL, n) for n in (1, 20, 40)}
    return {n: (_stiff_outputs(s), s) for n, s in out.items()}


def _stiff_rollout(scheme):
    fn = jax.jit(lambda u: rover_jax.rollout(
        P, FLAT, rover_jax.initial_state(P, 0.0), rover_jax.uniform_inputs(u, STIFF_INTERVAL),
        law=STIFF_LAW, policy=STIFF_POLICY, scheme=scheme, record=None, ref=REF)[0])
    return fn(_stiff_inputs())


def test_stiff_reference_is_converged(stiff_reference):
    ref, half = stiff_reference[40][0], stiff_reference[20][0]
    rel = np.abs(half - ref) / np.abs(ref)
    print(f"\nstiff reference (X, w_F, w_R) = {ref}; dt 5e-5 vs 2.5e-5 rel. diff {rel}")
    assert np.all(rel < 1e-5)  # 100x tighter than the 0.1 % the 1 ms step is held to
    assert ref[0] > 5.0  # it drives: about 0.9 m/s^2 for 5 s


def test_imex_at_control_period_matches_reference(stiff_reference):
    ref = stiff_reference[40][0]
    state = _stiff_rollout("imex")
    out = _stiff_outputs(state)
    rel = np.abs(out - ref) / np.abs(ref)
    print(f"\nimex dt=1e-3 (X, w_F, w_R) = {out}; rel. error {rel}")
    # rollout and the test's own loop are the same scheme, policy and hold:
    np.testing.assert_allclose(np.asarray(state_vector(state)),
                               np.asarray(state_vector(stiff_reference[1][1])),
                               rtol=1e-12, atol=1e-12)
    assert np.all(rel < 1e-3)


def test_rk4_at_control_period_is_not_accurate(stiff_reference):
    ref = stiff_reference[40][0]
    out = _stiff_outputs(_stiff_rollout("rk4"))
    rel = np.abs(out - ref) / np.abs(ref)
    print(f"\nrk4 dt=1e-3 (X, w_F, w_R) = {out}; rel. error {rel}")
    assert (not np.all(np.isfinite(out))) or np.max(rel) > 1e-2


# --------------------------------------------------------------------------------------------
# First same as last: a rollout carries each step's last-stage evaluation into the next step


def _without_first_same_as_last():
    return dataclasses.replace(rover_jax.PLANAR, first_same_as_last=lambda scheme: None)


def test_step_hands_on_the_start_of_the_state_it_returns():
    """`imex_step_from` returns the new state's `StepStart` (kinematics at the final chassis
    rates, mass matrix and its factor), equal to one evaluated from scratch at that state."""
    state = rover_jax.initial_state(P, 1.0)
    law, command = OpenLoop(), jnp.array([40.0, 10.0, REF.tau_hold])
    start = integrators.imex_start(P, REF, SINE, state)
    for _ in range(3):  # off the initial equilibrium, with a moving chassis and springs
        state, start = integrators.imex_step_from(P, REF, SINE, law, command, state, start,
                                                  1e-3)
    fresh = integrators.imex_start(P, REF, SINE, state)
    carried, expected = jax.tree_util.tree_leaves(start), jax.tree_util.tree_leaves(fresh)
    assert jax.tree_util.tree_structure(start) == jax.tree_util.tree_structure(fresh)
    assert len(carried) > 10
    for a, b in zip(carried, expected):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(b))))
    assert float(jnp.max(jnp.abs(fresh.kin.vel))) > 0.5  # rates that matter


def test_rollout_with_carried_start_equals_the_plain_steps():
    """The rollout's carried evaluations (steps, controller, records) give the trajectory,
    records and controller statistics of a rollout that evaluates everything afresh."""
    inputs = rover_jax.uniform_inputs(
        jnp.tile(jnp.array([30.0, 20.0, float(REF.tau_hold)]), (200, 1)), 1e-3)
    state0 = rover_jax.initial_state(P, 0.5)
    runs = [rover_jax.rollout(P, SINE, state0, inputs, ref=REF, rover=rover)
            for rover in (None, _without_first_same_as_last())]
    kin0 = C.controller_model(P, REF, FLAT, *jax.tree_util.tree_leaves(state0))[0]
    x0 = C.task(kin0, state0.q, state0.qd)[0]
    traj = T.combine(T.constant(x0), T.polynomial_move(jnp.zeros(3), jnp.array([1.0, 0.0, 0.05]),
                                                       0.0, 1.0))
    closed = [C.closed_loop_rollout(P, C.paper_gains(), FLAT, traj, 0.2, ref=REF, rover=rover)
              for rover in (None, _without_first_same_as_last())]
    for a, b in ((runs[0], runs[1]), (closed[0], closed[1])):
        la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
        assert len(la) == len(lb) > 10
        for x, y in zip(la, lb):
            scale = 1.0 + float(jnp.max(jnp.abs(y)))
            np.testing.assert_allclose(x, y, rtol=1e-10, atol=1e-10 * scale)
    assert float(closed[0].final_state.q[0]) > 0.02  # the controller moved the rover


def test_rollout_evaluates_the_kinematics_twice_a_step(monkeypatch):
    """Traced kinematics: once for the initial state and once in the stage scan (which the
    two implicit stages share), with the first stage, the controller and the records reusing
    the carried one. Without the carry a closed-loop rollout with records traces four a
    step (controller, stage 1, stages 2-3, records)."""
    calls = []
    inner = model.chassis_kinematics

    def counted(*args):
        calls.append(1)
        return inner(*args)

    monkeypatch.setattr(model, "chassis_kinematics", counted)
    traj = T.constant(jnp.zeros(3))

    def traced(rover_planar):
        calls.clear()
        jax.make_jaxpr(lambda p: C.closed_loop_rollout(p, C.paper_gains(), FLAT, traj, 0.01,
                                                        ref=REF, rover=rover_planar).records)(P)
        return len(calls)

    planar, plain_planar = rover_jax.PLANAR, _without_first_same_as_last()
    assert traced(plain_planar) == 4
    assert traced(planar) == 2
