"""The closed-loop workload `rover-jax bench` times (rover_jax/cli/bench.py): a batch of rovers, each
with its own desired move, under the two-layer controller with the paper's gains."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rover_jax.devices import per_device, shard_if_divisible
from rover_jax.planar import initial_state
from rover_jax.planar.controller import (
    DEFAULT_T_MAX,
    ControllerConfig,
    closed_loop_rollout,
    controller_model,
    paper_gains,
    task,
    tracking_loss,
)
from rover_jax.planar.params import paper_params
from rover_jax.planar.statics import static_equilibrium
from rover_jax.terrain import flat as flat_terrain
from rover_jax.trajectories import combine, constant, polynomial_move


def closed_loop_workload(batch: int, steps: int, dtype=jnp.float32, grad: bool = False):
    """A jitted closed-loop workload: `batch` rovers on flat ground, each with its own
    desired X move (1 to 3 m over 2 s) and z_ee rise, paper gains, dt = 1 ms, `steps`
    control periods, no records. Returns (fn, args); fn(*args) returns the batch-mean
    tracking loss, or with grad=True (loss, d loss / d gains) by reverse mode.
    Throughput = batch * steps / time of fn(*args)."""
    params = paper_params(dtype=dtype)
    flat = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), flat_terrain())
    ref = static_equilibrium(params)
    s0 = initial_state(params, 0.0, dtype)
    kin = controller_model(params, ref, flat, s0.q, s0.qd)[0]
    x0 = task(kin, s0.q, s0.qd)[0]
    dist = jnp.linspace(1.0, 3.0, batch, dtype=dtype)

    def one_traj(d):
        zero = jnp.zeros((), dtype)
        return combine(constant(x0, dtype),
                       polynomial_move(jnp.zeros(3, dtype), jnp.stack([d, zero, 0.05 * d]),
                                       jnp.asarray(0.0, dtype), jnp.asarray(2.0, dtype), dtype))

    trajs = jax.vmap(one_traj)(dist)
    gains = paper_gains(dtype)
    config = ControllerConfig(T_max=jnp.asarray(DEFAULT_T_MAX, dtype),
                              friction_use=jnp.asarray(0.9, dtype),
                              split_damping=jnp.asarray(1.0, dtype))
    duration = steps * 1e-3

    def losses(g, tr):
        one = lambda t: tracking_loss(closed_loop_rollout(params, g, flat, t, duration, 1e-3,
                                                          config=config, record=False, ref=ref))
        return jax.vmap(one)(tr)

    # Each device runs its slice of the rovers (see rover_jax.devices.per_device).
    losses = per_device(losses, (False, True))
    trajs = shard_if_divisible(trajs, batch)

    def loss(g, tr):
        return jnp.mean(losses(g, tr))

    fn = jax.jit(jax.value_and_grad(loss)) if grad else jax.jit(loss)
    return fn, (gains, trajs)
