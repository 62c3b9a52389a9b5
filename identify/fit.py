"""Fit parameters to logs: the orchestration behind `rover-jax identify`.

Written once for every rover: what differs between the planar and the four-wheel rover
(model, parameter names, segment state, initial-state guesses, continuity scales, input and
measured columns, default --fit) is the rover model's `identification` (rover_jax/rovers.py).

1. Cut every log into multiple-shooting segments whose initial states are unknowns too
   (so a poor parameter guess cannot make a long rollout diverge), guessed from the
   measurements (several candidates per segment) and then fitted to each segment's own
   samples with the parameters held (identify/segment_states.py).
2. Weight each channel by its noise level: given in the log metadata (`noise_std`), or read
   off the samples first and replaced by the residual RMS per channel for a last pass.
3. Minimise with Levenberg-Marquardt on the autodiff Jacobian (default) or Adam + L-BFGS:
   robust continuation stages on the continuity weight, restarts of segments left far from
   their samples, then plain least squares, the parameters within a factor of their start;
   where the residuals are not explained then, or the logs leave a state unseen, every
   segment's states afresh from their guesses at the fitted parameters, and the fit again
   from there (twice where the first lowers the cost); then restarts once more at the
   fitted parameters, on a log without a position with runs of segments shifted along it.
4. Hold out the last part of each log (`holdout`): after the fit, only the held-out
   segments' states are fitted with the parameters fixed (a position the log does not
   measure carried on from the training part by the model), and their RMS is the
   validation error.
5. Gauss-Newton covariance (a sandwich widened for residuals correlated in time),
   intervals and identifiability at the optimum, and a verdict on whether the model
   explains the data (identify/verdict.py).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import numpy as np

from rover_jax import rovers
from rover_jax.logs import Log
from rover_jax.parameters import ParameterError
from rover_jax.rovers import RoverModel
from rover_jax.signals import (
    autocorrelation,
    difference_noise,
    integrated_autocorrelation_time,
)

from . import sensors
from .data import (
    build_segments,
    check_logs,
    for_logs,
    records_currents,
    terrain_for_log,
)
from .jacobian import gram, restrict, rmatvec, scale_rows
from .problem import Problem
from .segment_states import (
    carried_states,
    chain_from_previous,
    initial_states,
    segment_rms,
    shift_unmeasured,
)
from .solvers import (
    column_floor,
    huber_residuals,
    levenberg_marquardt,
    optax_then_lbfgs,
)
from .uncertainty import (
    Uncertainty,
    check_profiles,
    gauss_newton_uncertainty,
    halves_agreement,
)
from .verdict import Verdict, judge, residual_tests

# What `rover-jax identify` runs with no options (its command line takes its defaults from
# here): besides the rover's default --fit, these keyword arguments of `fit_logs`.
COMMAND_DEFAULTS = dict(preset="paper", terrain="flat", dt=1e-3, segment_seconds=0.5,
                        method="lm", max_iter=30, holdout=0.2)
# Fitted parameters stay within this factor of their start values.
_BOUND_FACTOR = 50.0
# Levenberg-Marquardt iterations of the states-only fits: every segment at the start, the
# held-out segments for validation.
_STATE_ITERATIONS = 8
_VALIDATION_ITERATIONS = 10
# Longest lag [samples] of the residual autocorrelation behind the intervals' widening.
_MAX_LAG = 50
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
# is restarted from its candidate guesses with the parameters held (a states-only fit);
# the restart is kept where it fits that segment better. Then the plain least-squares fit
# (whose Gauss-Newton covariance is the reported uncertainty) runs from there.
_RESTART_RMS = 2.0
_RESTART_ITERATIONS = 8
# Rounds of restarts and least squares at most (see step 3 of fit_logs).
_RESTART_ROUNDS = 3
# Fresh starts at most (step 5 of fit_logs): another one follows only one that lowered the
# cost, from the parameters it moved to.
_FRESH_ROUNDS = 2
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
    iterations: int  # Levenberg-Marquardt (or L-BFGS) iterations on parameters and states
    seconds: float
    history: list
    problem: Problem
    x: np.ndarray
    train_rows: np.ndarray
    validation_segments: np.ndarray
    method: str
    # (segment, data RMS before, after) [noise std] of every segment restarted from its guess
    restarted: list = dataclasses.field(default_factory=list)
    verdict: Verdict | None = None
    state_evaluations: int = 0  # Jacobian evaluations of the states-only solves
    sample_noise: dict = dataclasses.field(default_factory=dict)  # noise read off the samples
    tau: dict = dataclasses.field(default_factory=dict)  # residual autocorrelation time [samples]

    @property
    def adequate(self) -> bool:
        return bool(self.verdict.adequate) if self.verdict is not None else False

    @property
    def warnings(self) -> list:
        return list(self.verdict.warnings) if self.verdict is not None else []

    def as_json(self) -> dict:
        u = self.uncertainty
        out = {"parameters": {}, "rms": {k: float(v) for k, v in self.rms.items()},
               "converged": bool(self.converged), "iterations": int(self.iterations),
               "adequate": self.adequate, "warnings": self.warnings,
               "state_evaluations": int(self.state_evaluations)}
        for i, n in enumerate(self.names):
            finite = bool(np.isfinite(u.std[i]))
            out["parameters"][n] = {
                "value": float(self.values[i]),
                "std": float(u.std[i]) if finite else None,
                # null for no bound: a parameter the data do not determine, or the side of
                # an interval the cost leaves open (identify.uncertainty.check_profiles).
                "ci95": [float(b) if finite and np.isfinite(b) else None for b in u.ci95[i]],
                "identifiable": bool(u.identifiable[i]),
                "start": float(self.start[i]),
            }
        out["validation_rms"] = {k: float(v) for k, v in self.validation_rms.items()}
        out["noise_std"] = {k: float(v) for k, v in self.sigma.items()}
        out["noise_known"] = bool(self.noise_known)
        out["sample_noise"] = {k: float(v) for k, v in self.sample_noise.items()}
        out["residual_lag1"] = {k: float(v) for k, v in
                                (self.verdict.lag1 if self.verdict else {}).items()}
        out["residual_tau"] = {k: float(v) for k, v in self.tau.items()}
        out["level_ratio"] = {k: float(v) for k, v in
                              (self.verdict.level_ratio if self.verdict else {}).items()}
        if self.verdict is not None:
            out["halves_agreement"] = {"chi2": self.verdict.halves[0],
                                       "dof": self.verdict.halves[1]}
        out["correlation"] = {"names": list(self.names),
                              "matrix": np.nan_to_num(u.correlation).round(6).tolist()}
        if u.covariance.shape == (len(self.names),) * 2:
            linear = np.asarray(u.linear, bool)
            out["covariance"] = {
                "names": list(self.names),
                "space": ["linear" if lin else "log" for lin in linear],
                "mean": [float(v) if lin else float(np.log(v))
                         for v, lin in zip(self.values, linear)],
                "matrix": [[float(c) if np.isfinite(c) else None for c in row]
                           for row in u.covariance]}
        out["identifiability"] = {"singular_values": u.singular_values.tolist(),
                                  "statements": u.statements}
        out["method"] = self.method
        out["restarted_segments"] = [{"segment": s, "rms_before": a, "rms_after": b}
                                     for s, a, b in self.restarted]
        out["rover"] = self.problem.rover.name
        out["seconds"] = float(self.seconds)
        return out


def check_motor_constant(currents: bool, fit, overrides: dict, init: dict) -> None:
    """ParameterError (one line) unless k_t is known where logs record currents
    (`currents`): fitted from a start value, or fixed; and fitted only where they do."""
    if currents and not ((sensors.K_T in fit and sensors.K_T in init)
                         or (sensors.K_T not in fit and sensors.K_T in overrides)):
        raise ParameterError("the logs record motor currents instead of torques: fit k_t "
                             "(--fit ...,k_t with a start value --init k_t=V [N m/A]) or fix "
                             "it (--set k_t=V)")
    if sensors.K_T in fit and not currents:
        raise ParameterError("k_t in --fit: the logs record torques, not motor currents")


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


def split_segments(log_index, next_segment, holdout: float, segments_per_chain: float):
    """The fit's cut of its segments: (validation, next_segment). validation (S,) marks the
    last `holdout` fraction of each log's segments (held out for validation); next_segment
    (S,) is the given links (the next segment's index, -1 for none) cut after every
    `segments_per_chain` segments of a log and between training and validation."""
    log_index = np.asarray(log_index)
    next_segment = np.array(next_segment)
    validation = np.zeros(log_index.size, bool)
    per_chain = max(1, int(round(segments_per_chain)))
    for li in np.unique(log_index):
        idx = np.nonzero(log_index == li)[0]
        n_val = int(round(holdout * len(idx)))
        if 0 < n_val < len(idx):
            validation[idx[-n_val:]] = True
        # Continuity links are cut every chain: each chain is its own multiple-shooting
        # problem (the parameters are shared). Long chains of stiff continuity penalties make
        # the normal equations badly conditioned and Levenberg-Marquardt crawl; a cut costs
        # only the information of one link.
        for k, j in enumerate(idx):
            if (k + 1) % per_chain == 0:
                next_segment[j] = -1
    # A continuity link counts only within the training or within the validation part.
    linked = (next_segment >= 0) & (validation == validation[np.maximum(next_segment, 0)])
    return validation, np.where(linked, next_segment, -1)


def fit_logs(logs: list[Log], fit: tuple[str, ...] | None = None, preset: str = "paper",
             overrides: dict | None = None, init: dict | None = None, terrain: str = "flat",
             dt: float = 1e-3, segment_seconds: float = 0.5, method: str = "lm",
             max_iter: int = 40, holdout: float = 0.0, noise: dict | None = None,
             scheme: str = "imex", progress: Callable | None = None,
             stage: Callable | None = None,
             chain_seconds: float = 4.0, rover: "str | RoverModel | None" = None,
             channels: tuple[str, ...] | None = None,
             solver: Callable | None = None) -> FitResult:
    """Fit `fit` parameters to `logs`; every other parameter stays at preset + overrides.

    rover: "planar", "four-wheel" (each rover's identification.py), or None: the rover the logs'
    metadata names (planar if none). fit None: the rover's default list. channels: the
    measured columns compared (default: every column of the logs the rover's model predicts).
    progress(iteration, cost): after every Levenberg-Marquardt iteration; stage(text): when a
    stage of the fit begins ("continuation 1/3 ...", "final least squares"). solver: what
    runs each least-squares solve of method "lm", with the signature of
    `solvers.levenberg_marquardt` (the default; bench/identify_baseline.py passes SciPy's).
    """
    t_start = time.perf_counter()
    if not jax.config.jax_enable_x64:
        # In float32 the fit runs and returns numbers: on the example log the held-out refit
        # then stopped at 1e4 times its float64 cost, so refuse instead.
        raise RuntimeError("identification needs float64: call "
                           "jax.config.update('jax_enable_x64', True) before fit_logs (the "
                           "multiple-shooting normal equations are too ill-conditioned for "
                           "float32)")
    rover = for_logs(logs) if rover is None else rovers.get(rover)
    check_logs(logs, rover)
    pm = rover.parameters
    fit = tuple(rover.identification.default_fit if fit is None else fit)
    sensors.check_names(fit, rover)
    check_motor_constant(any(records_currents(lg, rover) for lg in logs), fit, overrides or {},
                         init or {})
    overrides = dict(overrides or {})
    k_t_fixed = overrides.pop(sensors.K_T, None)
    if any(sensors.is_sensor(k) for k in overrides):
        raise ParameterError("--set fixes physical parameters and k_t; a sensor's offset or "
                             "delay is fitted (--fit) or left out")
    base = pm.preset(preset, overrides)
    init = dict(init or {})
    init_sensors = {k: float(init.pop(k)) for k in list(init)
                    if not sensors.is_rover_parameter(k)}
    if any(k not in fit for k in init_sensors):
        raise ParameterError("--init gives " + ", ".join(k for k in init_sensors if k not in fit)
                             + ", which --fit does not fit")
    if init:
        sensors.check_names(tuple(init), rover)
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
    unmeasured = [n for n in fit if sensors.is_sensor(n)
                  and sensors.channel_of(n) not in seg.channels]
    if unmeasured:
        raise ParameterError(f"{', '.join(unmeasured)} in --fit: the logs do not measure "
                             f"{', '.join(sensors.channel_of(n) for n in unmeasured)}")
    seg.mask = sensors.delay_mask(fit, seg.channels, seg.mask)
    seg.y = np.where(seg.mask, seg.y, 0.0)
    seg.n_samples = int(seg.mask.sum())
    log_dt = float(np.median(np.concatenate([np.diff(lg.t) for lg in logs])))
    substeps = max(1, int(round(log_dt / dt)))
    channels = seg.channels

    S = len(seg.log_index)
    _, uncut = split_segments(seg.log_index, seg.next_segment, holdout, S + 1)
    validation, seg.next_segment = split_segments(seg.log_index, seg.next_segment, holdout,
                                                  chain_seconds / segment_seconds)
    # Positions a log does not measure are tied across the chain cuts, and held at the log's
    # start: otherwise a chain is free to slide along flat ground, where the struts cannot
    # tell one place from another, and a segment slid off its bumps cannot find them again.
    link_components = np.ones((S, rover.identification.state_size), bool)
    held = np.zeros_like(link_components)
    if seg.unmeasured is not None:
        across = (uncut >= 0) & (seg.next_segment < 0) & seg.unmeasured.any(axis=1)
        seg.next_segment = np.where(across, uncut, seg.next_segment)
        link_components[across] = seg.unmeasured[across]
        first = np.r_[True, seg.log_index[1:] != seg.log_index[:-1]]
        held[first] = seg.unmeasured[first]

    sigma_meta = _noise_from_meta(logs, channels) if noise is None else noise
    noise_known = sigma_meta is not None
    # The noise level of each channel read off its samples alone: the first weights when the
    # log states none, and what the residuals are judged against (identify/verdict.py).
    sample_noise = _sample_noise(logs, channels)
    if noise_known:
        sigma = np.array([sigma_meta[c] for c in channels])
    else:
        sigma = np.array([sample_noise[c] for c in channels])

    k_t = init_sensors.get(sensors.K_T) if sensors.K_T in fit else k_t_fixed
    problem = Problem(seg, base, fit, sigma, substeps, scheme, k_t=k_t,
                      link_components=link_components, held=held)
    P = problem.P
    N = problem.N
    rows_per_seg = seg.mask[0].size
    n_data = S * rows_per_seg
    seg_of_row = np.repeat(np.arange(S), rows_per_seg)
    cont_seg = np.repeat(problem.valid_next, N)
    counted = link_components[problem.valid_next].ravel()
    train_rows = np.concatenate([np.nonzero(~validation[seg_of_row])[0],
                                 n_data + np.nonzero(~validation[cont_seg] & counted)[0]])
    state_cols = P + np.arange(N * S).reshape(S, N)
    free_train = np.concatenate([np.arange(P), state_cols[~validation[:, None] & ~held]])
    # The search stays within a factor of the start values (log space): beyond it lies no
    # physical rover, only the far side of a saturated tyre's flat cost.
    lower = np.full(P + N * S, -np.inf)
    upper = np.full(P + N * S, np.inf)
    physical = ~problem.linear
    lower[:P][physical], upper[:P][physical] = -np.log(_BOUND_FACTOR), np.log(_BOUND_FACTOR)
    delays = np.array([sensors.is_delay(n) for n in fit], bool)
    lower[:P][delays], upper[:P][delays] = 0.0, sensors.MAX_DELAY_SAMPLES

    # States a log sees only through the rest of the rover, other than its positions on the
    # terrain (planar: an unlogged arm), are held at their guesses (the arm at the servo's
    # pose) while the parameters first move, and released for least squares. Free from the
    # start, the arm swung to absorb what the start values did not explain, and the fit
    # stayed in that basin, K 0.3% low and mu 0.3% high (docs/design/identification.md).
    pinned = np.zeros((S, N), bool)
    unseen_logs = []
    for li, lg in enumerate(logs):
        unseen_here = set(rover.identification.unseen_states(lg))
        if unseen_here:
            unseen_logs.append(li)
        unseen_here -= set(rover.identification.unmeasured_positions(lg))
        pinned[np.ix_(seg.log_index == li, sorted(unseen_here))] = True
    free_pinned = np.setdiff1d(free_train, state_cols[pinned])
    unseen_segments = np.nonzero(np.isin(seg.log_index, unseen_logs))[0]

    def say(text):
        if stage is not None:
            stage(text)

    # 1. Segment states from the measurements, then fitted with the parameters held at their
    # start values (identify/segment_states.py): a fit started at the optimum stays there.
    theta0 = problem.theta_of([init_sensors.get(n, 0.0) if sensors.is_sensor(n)
                               else problem.ref_values[i] for i, n in enumerate(fit)])
    say("segment states (parameters held)")
    problem.held = held | pinned
    # No multi-start here: at start values far from the truth every segment fits poorly,
    # and which candidate is right is better told once the parameters have moved (step 3).
    first = initial_states(problem, theta0, seg.state_candidates, max_iter=_STATE_ITERATIONS,
                           huber_k=_HUBER_K, restart_rms=np.inf)
    iterations, state_evaluations = 0, first.iterations
    # On a log that leaves a state unseen, a segment the guesses leave far from its samples
    # starts again where the start values carry the segment before it, kept where they then
    # explain it: once both wheels of a log without a position spin out, the guessed X runs
    # metres ahead, and a fit started at the true parameters left them to absorb those
    # segments. At start values far off, the carry fits no better than the guesses and is
    # not kept (docs/design/identification.md).
    states0, _, n_eval, _ = chain_from_previous(problem, theta0, first.states, first.rms,
                                                unseen_segments, _RESTART_RMS,
                                                _RESTART_ITERATIONS, _HUBER_K,
                                                accept=_RESTART_RMS)
    state_evaluations += n_eval
    x0 = np.concatenate([theta0, states0.ravel()])

    def rj(x):
        return problem.residual_and_blocks(x[:P], x[P:].reshape(S, N))

    def res(x):
        return problem.residual(x[:P], x[P:].reshape(S, N))

    # Trial points are evaluated by the residual alone (a primal rollout, 1/14 of the cost
    # of the Jacobian): about a third of them are rejected on the example log.
    rj_huber, res_huber = _huber(rj, res, _HUBER_K)

    def solve(x_init, free, rows, iters, robust=False):
        if method == "lm":
            lm = solver or levenberg_marquardt
            return lm(rj_huber if robust else rj, res_huber if robust else res, x_init, free,
                      rows, max_iter=iters, progress=progress, lower=lower, upper=upper)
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

    # 2. Continuation on the continuity penalty: with loose links every segment first fits
    # its own samples (nearly independent short problems, close to linear), and the
    # parameters move with them; the links are then tightened to their final weight.
    # Straight at full weight the penalty's narrow valley makes Levenberg-Marquardt crawl.
    history = []
    x_start = x0
    for k, (weight, iters) in enumerate(_CONTINUATION):
        problem.continuity_weight = weight
        say(f"continuation {k + 1}/{len(_CONTINUATION)} (robust, link weight {weight:g})")
        result = solve(x_start, free_pinned, train_rows, min(iters, max_iter), robust=True)
        iterations += result.iterations
        history += result.history
        x_start = result.x
    problem.held = held

    # 3. Restarts, then 4. plain least squares, in rounds. A training segment still far from
    # its samples is refitted from each of its candidate guesses with the current
    # parameters, and then from where the model carries the segment before it; the better
    # start is kept. Least squares then runs from there; its Gauss-Newton covariance is the
    # reported one. With parameters far off, a restart places only some segments (on a log
    # without a position, the model rolled on is the only guess of where the rover is); the
    # next round, from the better parameters, places more. Rounds stop when no segment
    # moves or the cost does not fall.
    restarted: dict = {}

    def restart_rounds(x_start, result, shift=False, rounds=_RESTART_ROUNDS):
        """Steps 3 and 4 from x_start, up to `rounds` rounds; result: the fit to beat (None:
        the first least squares is kept whatever its cost); shift: runs of segments are also
        shifted along the positions the logs do not measure. Returns the best fit."""
        nonlocal iterations, state_evaluations, history
        for round_ in range(rounds):
            theta = x_start[:P]
            states = x_start[P:].reshape(S, N).copy()
            rms_seg = segment_rms(problem, theta, states)
            bad = np.nonzero((rms_seg > _RESTART_RMS) & ~validation)[0]
            moved = []
            if bad.size:
                say(f"restarting {bad.size} segment(s) from their guesses")
                out = initial_states(problem, theta, seg.state_candidates, bad, _RESTART_ITERATIONS,
                                     huber_k=_HUBER_K, restart_rms=_RESTART_RMS, states=states)
                state_evaluations += out.iterations
                better = bad[out.rms[bad] < rms_seg[bad]]
                states[better] = out.states[better]
                # A segment's RMS depends on its own start state alone.
                rms_now = rms_seg.copy()
                rms_now[better] = out.rms[better]
                states, rms_now, n_eval, chained = chain_from_previous(
                    problem, theta, states, rms_now, bad, _RESTART_RMS, _RESTART_ITERATIONS,
                    _HUBER_K)
                state_evaluations += n_eval
                shifted = []
                if shift and seg.unmeasured is not None:
                    states, rms_now, n_eval, shifted = shift_unmeasured(
                        problem, theta, states, rms_now, np.nonzero(~validation)[0],
                        seg.unmeasured, _RESTART_RMS, _RESTART_ITERATIONS, _HUBER_K)
                    state_evaluations += n_eval
                moved = sorted(set(better.tolist()) | set(chained) | set(shifted))
                for s_ in moved:
                    first_rms = restarted.get(s_, (rms_seg[s_],))[0]
                    restarted[s_] = (float(first_rms), float(rms_now[s_]))
            if result is not None and not moved:
                break
            say("final least squares" if round_ == 0 else
                f"final least squares (round {round_ + 1})")
            trial = solve(np.concatenate([theta, states.ravel()]), free_train, train_rows,
                          max_iter)
            iterations += trial.iterations
            history += trial.history
            if result is not None and not trial.cost < result.cost:
                break
            result = trial
            x_start = result.x
        return result

    result = restart_rounds(x_start, None)
    # 5. A fresh start where the fit does not explain the data or the logs leave a state
    # unseen: every training segment's states from its guesses again, now at the fitted
    # parameters, then the last robust stage and least squares; the lower cost is kept, and
    # where it was the fresh start's, another follows from the parameters it moved to. A
    # state the data see only through the rest of the rover can be carried into a wrong
    # basin at the start values and held there by the parameters, which then fit it: an
    # unlogged arm replayed under its logged torque drifts from its unstable pose at the
    # servo's angle to the stable mirror pose below the horizontal, whose chassis loads
    # differ a little (docs/design/identification.md).
    reference = (dict(zip(channels, map(float, sigma))) if noise_known else sample_noise)
    # A state the logs see only through the rest of the rover can sit in a wrong basin at
    # residuals equal to the noise (the parameters absorb it): such logs always take it.
    unseen = bool(unseen_logs)
    fresh_kept = False
    for _ in range(_FRESH_ROUNDS):
        if not (unseen or _unexplained(problem, result.x, seg.mask & ~validation[:, None, None],
                                       reference, noise_known)):
            break
        theta = result.x[:P]
        train = np.nonzero(~validation)[0]
        say("fresh segment states (fitted parameters held)")
        # The pinned states from their guesses again, and held until the last least squares,
        # as in steps 1-2: a states-only solve flings a state the data hardly see (an
        # unlogged arm) into its mirror basin, where the struts see nearly the same loads.
        problem.held = held | pinned
        fresh = initial_states(problem, theta, seg.state_candidates, train, _STATE_ITERATIONS,
                               huber_k=_HUBER_K, restart_rms=_RESTART_RMS,
                               states=result.x[P:].reshape(S, N))
        states, _, n_eval, _ = chain_from_previous(problem, theta, fresh.states, fresh.rms,
                                                   train, _RESTART_RMS, _RESTART_ITERATIONS,
                                                   _HUBER_K)
        state_evaluations += fresh.iterations + n_eval
        weight, iters = _CONTINUATION[-1]
        problem.continuity_weight = weight
        say("fresh start: robust stage")
        robust = solve(np.concatenate([theta, states.ravel()]), free_pinned, train_rows,
                       min(iters, max_iter), robust=True)
        problem.held = held
        say("fresh start: least squares")
        trial = solve(robust.x, free_train, train_rows, max_iter)
        iterations += robust.iterations + trial.iterations
        history += robust.history + trial.history
        if not trial.cost < result.cost:
            break
        result = trial
        fresh_kept = True
        # One round of restarts of the segments it leaves far from their samples, now at
        # parameters that place the others; on a log without a position, runs of segments
        # shifted along it too (at start values far off the model's carry is no guide to
        # where). One round: where most segments stay far, more rounds only cost time.
        result = restart_rounds(result.x, result, shift=True, rounds=1)
    if not fresh_kept and seg.unmeasured is not None:
        result = restart_rounds(result.x, result, shift=True, rounds=1)
    restarted = [(s_, a, b) for s_, (a, b) in sorted(restarted.items())]
    if not noise_known:
        # Second pass: noise levels from the residual RMS of each channel (the right weights
        # for a right model; the verdict judges the residuals against the samples' own noise).
        pred = problem.predictions(result.x[:P], result.x[P:].reshape(S, N))[0]
        m = seg.mask & ~validation[:, None, None]
        err = (pred - seg.y)
        rms = np.sqrt(np.array([np.sum((err[..., k] ** 2)[m[..., k]]) / max(m[..., k].sum(), 1)
                                for k in range(len(channels))]))
        problem.sigma = np.maximum(rms, 1e-12 * np.maximum(sigma, 1e-300))
        sigma = problem.sigma
        say("final least squares (noise levels from the residuals)")
        result = solve(result.x, free_train, train_rows, max_iter)
        iterations += result.iterations
        history += result.history
    x = result.x

    # Residual structure in time: the integrated autocorrelation time of each channel's
    # training residuals widens that channel's share of the covariance (a sandwich).
    pred, _ = problem.predictions(x[:P], x[P:].reshape(S, N))
    m_train = seg.mask & ~validation[:, None, None]
    max_lag = max(1, min(seg.mask.shape[1] // 2, _MAX_LAG))
    lag1, tau = {}, {}
    for k, c in enumerate(channels):
        rho = autocorrelation((pred - seg.y)[..., k], m_train[..., k], max_lag)
        lag1[c] = float(rho[1])
        tau[c] = integrated_autocorrelation_time(rho)
    tau_all = np.concatenate([np.broadcast_to(np.array([tau[c] for c in channels]),
                                              seg.mask.shape).ravel(),
                              np.ones(len(problem.valid_next) * N)])
    unc = gauss_newton_uncertainty(result.jacobian, result.residual, P, fit,
                                   problem.values(x[:P]), noise_known,
                                   row_inflation=tau_all[train_rows],
                                   linear=problem.linear, scales=problem.ref_values)

    def training_cost(delta):
        moved = x.copy()
        moved[free_train] += delta
        r = res(moved)[train_rows]
        return float(r @ r)

    unc = check_profiles(unc, result.jacobian, result.residual, training_cost)
    # The first and the second half of each log's training segments, each fitted on its own
    # from the joint optimum (one Gauss-Newton step), should agree within their intervals.
    r_all, J_all = problem.residual_and_blocks(x[:P], x[P:].reshape(S, N))
    halves = _halves(problem, validation, rows_per_seg)
    halves_chi2 = halves_agreement(J_all, r_all, P, halves, fit, problem.values(x[:P]),
                                   noise_known, row_inflation=tau_all, linear=problem.linear,
                                   scales=problem.ref_values)
    train_seg_rms = segment_rms(problem, x[:P], x[P:].reshape(S, N))

    validation_rms = {}
    if validation.any():
        # The held-out segments' states refitted (nothing else moves), from the better of
        # the parameters' rollout of their guesses and the states the fit left them.
        say("held-out segments (states only)")
        val = np.nonzero(validation)[0]
        theta = x[:P]
        states = x[P:].reshape(S, N).copy()
        out = initial_states(problem, theta, seg.state_candidates, val,
                             _VALIDATION_ITERATIONS, huber_k=None, restart_rms=_RESTART_RMS,
                             states=states)
        state_evaluations += out.iterations
        refit, refit_rms = out.states, out.rms
        # A held-out segment still far from its samples starts again where the fitted model
        # carries the segment before it (identify/segment_states.py); a position the log
        # does not measure is always carried on from the training part and held there, as
        # the fit tied it to the log's start.
        carried = np.zeros_like(held) if seg.unmeasured is None else seg.unmeasured.copy()
        carried &= validation[:, None]
        carry = val[carried[val].any(axis=1)]
        refit, refit_rms, n_eval, _ = chain_from_previous(
            problem, theta, refit, refit_rms, np.setdiff1d(val, carry), _RESTART_RMS,
            _VALIDATION_ITERATIONS)
        state_evaluations += n_eval
        if carry.size:
            refit, _, n_eval = carried_states(problem, theta, refit, carry, carried,
                                              _VALIDATION_ITERATIONS)
            state_evaluations += n_eval
        x = np.concatenate([theta, refit.ravel()])
        pred, _ = problem.predictions(x[:P], x[P:].reshape(S, N))
        m = seg.mask & validation[:, None, None]
        validation_rms = _rms(pred, seg.y, m, channels)
    rms = _rms(pred, seg.y, seg.mask & ~validation[:, None, None], channels)
    at_bound = [n for i, n in enumerate(fit)
                if physical[i] and abs(abs(x[i]) - np.log(_BOUND_FACTOR)) < 1e-9]
    times = np.stack([seg.t[:, 0], seg.t[:, -1] + seg.dt[:, -1]], axis=1)
    verdict = judge(channels=channels, rms=rms,
                    noise_level=(dict(zip(channels, map(float, problem.sigma))) if noise_known
                                 else sample_noise),
                    noise_known=noise_known, lag1=lag1, tau=tau,
                    segment_rms=train_seg_rms, segment_times=times, training=~validation,
                    validation_rms=validation_rms, halves=halves_chi2,
                    optimiser_converged=result.converged,
                    optimiser_message=result.message, at_bound=at_bound)
    return FitResult(names=fit, values=problem.values(x[:P]),
                     start=problem.values(theta0), uncertainty=unc, rms=rms,
                     validation_rms=validation_rms, sigma=dict(zip(channels, map(float, sigma))),
                     noise_known=noise_known, converged=verdict.converged, iterations=iterations,
                     state_evaluations=state_evaluations,
                     seconds=time.perf_counter() - t_start, history=history, problem=problem,
                     x=x, train_rows=train_rows, validation_segments=np.nonzero(validation)[0],
                     method=method, restarted=restarted, verdict=verdict,
                     sample_noise=sample_noise, tau=tau)


def _sample_noise(logs, channels) -> dict:
    """Per channel, the noise level read off the samples (rover_jax/signals.py), pooled over
    the logs by their sample counts; floored at 1e-9 of the channel's spread so a noise-free
    log still has finite weights."""
    out = {}
    for c in channels:
        num, den, spread = 0.0, 0, 0.0
        for lg in logs:
            if c in lg.columns:
                v = lg.columns[c]
                n = int(np.count_nonzero(np.isfinite(v)))
                num += n * difference_noise(lg.t, v) ** 2
                den += n
                spread = max(spread, float(np.nanstd(v)))
        out[c] = max(float(np.sqrt(num / max(den, 1))), 1e-9 * spread, 1e-300)
    return out


def _halves(problem, validation, rows_per_seg):
    """(rows, columns) of the two halves in time of every log's training segments: their
    data rows and the continuity rows within a half, the parameters' columns and their own
    segments' states (identify/uncertainty.py `halves_agreement`)."""
    P, S, N = problem.P, problem.S, problem.N
    log_index = problem.seg.log_index
    first = np.zeros(S, bool)
    for li in np.unique(log_index):
        train = np.nonzero((log_index == li) & ~validation)[0]
        first[train[:len(train) // 2]] = True
    out = []
    for part in (first, ~first & ~validation):
        segs = np.nonzero(part)[0]
        links = np.nonzero(part[problem.valid_next] & part[problem.next_index])[0]
        rows = np.concatenate([(segs[:, None] * rows_per_seg + np.arange(rows_per_seg)).ravel(),
                               S * rows_per_seg + (links[:, None] * N + np.arange(N)).ravel()])
        cols = np.concatenate([np.arange(P), (P + segs[:, None] * N + np.arange(N)).ravel()])
        out.append((rows, cols))
    return out


def _unexplained(problem, x, mask, level: dict, noise_known: bool) -> bool:
    """Whether the residuals at x (on `mask`) fail the verdict's level or whiteness test in
    any channel (identify/verdict.py): the fit is not one to stop at yet."""
    P, S, N = problem.P, problem.S, problem.N
    pred, _ = problem.predictions(x[:P], x[P:].reshape(S, N))
    err = pred - problem.seg.y
    channels = problem.seg.channels
    rms = _rms(pred, problem.seg.y, mask, channels)
    lag1 = {c: autocorrelation(err[..., k], mask[..., k], 1)[1]
            for k, c in enumerate(channels) if mask[..., k].any()}
    _, above, structured = residual_tests(channels, rms, level, noise_known, lag1)
    return bool(above or structured)


def _huber(rj, res, k):
    """Wraps (x -> (r, J), x -> r) into (x -> (phi(r), phi'(r) J), x -> phi(r)), phi the
    Huber transform of the residuals (identify/solvers.py `huber_residuals`)."""

    def f(x):
        r, J = rj(x)  # a fresh J: scaled in place
        p, d = huber_residuals(r, k)
        return p, scale_rows(J, d)

    return f, lambda x: huber_residuals(res(x), k)[0]


def _rms(pred, y, mask, channels):
    out = {}
    for k, c in enumerate(channels):
        m = mask[..., k]
        if m.any():
            out[c] = float(np.sqrt(np.mean((pred[..., k] - y[..., k])[m] ** 2)))
    return out
