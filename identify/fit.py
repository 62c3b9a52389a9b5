"""Fit parameters to logs: the orchestration behind `rover-jax identify`.

Written once for every rover: what differs between the planar and the four-wheel rover
(model, parameter names, segment state, initial-state guesses, continuity scales, input and
measured columns, default --fit) is the rover's description in identify/rovers.py.

1. Cut every log into multiple-shooting segments whose initial states are unknowns too,
   first guessed from the measurements (so a poor parameter guess cannot make a long
   rollout diverge: each segment lasts a couple of seconds).
2. Weight each channel by its noise level: given in the log metadata (`noise_std`), or
   estimated from the residuals (fit with a rough level, set the level to the residual RMS
   per channel, fit again from there).
3. Minimise with Levenberg-Marquardt on the autodiff Jacobian (default) or Adam + L-BFGS.
4. Hold out the last part of each log (`holdout`): after the fit, only the held-out
   segments' states are fitted with the parameters fixed, and their RMS is the
   validation error.
5. Gauss-Newton covariance, intervals and identifiability at the optimum.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import numpy as np

from rover_jax.logs import Log
from rover_jax.params import ParameterError

from . import rovers as rovers_mod
from .data import build_segments, check_logs, terrain_for_log
from .jacobian import gram, restrict, rmatvec, scale_rows
from .problem import Problem, StatesOnly
from .rovers import RoverID
from .solvers import column_floor, levenberg_marquardt, optax_then_lbfgs
from .uncertainty import Uncertainty, gauss_newton_uncertainty

DEFAULT_FIT = rovers_mod.PLANAR.default_fit  # the four-wheel rover's: rovers.FOUR_WHEEL
# Rough noise level, as a fraction of a channel's spread, for the first pass when the log
# does not say; the second pass replaces it by the residual RMS.
_ROUGH_NOISE_FRACTION = 0.02
# (continuity weight, iteration budget) of the continuation stages before the final one.
# Budgets of 4, 4 and 8 reached the same optimum (cost equal to 1e-8) as 6, 6 and 10 with 21-25
# Jacobian evaluations in all instead of 26-28, on the example log and two synthetic ones (the
# neighbouring budgets 3-5, 4-5 and 7-9 as well); shorter final stages or a last continuation
# stage below weight 1 took more in all.
_CONTINUATION = ((0.01, 4), (0.1, 4), (1.0, 8))
# The continuation stages use a Huber loss with this threshold [noise std]: a segment that
# a poor early parameter guess sends into the wrong basin of its own initial state (a wheel
# that breaks loose in the model but not in the log, or the reverse) then pulls on the
# parameters like a few outliers, not like hundreds of 10-sigma residuals.
_HUBER_K = 3.0
# After the robust stages, a training segment whose data RMS [noise std] is still above this
# is restarted from its measured first guess with the parameters held (a states-only fit);
# the restart is kept where it fits that segment better. Then the plain least-squares fit
# (whose Gauss-Newton covariance is the reported uncertainty) runs from there.
_RESTART_RMS = 2.0
_RESTART_ITERATIONS = 10
# --method lbfgs: L-BFGS iterations per Levenberg-Marquardt iteration of a stage's budget
# (an L-BFGS iteration learns one curvature pair; an LM iteration solves the Gauss-Newton
# model exactly).
_LBFGS_STEPS_PER_ITERATION = 5


@dataclasses.dataclass
class FitResult:
    names: tuple[str, ...]
    values: np.ndarray
    start: np.ndarray
    uncertainty: Uncertainty
    rms: dict  # per channel, training data [SI]
    validation_rms: dict  # per channel, held-out data (empty without a holdout)
    sigma: dict  # noise level used per channel
    noise_known: bool
    converged: bool
    iterations: int
    seconds: float
    history: list
    problem: Problem
    x: np.ndarray
    train_rows: np.ndarray
    validation_segments: np.ndarray
    method: str
    # (segment, data RMS before, after) [noise std] of every segment restarted from its guess
    restarted: list = dataclasses.field(default_factory=list)

    def as_json(self) -> dict:
        u = self.uncertainty
        out = {"parameters": {}, "rms": {k: float(v) for k, v in self.rms.items()},
               "converged": bool(self.converged), "iterations": int(self.iterations)}
        for i, n in enumerate(self.names):
            finite = bool(np.isfinite(u.std[i]))
            out["parameters"][n] = {
                "value": float(self.values[i]),
                "std": float(u.std[i]) if finite else None,
                "ci95": [float(u.ci95[i, 0]), float(u.ci95[i, 1])] if finite else [None, None],
                "identifiable": bool(u.identifiable[i]),
                "start": float(self.start[i]),
            }
        out["validation_rms"] = {k: float(v) for k, v in self.validation_rms.items()}
        out["noise_std"] = {k: float(v) for k, v in self.sigma.items()}
        out["noise_known"] = bool(self.noise_known)
        out["correlation"] = {"names": list(self.names),
                              "matrix": np.nan_to_num(u.correlation).round(6).tolist()}
        out["identifiability"] = {"singular_values": u.singular_values.tolist(),
                                  "statements": u.statements}
        out["method"] = self.method
        out["restarted_segments"] = [{"segment": s, "rms_before": a, "rms_after": b}
                                     for s, a, b in self.restarted]
        out["rover"] = self.problem.rover.name
        out["seconds"] = float(self.seconds)
        return out


def _check_names(names, rover: RoverID = rovers_mod.PLANAR):
    known = rover.params.PARAM_NAMES
    kind = "" if rover is rovers_mod.PLANAR else f"{rover.name} "
    for n in names:
        if n not in known:
            raise ParameterError(f"unknown {kind}parameter '{n}' in --fit "
                                 f"(known: {', '.join(known)})")
    if len(set(names)) != len(names):
        raise ParameterError("--fit lists a parameter twice")


def _noise_from_meta(logs, channels):
    """Per-channel noise std if every log states it for every channel, else None."""
    sig = {}
    for c in channels:
        vals = []
        for lg in logs:
            ns = lg.meta.get("noise_std") or {}
            if c in lg.columns:
                if c not in ns or not float(ns[c]) > 0:
                    return None
                vals.append(float(ns[c]))
        sig[c] = float(np.max(vals))
    return sig


def fit_logs(logs: list[Log], fit: tuple[str, ...] | None = None, preset: str = "paper",
             overrides: dict | None = None, init: dict | None = None, terrain: str = "flat",
             dt: float = 1e-3, segment_seconds: float = 0.5, method: str = "lm",
             max_iter: int = 40, holdout: float = 0.0, noise: dict | None = None,
             scheme: str = "imex", progress: Callable | None = None,
             chain_seconds: float = 4.0, rover: "str | RoverID | None" = None,
             channels: tuple[str, ...] | None = None) -> FitResult:
    """Fit `fit` parameters to `logs`; every other parameter stays at preset + overrides.

    rover: "planar", "four-wheel" (identify/rovers.py), or None: the rover the logs'
    metadata names (planar if none). fit None: the rover's default list. channels: the
    measured columns compared (default: every column of the logs the rover's model predicts).
    """
    t_start = time.perf_counter()
    if not jax.config.jax_enable_x64:
        # In float32 the fit runs and returns numbers: on the example log the held-out refit
        # then stopped at 1e4 times its float64 cost, so refuse instead.
        raise RuntimeError("identification needs float64: call "
                           "jax.config.update('jax_enable_x64', True) before fit_logs (the "
                           "multiple-shooting normal equations are too ill-conditioned for "
                           "float32)")
    rover = rovers_mod.for_logs(logs) if rover is None else rovers_mod.get(rover)
    check_logs(logs, rover)
    pm = rover.params
    fit = tuple(rover.default_fit if fit is None else fit)
    _check_names(fit, rover)
    base = pm.preset(preset, overrides)
    if init:
        _check_names(tuple(init), rover)
        values = {**pm.to_dict(base), **{k: float(v) for k, v in init.items()}}
        pm.validate(values)
        base = pm.from_dict(values)
    terrains = [terrain_for_log(lg, terrain) for lg in logs]
    if channels is not None:
        unknown = [c for c in channels if c not in rover.outputs
                   or not any(c in lg.columns for lg in logs)]
        if unknown or not channels:
            raise ParameterError(f"channels {', '.join(unknown) or '(none)'}: not measured "
                                 f"outputs of the {rover.name} model in these logs")
    seg = build_segments(logs, terrains, segment_seconds, base, channels, rover)
    log_dt = float(np.median(np.concatenate([np.diff(lg.t) for lg in logs])))
    substeps = max(1, int(round(log_dt / dt)))
    channels = seg.channels

    # Train / validation split: the last `holdout` fraction of each log's segments.
    S = len(seg.log_index)
    validation = np.zeros(S, bool)
    if holdout > 0:
        for li in range(len(logs)):
            idx = np.nonzero(seg.log_index == li)[0]
            n_val = int(round(holdout * len(idx)))
            if 0 < n_val < len(idx):
                validation[idx[-n_val:]] = True
    # Continuity links are cut every `chain_seconds`: each chain is its own multiple-shooting
    # problem (the parameters are shared). Long chains of stiff continuity penalties make
    # the normal equations badly conditioned and Levenberg-Marquardt crawl; a cut costs
    # only the information of one link.
    per_chain = max(1, int(round(chain_seconds / segment_seconds)))
    for li in range(len(logs)):
        idx = np.nonzero(seg.log_index == li)[0]
        for k, j in enumerate(idx):
            if (k + 1) % per_chain == 0:
                seg.next_segment[j] = -1
    # A continuity link counts only within the training or within the validation part.
    seg.next_segment = np.where(
        (seg.next_segment >= 0) & (validation == validation[np.maximum(seg.next_segment, 0)]),
        seg.next_segment, -1)

    sigma_meta = _noise_from_meta(logs, channels) if noise is None else noise
    noise_known = sigma_meta is not None
    if noise_known:
        sigma = np.array([sigma_meta[c] for c in channels])
    else:
        spread = np.array([np.std(np.concatenate([lg.columns[c] for lg in logs if c in lg.columns]))
                           for c in channels])
        sigma = np.maximum(_ROUGH_NOISE_FRACTION * spread, 1e-9)

    problem = Problem(seg, base, fit, sigma, substeps, scheme)
    P = problem.P
    N = problem.N
    x0 = np.concatenate([np.zeros(P), seg.state_guess.ravel()])
    rows_per_seg = seg.mask[0].size
    n_data = S * rows_per_seg
    seg_of_row = np.repeat(np.arange(S), rows_per_seg)
    cont_seg = np.repeat(problem.valid_next, N)
    train_rows = np.concatenate([np.nonzero(~validation[seg_of_row])[0],
                                 n_data + np.nonzero(~validation[cont_seg])[0]])
    state_cols = P + np.arange(N * S).reshape(S, N)
    free_train = np.concatenate([np.arange(P), state_cols[~validation].ravel()])

    def rj(x):
        return problem.residual_and_blocks(x[:P], x[P:].reshape(S, N))

    def res(x):
        return problem.residual(x[:P], x[P:].reshape(S, N))

    # Trial points are evaluated by the residual alone (a primal rollout, 1/14 of the cost
    # of the Jacobian): about a third of them are rejected on the example log.
    rj_huber, res_huber = _huber(rj, res, _HUBER_K)

    def solve(x_init, free, rows, iters, robust=False):
        if method == "lm":
            return levenberg_marquardt(rj_huber if robust else rj, res_huber if robust else res,
                                       x_init, free, rows,
                                       max_iter=iters, progress=progress)
        if method == "lbfgs":
            f = rj_huber if robust else rj

            def value_and_grad(x):
                r, J = f(x)
                r, J = r[rows], restrict(J, rows, free)
                return 0.5 * float(r @ r), rmatvec(J, r)

            # Jacobi scaling from the Jacobian at the start (the kept evaluation, which the
            # first cost evaluation then reuses), with the Levenberg-Marquardt floor for
            # columns the data hardly see.
            _, J = f(x_init)
            scale = np.sqrt(column_floor(np.diag(gram(restrict(J, rows, free)))))
            out = optax_then_lbfgs(value_and_grad, x_init, free, scale=scale,
                                   lbfgs_steps=_LBFGS_STEPS_PER_ITERATION * iters,
                                   progress=progress)
            r, J = f(out.x)  # as Levenberg-Marquardt returns them (Huber in robust stages)
            out.residual, out.jacobian = r[rows], restrict(J, rows, free)
            return out
        raise ParameterError(f"unknown method '{method}' (known: lm, lbfgs)")

    # Continuation on the continuity penalty: with loose links every segment first fits its
    # own samples (nearly independent short problems, close to linear), and the parameters
    # move with them; the links are then tightened to their final weight. Straight at full
    # weight the penalty's narrow valley makes Levenberg-Marquardt crawl.
    iterations, history = 0, []
    x_start = x0
    for weight, iters in _CONTINUATION:
        problem.continuity_weight = weight
        result = solve(x_start, free_train, train_rows, min(iters, max_iter), robust=True)
        iterations += result.iterations
        history += result.history
        x_start = result.x

    def segment_rms(x):
        r = res(x)[:n_data].reshape(S, rows_per_seg)
        counted = np.maximum(seg.mask.reshape(S, -1).sum(1), 1)
        return np.sqrt(np.sum(r * r, axis=1) / counted)

    restarted = []
    if method == "lm":
        rms_seg = segment_rms(x_start)
        bad = np.nonzero((rms_seg > _RESTART_RMS) & ~validation)[0]
        if bad.size:
            x_try = x_start.copy()
            x_try[state_cols[bad].ravel()] = seg.state_guess[bad].ravel()
            out, x_new = _fit_states(problem, x_try, bad, _RESTART_ITERATIONS)
            iterations += out.iterations
            rms_new = segment_rms(x_new)
            for s in bad[rms_new[bad] < rms_seg[bad]]:
                x_start[state_cols[s]] = x_new[state_cols[s]]
                restarted.append((int(s), float(rms_seg[s]), float(rms_new[s])))
    result = solve(x_start, free_train, train_rows, max_iter)
    iterations += result.iterations
    history += result.history
    if not noise_known:
        # Second pass: noise levels from the residual RMS of each channel.
        pred = problem.predictions(result.x[:P], result.x[P:].reshape(S, N))[0]
        m = seg.mask & ~validation[:, None, None]
        err = (pred - seg.y)
        rms = np.sqrt(np.array([np.sum((err[..., k] ** 2)[m[..., k]]) / max(m[..., k].sum(), 1)
                                for k in range(len(channels))]))
        problem.sigma = np.maximum(rms, 1e-12)
        sigma = problem.sigma
        result = solve(result.x, free_train, train_rows, max_iter)
        iterations += result.iterations
        history += result.history
    x = result.x
    unc = gauss_newton_uncertainty(result.jacobian, result.residual, P, fit,
                                   problem.values(x[:P]), noise_known)

    pred, _ = problem.predictions(x[:P], x[P:].reshape(S, N))
    validation_rms = {}
    if validation.any():
        # x with the held-out segments' states refitted (nothing else moves)
        _, x = _fit_states(problem, x, np.nonzero(validation)[0], 15)
        pred, _ = problem.predictions(x[:P], x[P:].reshape(S, N))
        m = seg.mask & validation[:, None, None]
        validation_rms = _rms(pred, seg.y, m, channels)
    rms = _rms(pred, seg.y, seg.mask & ~validation[:, None, None], channels)
    return FitResult(names=fit, values=problem.values(x[:P]),
                     start=problem.ref_values, uncertainty=unc, rms=rms,
                     validation_rms=validation_rms, sigma=dict(zip(channels, map(float, sigma))),
                     noise_known=noise_known, converged=result.converged, iterations=iterations,
                     seconds=time.perf_counter() - t_start, history=history, problem=problem,
                     x=x, train_rows=train_rows, validation_segments=np.nonzero(validation)[0],
                     method=method, restarted=restarted)


def _fit_states(problem: Problem, x: np.ndarray, segments: np.ndarray, max_iter: int):
    """Levenberg-Marquardt on the initial states of `segments` alone, everything else held
    (`StatesOnly`: slot rollouts and forward differences instead of full Jacobians). Returns
    the solve and the full unknown vector at its end."""
    sub = StatesOnly(problem, x, segments)
    out = levenberg_marquardt(sub.residual_and_jacobian, sub.residual, sub.x0,
                              np.arange(sub.x0.size), max_iter=max_iter)
    return out, sub.full(out.x)


def _huber(rj, res, k):
    """Wraps (x -> (r, J), x -> r) into (x -> (phi(r), phi'(r) J), x -> phi(r)) with
    phi(r) = r for |r| <= k and sign(r) sqrt(k (2|r| - k)) beyond (C^1 at k): least squares
    on phi(r) minimises the Huber loss of r, and Gauss-Newton on it is iteratively reweighted
    least squares."""

    def phi(r):
        a = np.abs(r)
        big = a > k
        s = np.sqrt(k * (2.0 * np.maximum(a, k) - k))
        return np.where(big, np.sign(r) * s, r), np.where(big, k / s, 1.0)

    def f(x):
        r, J = rj(x)  # a fresh J: scaled in place
        p, d = phi(r)
        return p, scale_rows(J, d)

    return f, lambda x: phi(res(x))[0]


def _rms(pred, y, mask, channels):
    out = {}
    for k, c in enumerate(channels):
        m = mask[..., k]
        if m.any():
            out[c] = float(np.sqrt(np.mean((pred[..., k] - y[..., k])[m] ** 2)))
    return out
