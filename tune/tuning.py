"""Gradient-based gain tuning over a training terrain batch (optax, adam in log space).

Each step differentiates every training rollout separately (`_grad_fn`), drops
the gradients of failed rollouts and of any that came out non-finite, and combines the rest
with the weights of the training risk: "mean" (equal weights) or "cvar" (the worst
(1 - level) fraction). Per-rollout gradients are what keeps one diverging terrain from
turning the whole step into NaN: in a grad of the batch mean, its NaN would reach every
other sample's contribution through the shared gains. The iterate with the lowest training
risk (failure penalties included) is returned, so a step that makes rollouts fail is never
the answer even though a failed rollout's penalty has no gradient to push back with.
"""

from __future__ import annotations

import functools
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rover_jax.closed_loop import Gains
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
def _grad_fn(scenario: Scenario, cfg: ObjectiveConfig, mode: str):
    """grad_fn(theta, params, terrains) -> ((J (n,), failed (n,)), per-rollout gradients).

    Each rollout gets its own copy of theta, and the gradient of the sum of the objectives
    with respect to the copies is every rollout's own gradient (the rollouts share nothing):
    reverse mode through the batched rollout rather than a vmap of the per-rollout reverse
    pass, the same numbers (bit for bit, training batch 8) and each step 1.2-1.4x faster
    (1.26-1.43 s against 1.67-1.98 s per step, three alternating pairs). A non-finite
    rollout still spoils only its own row."""

    def loss(theta, params, terrain):
        m = one_rollout(scenario, cfg, transforms.to_gains(theta, mode), params, terrain)
        return m["objective"], m["failed"]

    def total(thetas, params, terrains):
        J, failed = jax.vmap(loss, in_axes=(0, None, 0))(thetas, params, terrains)
        return jnp.sum(J), (J, failed)

    total_and_grad = jax.value_and_grad(total, has_aux=True)

    def grad_fn(theta, params, terrains):
        thetas = broadcast(theta, batch_size(terrains))
        (_, (J, failed)), g = total_and_grad(thetas, params, terrains)
        return (J, failed), g

    return jax.jit(grad_fn)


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
               progress: Callable[[str], None] | None = None) -> TuneResult:
    """Tune from gains0 on the training batch for `steps` adam steps; score both gain sets
    on the validation batch."""
    params, gains0 = cast(params), cast(gains0)
    theta = transforms.init(gains0, mode)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(learning_rate))
    opt_state = opt.init(theta)
    grad_fn = _grad_fn(scenario, cfg, mode)
    history = {k: [] for k in ("step", "risk", "mean", "failures", "dropped", "grad_norm", "wall_s")}
    best = (np.inf, theta, 0)
    t_start = time.perf_counter()
    for step in range(steps + 1):  # the last pass only scores the final iterate
        (J, failed), g = grad_fn(theta, params, train_terrain)
        J, failed = np.asarray(J), np.asarray(failed)
        finite = np.asarray(jnp.all(jnp.stack([jnp.all(jnp.isfinite(l.reshape(l.shape[0], -1)), axis=1)
                                               for l in jax.tree_util.tree_leaves(g)]), axis=0))
        usable = finite & ~failed
        r = risk_value(J, risk, level)
        if r < best[0]:
            best = (r, theta, step)
        w = jnp.asarray(risk_weights(J, usable, risk, level), jnp.float32)
        g = jax.tree_util.tree_map(
            lambda l: jnp.tensordot(w, jnp.where(usable.reshape((-1,) + (1,) * (l.ndim - 1)), l, 0.0), 1), g)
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
    before = evaluate(scenario, gains0, params, val_terrain, cfg=cfg)
    after = evaluate(scenario, gains, params, val_terrain, cfg=cfg)
    return TuneResult(gains, history, best[2], before, after)
