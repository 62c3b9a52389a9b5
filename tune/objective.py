"""The per-rollout objective and its batch aggregates.

One rollout scores

    J = sum_i w_i (e_rms,i / s_i)^2                       normalised tracking (X, theta, z_ee)
      + w_effort * mean_t[(T_F/T_max,F)^2 + (T_R/T_max,R)^2 + (tau_arm/tau_scale)^2]
      + w_saturation * (saturated control periods / periods, friction and torque, both wheels)
      + w_liftoff * relu(1 - min_t F_z / F_lift)^2         wheel unloading towards lift-off

with e_rms,i^2 = (integral of e_i^2 dt) / duration from the controller's own accumulator
(exact, every period) and the effort and minimum normal load from the records (every
record_every-th period). A rollout fails when anything it produced is non-finite or a task
error exceeded `diverged_error`; its J is then `failure_penalty`, a large finite number,
so a mean over a batch stays finite and ranks a diverging gain set as bad.

The saturation term is a count: it has no gradient, it only scores. A failed rollout's
gradient is dropped (see tuning.py): differentiating a NaN trajectory gives NaN however
the value is masked, because the zero cotangent still meets infinite Jacobians in the scan.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

TERMS = ("e_X", "e_theta", "e_z", "effort", "saturation", "liftoff")


class ObjectiveConfig(NamedTuple):
    """scales (3,) of the task errors [m, rad, m]; weights (3,) of their squares; the other
    weights; F_lift [N] the load below which a wheel counts as unloading (lifted: < 1% of it);
    diverged_error (3,) [m, rad, m]; failure_penalty: J of a failed rollout."""

    scales: tuple = (1e-4, 1e-2, 1e-4)
    weights: tuple = (1.0, 0.1, 1.0)
    w_effort: float = 1.0
    tau_scale: float = 200.0
    w_saturation: float = 10.0
    w_liftoff: float = 10.0
    F_lift: float = 200.0
    diverged_error: tuple = (0.5, 0.5, 0.5)
    failure_penalty: float = 1e4


def default_objective(rover) -> ObjectiveConfig:
    """A rover model's own objective: its error scales and weights (`rovers.Tuning`)."""
    return ObjectiveConfig(scales=tuple(rover.tuning.objective_scales),
                           weights=tuple(rover.tuning.objective_weights))


def rollout_metrics(result, T_max, duration: float, cfg: ObjectiveConfig = ObjectiveConfig(),
                    task: tuple[str, str, str] = ("X", "theta", "z")):
    """Scalars of one ClosedLoopResult (records on): objective J, its terms (the error
    terms named e_<task coordinate>), e_rms (3,), max |e| (3,), min normal load, saturated
    periods, lifted (bool), failed (bool). Works for either rover's result (its `rovers.Tuning`);
    a rover without an arm records no tau_arm."""
    st, rec = result.stats, result.records
    dtype = st.sq_error.dtype
    scales = jnp.asarray(cfg.scales, dtype)
    ms = st.sq_error / duration
    e = rec["x_d"] - rec["x"]
    max_err = jnp.max(jnp.abs(e), axis=0)
    T = rec["torque"] / jnp.asarray(T_max, dtype)
    arm = (rec["tau_arm"] / cfg.tau_scale) ** 2 if "tau_arm" in rec else 0.0
    effort = jnp.mean(jnp.sum(T * T, axis=-1) + arm)
    sat = jnp.sum(st.friction_saturations) + jnp.sum(st.torque_saturations)
    min_load = jnp.min(rec["normal_load"])
    unload = jax.nn.relu(1.0 - min_load / cfg.F_lift)
    track = ms / (scales * scales)
    terms = {f"e_{task[0]}": track[0], f"e_{task[1]}": track[1], f"e_{task[2]}": track[2],
             "effort": effort, "saturation": sat / st.periods, "liftoff": unload * unload}
    J = (jnp.sum(jnp.asarray(cfg.weights, dtype) * track) + cfg.w_effort * effort
         + cfg.w_saturation * terms["saturation"] + cfg.w_liftoff * terms["liftoff"])
    finite = (jnp.isfinite(J) & jnp.all(jnp.isfinite(max_err))
              & jnp.all(jnp.isfinite(result.final_state.q)))
    diverged = jnp.any(max_err > jnp.asarray(cfg.diverged_error, dtype))
    failed = ~finite | diverged
    # where, not arithmetic with a mask: 0 * NaN is NaN.
    J = jnp.where(failed, jnp.asarray(cfg.failure_penalty, dtype), jnp.where(finite, J, 0.0))
    out = {"objective": J, "failed": failed, "lifted": min_load < 0.01 * cfg.F_lift,
           "saturated_periods": sat, "min_normal_load": min_load,
           "e_rms": jnp.sqrt(ms), "max_error": max_err}
    out.update({k: v for k, v in terms.items()})
    return out


# ------------------------------------------------------------------------------ aggregates


def cvar(x, level: float = 0.9):
    """Conditional value at risk: the mean of the worst (1 - level) fraction of x (at least
    one sample). jnp; differentiable (a sort, then a mean of the tail)."""
    x = jnp.sort(jnp.ravel(x))
    n = x.shape[0]
    k = max(1, int(np.ceil((1.0 - level) * n)))
    return jnp.mean(x[n - k:])


def aggregate(values, failed=None, level: float = 0.9) -> dict:
    """mean, p50, p95, CVaR_level (and failures, if given) of per-rollout values (NumPy).
    Non-finite values (a term of a failed rollout) are left out of the statistics."""
    v = np.asarray(values, np.float64).ravel()
    ok = np.isfinite(v)
    v = v[ok]
    out = {"n": int(ok.sum())}
    if v.size:
        s = np.sort(v)
        k = max(1, int(np.ceil((1.0 - level) * s.size)))
        out.update(mean=float(s.mean()), p50=float(np.quantile(s, 0.5)),
                   p95=float(np.quantile(s, 0.95)), cvar=float(s[-k:].mean()))
    else:
        out.update(mean=float("nan"), p50=float("nan"), p95=float("nan"), cvar=float("nan"))
    if failed is not None:
        out["failures"] = int(np.sum(np.asarray(failed)))
    return out


def summarize(metrics: dict, level: float = 0.9, terms: tuple[str, ...] = TERMS) -> dict:
    """Aggregates of the objective and of every term, plus failure and lift-off counts."""
    failed = np.asarray(metrics["failed"])
    out = {"objective": aggregate(metrics["objective"], failed, level)}
    for k in terms:
        vals = np.where(failed, np.nan, np.asarray(metrics[k]))
        out[k] = aggregate(vals, None, level)
    out["failures"] = int(failed.sum())
    out["lifted"] = int(np.sum(np.asarray(metrics["lifted"]) & ~failed))
    out["n"] = int(failed.size)
    return out
