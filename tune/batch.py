"""Batched closed-loop evaluation: one jitted, vmapped rollout over (gains, params, terrain),
sharded over the local devices (or, in a run of several processes, over all of theirs).

Every leaf of the three pytrees carries the batch axis, so the same compiled function serves
tuning's validation (one gain set broadcast), a sweep (many gain sets, one parameter set) and
Monte Carlo (one gain set, many parameter sets). Sharding follows the jax.sharding recipe:
a 1-D Mesh over all local devices named "batch", the inputs `device_put` with
NamedSharding(mesh, P("batch")), and the vmapped rollout runs under `jax.shard_map`, each
device on its own slice (plain jit partitioning would make the Newton loops' convergence
test global, one cross-device meeting per iteration); the batch is padded to a multiple of
the device count (padding repeats the first sample and is cut off). Over several processes
(rover_jax.distributed) every process builds the same host batch, places its own devices'
slices, and gets the whole result back.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

# The one compilation cache, under the name the notebooks and tests call it by here.
from rover_jax import distributed
from rover_jax.devices import (
    enable_compilation_cache,  # noqa: F401
    per_device,
)
from rover_jax.planar import controller as C

from .objective import ObjectiveConfig, default_objective, rollout_metrics
from .scenarios import Scenario

DTYPE = jnp.float32


def cast(tree, dtype=None):
    """Leaves as `dtype` (default: the module's DTYPE, read at call time so a float64 study
    can set tune.batch.DTYPE = jnp.float64 with x64 enabled)."""
    dtype = dtype or DTYPE
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), tree)


def broadcast(tree, n: int):
    """Repeat an unbatched pytree n times along a new leading axis."""
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), tree)


def batch_size(tree) -> int:
    return int(jax.tree_util.tree_leaves(tree)[0].shape[0])


def take(tree, idx):
    return jax.tree_util.tree_map(lambda a: a[idx], tree)


def one_rollout(scenario: Scenario, cfg: ObjectiveConfig | None, gains: C.Gains, params,
                terrain, keep_x: bool = False) -> dict:
    """Metrics of one closed-loop rollout of the scenario's rover (and its task records x,
    x_d if keep_x); cfg None: the rover's default objective. The desired motion starts at
    the rover's own rest task, so a parameter sample starts without error."""
    tuning = scenario.rover.tuning
    res, T_max = tuning.closed_loop(scenario, gains, params, terrain)
    out = rollout_metrics(res, T_max, scenario.duration, cfg or default_objective(scenario.rover),
                          tuning.term_task)
    if keep_x:
        out["x"], out["x_d"] = res.records["x"], res.records["x_d"]
    return out


@functools.lru_cache(maxsize=None)
def _batched(scenario: Scenario, cfg: ObjectiveConfig, keep_x: bool, devices: tuple | None):
    """jit(vmap) of one rollout over (gains, params, terrain); with devices, each of them runs
    its slice of the batch (`rover_jax.devices.per_device`)."""
    one = jax.vmap(functools.partial(one_rollout, scenario, cfg, keep_x=keep_x))
    return jax.jit(per_device(one, (True, True, True), list(devices)) if devices else one)


def _pad(tree, n_to: int):
    n = batch_size(tree)
    if n == n_to:
        return tree
    idx = np.concatenate([np.arange(n), np.zeros(n_to - n, int)])
    return take(tree, idx)


def evaluate(scenario: Scenario, gains, params, terrain, *, cfg: ObjectiveConfig | None = None,
             keep_x: bool = True, sharded: bool | None = None,
             across_processes: bool = False) -> dict:
    """Per-rollout metrics (NumPy, leading batch axis) of a batch. gains and params may be
    unbatched (broadcast to the terrain batch). sharded: split over the devices (default:
    when there is more than one). across_processes: the devices of every process of the
    run, each process passing the same batch and getting the whole result (default: this
    process's own). keep_x: return the task records x, x_d too (on by default, so tune,
    sweep and montecarlo share one compiled function)."""
    n = batch_size(terrain)
    leaves = lambda t: jax.tree_util.tree_leaves(t)[0]
    if jnp.ndim(gains.M_des) == 2 and jnp.ndim(gains.K_F) == 1:
        gains = broadcast(gains, n)
    if jnp.ndim(leaves(params)) == 0:
        params = broadcast(params, n)
    args = (cast(gains), cast(params), cast(terrain))
    mesh = distributed.global_mesh(across_processes)
    devices = tuple(mesh.devices.flat)
    sharded = len(devices) > 1 if sharded is None else sharded
    if sharded:
        padded = -(-n // len(devices)) * len(devices)
        args = distributed.to_global(tuple(_pad(a, padded) for a in args), mesh)
    out = _batched(scenario, cfg, keep_x, devices if sharded else None)(*args)
    return {k: v[:n] for k, v in distributed.to_host(out).items()}
