"""Gradient-based gain tuning over a training terrain batch (optax, adam in log space).

Each step differentiates every training rollout separately (`_grad_fn`), drops
the gradients of failed rollouts and of any that came out non-finite, and combines the rest
with the weights of the training risk: "mean" (equal weights) or "cvar" (the worst
(1 - level) fraction). Per-rollout gradients are what keeps one diverging terrain from
turning the whole step into NaN: in a grad of the batch mean, its NaN would reach every
other sample's contribution through the shared gains. The iterate with the lowest training
risk (failure penalties included) is returned, so a step that makes rollouts fail is never
the answer even though a failed rollout's penalty has no gradient to push back with.

The training batch is split over the devices, each running its own rollouts
(`rover_jax.devices.per_device`), and in a run of several processes over all of theirs
(rover_jax.distributed): every process passes the same batch, the weighted sum of the
per-rollout gradients is one reduction over all devices, and every process takes the same
step, so all of them hold the same gains throughout.
"""

from __future__ import annotations

import functools
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rover_jax import distributed
from rover_jax.closed_loop import Gains
from rover_jax.devices import per_device
from rover_jax.errors import UsageError
from rover_jax.planar.params import Params

from . import transforms
from .batch import batch_size, broadcast, cast, evaluate, one_rollout
from .objective import ObjectiveConfig, cvar
from .scenarios import Scenario


class TuneResult(NamedTuple):
    gains: Gains  # the best iterate
    history: dict  # per step: risk, mean objective, failures, gradient norm, wall time
    best_step: int
    before: dict  # per-rollout validation metrics with the initial gains
    after: dict  # ... with the tuned gains


@functools.lru_cache(maxsize=None)
def _grad_fn(scenario: Scenario, cfg: ObjectiveConfig, mode: str, devices: tuple,
             params_batched: bool = False):
    """grad_fn(theta, params, terrains) -> ((J (n,), failed (n,), finite (n,)), per-rollout
    gradients), the rollouts split over `devices`; params one set, or one per terrain
    (`params_batched`).

    Each rollout gets its own copy of theta, and the gradient of the sum of the objectives
    with respect to the copies is every rollout's own gradient (the rollouts share nothing):
    reverse mode through the batched rollout rather than a vmap of the per-rollout reverse
    pass, the same numbers and faster per step (docs/tune.md). A non-finite rollout still
    spoils only its own row, which `finite` flags."""

    def loss(theta, params, terrain):
        m = one_rollout(scenario, cfg, transforms.to_gains(theta, mode), params, terrain)
        return m["objective"], m["failed"]

    def total(thetas, params, terrains):
        J, failed = jax.vmap(loss, in_axes=(0, 0 if params_batched else None, 0))(
            thetas, params, terrains)
        return jnp.sum(J), (J, failed)

    total_and_grad = jax.value_and_grad(total, has_aux=True)

    def per_rollout(thetas, params, terrains):
        (_, (J, failed)), g = total_and_grad(thetas, params, terrains)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(l.reshape(l.shape[0], -1)), axis=1)
                                    for l in jax.tree_util.tree_leaves(g)]), axis=0)
        return (J, failed, finite), g

    split = per_device(per_rollout, (True, params_batched, True), list(devices))

    def grad_fn(theta, params, terrains):
        return split(broadcast(theta, batch_size(terrains)), params, terrains)

    return jax.jit(grad_fn)


@jax.jit
def _combine(w, usable, g):
    """sum_i w_i g_i over the rollouts whose gradient is usable (one reduction over all the
    devices that hold them)."""
    return jax.tree_util.tree_map(
        lambda l: jnp.tensordot(w, jnp.where(usable.reshape((-1,) + (1,) * (l.ndim - 1)), l,
                                             0.0), 1), g)


