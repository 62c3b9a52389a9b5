"""Rollouts: `lax.scan` over control intervals, each integrated in fixed sub-steps.

One mechanism serves simulate, identify, tune and Monte Carlo. A rollout walks K control
intervals; interval k starts at t[k], lasts dt[k] (uniform or not, so a log's own sample
times are hit exactly) and holds one command over `substeps` integrator steps (zero-order
hold). The command is either the interval's input row (open loop) or the output of a
`policy` (a controller) evaluated once per interval from the state at its start. Inside the
steps an actuator law turns the held command into torques at every stage (see
each rover's `actuators.py`). Records (the log's measured channels by default) are taken at the end of
every `record_every`-th interval.

Reverse mode re-computes each interval from its starting state (`jax.checkpoint`), so the
memory of a gradient is one state per interval rather than every stage of every step, plus
the iterates the interval's loops converged to, which the recomputation reuses rather than
re-running the loops (`_SAVE_SOLVED`).

The same rollout serves every rover: a `rover_jax.rovers.RoverModel` names the step of each
scheme, the reference its steps need (the planar static equilibrium), its measured channels
and its default actuator law (`rover_jax.planar.PLANAR`, `rover_jax.four_wheel.FOUR_WHEEL`).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from . import rovers
from .newton import SOLVED
from .rovers import RoverModel
from .terrain import Terrain, prepare

# Reverse mode re-runs an interval from its starting state but keeps the iterates its loops
# converged to (the spin rates' Newton solves, the contact abscissae: 14 numbers an interval
# on the planar rover, 16 with the controller's kinematics), so the recomputation skips the
# loops, at some memory (docs/design/performance.md).
_SAVE_SOLVED = jax.checkpoint_policies.save_only_these_names(SOLVED)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Inputs:
    """Per control interval: start time t (K,) [s], length dt (K,) [s], held input u (K, n)."""

    t: jax.Array
    dt: jax.Array
    u: jax.Array


def uniform_inputs(u, dt: float, t0: float = 0.0) -> Inputs:
    """Inputs for K equal intervals of length dt from a (K, n) input array."""
    u = jnp.asarray(u)
    K = u.shape[0]
    dt_arr = jnp.full((K,), dt, dtype=u.dtype)
    return Inputs(t=t0 + jnp.arange(K, dtype=u.dtype) * dt, dt=dt_arr, u=u)


def rollout(params, terrain: Terrain, state0, inputs: Inputs, *,
            law=None, policy: Callable | None = None, policy_state=None, substeps: int = 1,
            scheme: str = "imex", record: Callable | str | None = "measurements",
            record_every: int = 1, checkpoint: bool = True, reuse_solved: bool = True,
            classic: bool = False, ref=None, rover: RoverModel | None = None):
    """Integrate K control intervals. Returns (final_state, final_policy_state, records).

    rover: the model (`rover_jax.rovers.RoverModel`; by default the registered one whose
    parameters `params` are); record "measurements" (the default) records its measured
    channels, None nothing.

    checkpoint: reverse mode re-computes each interval from its starting state; reuse_solved
    (with it): that re-computation reuses the iterates the loops converged to instead of
    re-running the loops. A reverse-mode derivative of forward-mode tangents (of a Jacobian:
    experiment design) needs reuse_solved=False: with the iterates reused it came out wrong,
    by 20-70% from rest (docs/design/performance.md).

    policy(params, ref, terrain, state, t, u, policy_state) -> (command, policy_state) is
    called once per interval; without one the command is the interval's input row u[k].
    records is a pytree with leading axis K // record_every (None if record is None).
    """
    rover = rovers.for_params(params) if rover is None else rover
    # Every step reads the terrain at each wheel several times: build its coefficient table
    # once for the whole rollout.
    terrain = prepare(terrain)
    law = rover.default_law() if law is None else law
    step = rover.step(scheme)
    ref = rover.reference(params) if ref is None else ref
    if isinstance(record, str) and record == "measurements":
        record = rover.measurements
    K = inputs.t.shape[0]
    if K % record_every:
        raise ValueError(f"number of intervals {K} is not a multiple of record_every={record_every}")

    step_from, start0 = _first_same_as_last(rover, scheme, step, params, ref, terrain, state0)
    policy_start = _uses_start(policy) and start0 is not None
    record_start = _uses_start(record) and start0 is not None

    def interval(carry, xs):
        state, start, pstate = carry
        t, dt, u = xs
        if policy is None:
            command = u
        elif policy_start:
            command, pstate = policy(params, ref, terrain, state, t, u, pstate, start=start)
        else:
            command, pstate = policy(params, ref, terrain, state, t, u, pstate)
        h = dt / substeps

        def sub(c, _):
            return step_from(params, ref, terrain, law, command, *c, h, classic), None

        if substeps == 1:
            # No scan of length one: inside the checkpointed interval it is one more loop
            # for linearisation, partial evaluation and transposition to walk, and one more
            # residual stack (docs/design/performance.md).
            state, start = sub((state, start), None)[0]
        else:
            (state, start), _ = jax.lax.scan(sub, (state, start), None, length=substeps)
        return (state, start, pstate), command

    if checkpoint:
        interval = jax.checkpoint(interval, policy=_SAVE_SOLVED if reuse_solved else None)

    def group(carry, xs):
        if record_every == 1:  # no scan of length one (see `interval`)
            carry, last = interval(carry, xs)
        else:
            carry, commands = jax.lax.scan(interval, carry, xs)
            last = jax.tree_util.tree_map(lambda c: c[-1], commands)
        if record is None:
            return carry, None
        if record_start:
            return carry, record(params, ref, terrain, law, last, carry[0], start=carry[1])
        return carry, record(params, ref, terrain, law, last, carry[0])

    xs = (inputs.t, inputs.dt, inputs.u)
    if record_every > 1:
        xs = jax.tree_util.tree_map(
            lambda a: a.reshape((K // record_every, record_every) + a.shape[1:]), xs)
    carry0 = _as_dependent_as_the_loop((state0, start0, policy_state),
                                       (params, ref, terrain, law, xs, state0, start0,
                                        policy_state))
    (state, _, pstate), records = jax.lax.scan(group, carry0, xs)
    return state, pstate, records


def _as_dependent_as_the_loop(carry, sources):
    """carry, with every floating leaf made to depend (formally) on every floating leaf of
    `sources`, by a select whose predicate is a constant false: the values are carry's, and
    XLA removes the selects.

    A loop's carry that starts unbatched (one initial state for a batch of trajectories) or
    without a tangent (a state that does not depend on the gains being differentiated) comes
    out of one interval batched and with a tangent. vmap and jvp then transform the loop body
    again, once for each carry component that changed, until the carry's inputs and outputs
    agree: the closed-loop gradient of the bench traced its interval five times under vmap
    and five under jvp. Started as dependent as the body will make it, the carry is
    transformed once (the tuner's per-rollout gradient traced in 5.5 s against 8.7 s).
    Values and derivatives are unchanged: the selects pass the carry's value and tangent
    through. What it can cost: a carry leaf that the loop would have left unbatched, or
    without a tangent, is batched or carries a zero tangent (a jvp in C_y alone, which the
    planar model ignores, now rolls out zeros instead of skipping them)."""
    floating = lambda a: jnp.issubdtype(jnp.result_type(a), jnp.inexact)
    leaves = [a for a in jax.tree_util.tree_leaves(sources) if floating(a) and jnp.size(a)]
    if not leaves:
        return carry
    tie = sum(jnp.ravel(a)[0].real.astype(jnp.float64 if jax.config.jax_enable_x64
                                           else jnp.float32) for a in leaves)

    def tied(c):
        if not floating(c):
            return c
        never = jnp.zeros(jnp.shape(c), bool)
        return jax.lax.select(never, jnp.broadcast_to(tie.astype(c.dtype), jnp.shape(c)), c)

    return jax.tree_util.tree_map(tied, carry)


def _uses_start(fn) -> bool:
    """Whether a policy or record function takes the step's start evaluation as `start=`
    (it says so with a true `uses_start` attribute)."""
    return bool(getattr(fn, "uses_start", False))


def _first_same_as_last(rover: RoverModel, scheme: str, step, params, ref, terrain, state0):
    """(step_from, start0): the rover's step in its first-same-as-last form and the start
    evaluation of the initial state, or for a scheme without that form the plain step wrapped
    to carry nothing (None).

    Carrying the last stage's evaluation into the next step saves one kinematics and one
    mass-matrix factorisation a step, and, handed to the policy and the records, theirs too.
    Reverse mode then keeps it with each interval's starting state (137 numbers on the planar
    rover instead of 12)."""
    fsal = rover.first_same_as_last(scheme)
    if fsal is None:
        def step_from(params_, ref_, terrain_, law, command, state, start, h, classic):
            return step(params_, ref_, terrain_, law, command, state, h, classic), start

        return step_from, None
    start_fn, step_from = fsal
    return step_from, start_fn(params, ref, terrain, state0)