def risk_weights(J, usable, risk: str = "mean", level: float = 0.9):
    """Weights (n,) over the training rollouts for combining their gradients."""
    J = np.asarray(J, np.float64)
    n = J.size
    if risk == "mean":
        w = usable.astype(float)
    elif risk == "cvar":
        k = max(1, int(np.ceil((1.0 - level) * n)))
        w = np.zeros(n)
        w[np.argsort(J)[n - k:]] = 1.0
        w *= usable
    else:
        raise ValueError(f"unknown risk '{risk}' (known: mean, cvar)")
    return w / max(w.sum(), 1.0)


def risk_value(J, risk: str = "mean", level: float = 0.9) -> float:
    return float(np.mean(J)) if risk == "mean" else float(cvar(jnp.asarray(J), level))


def tune_gains(scenario: Scenario, params: Params, gains0: Gains, train_terrain, val_terrain, *,
               steps: int = 10, learning_rate: float = 0.1, mode: str = "diagonal",
               risk: str = "mean", level: float = 0.9, cfg: ObjectiveConfig | None = None,
               progress: Callable[[str], None] | None = None, val_params=None) -> TuneResult:
    """Tune from gains0 on the training batch for `steps` adam steps; score both gain sets
    on the validation batch. params: one parameter set, or one per training terrain (samples
    of the rover's uncertainty, tune.posterior); val_params: those of the validation
    terrains (default: params)."""
    params, gains0 = cast(params), cast(gains0)
    theta = transforms.init(gains0, mode)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(learning_rate))
    opt_state = opt.init(theta)
    mesh = distributed.global_mesh()
    devices = tuple(mesh.devices.flat)
    n_train = batch_size(train_terrain)
    if distributed.active() and n_train % len(devices):
        raise UsageError(f"--train {n_train}: over several processes the training terrains "
                         f"must be a multiple of the run's {len(devices)} devices")
    params_batched = jnp.ndim(jax.tree_util.tree_leaves(params)[0]) > 0
    train, train_params = train_terrain, params
    if distributed.active():  # batched arguments as arrays over the run's devices
        train = distributed.to_global(train_terrain, mesh)
        if params_batched:
            train_params = distributed.to_global(params, mesh)
    grad_fn = _grad_fn(scenario, cfg, mode, devices, bool(params_batched))
    history = {k: [] for k in ("step", "risk", "mean", "failures", "dropped", "grad_norm", "wall_s")}
    best = (np.inf, theta, 0)
    t_start = time.perf_counter()
    for step in range(steps + 1):  # the last pass only scores the final iterate
        with distributed.collective(f"tuning step {step}"):
            (J, failed, finite), g = grad_fn(theta, train_params, train)
            J, failed, finite = distributed.to_host((J, failed, finite))
        usable = finite & ~failed
        r = risk_value(J, risk, level)
        if r < best[0]:
            best = (r, theta, step)
        w = jnp.asarray(risk_weights(J, usable, risk, level), jnp.float32)
        with distributed.collective(f"tuning step {step}"):
            g = jax.tree_util.tree_map(jnp.asarray, distributed.to_host(_combine(w, usable, g)))
        gnorm = float(optax.tree.norm(g))
        for k, v in (("step", step), ("risk", r), ("mean", float(J.mean())),
                     ("failures", int(failed.sum())), ("dropped", int((~usable).sum())),
                     ("grad_norm", gnorm), ("wall_s", time.perf_counter() - t_start)):
            history[k].append(v)
        if progress:
            progress(f"step {step:3d}/{steps}  train {risk} {r:.4g}  failures {int(failed.sum())}"
                     f"  |grad| {gnorm:.3g}  {time.perf_counter() - t_start:.1f} s")
        if step == steps:
            break
        updates, opt_state = opt.update(g, opt_state, theta)
        theta = optax.apply_updates(theta, updates)
    gains = transforms.to_gains(best[1], mode)
    val_params = params if val_params is None else cast(val_params)
    before = evaluate(scenario, gains0, val_params, val_terrain, cfg=cfg, across_processes=True)
    after = evaluate(scenario, gains, val_params, val_terrain, cfg=cfg, across_processes=True)
    return TuneResult(gains, history, best[2], before, after)
