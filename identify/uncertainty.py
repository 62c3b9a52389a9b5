"""Uncertainty at the optimum: Gauss-Newton covariance, intervals, correlations and an
identifiability report in words.

The covariance of all unknowns is s^2 (J^T J)^+ with J the weighted Jacobian; the block of
the fitted parameters is their marginal covariance with the segment states profiled out
(equivalently the inverse of the Schur complement of J^T J). Parameters live in log space,
so the standard deviation of theta_i is a relative one, the 95% interval
p exp(+-1.96 sigma_theta) stays positive, and the report can speak of ratios and products.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .jacobian import gram, restrict, rmatvec, scaled_rows

# A parameter whose relative standard deviation exceeds this is reported as not identifiable
# from the data (its interval is still given, and is wide).
IDENTIFIABLE_REL_STD = 0.25
# Singular directions weaker than this fraction of the strongest are treated as unresolved.
RCOND = 1e-10
# The profile check (`check_profiles`): each parameter moved this many of its (unwidened)
# standard deviations, the others and the states along their linearised profile path; where
# the cost rises by less than this fraction of the quadratic prediction on either side, the
# data do not bound the parameter there and its interval does not stand.
PROFILE_STEP = 2.0
PROFILE_FLAT = 0.25


@dataclasses.dataclass
class Uncertainty:
    names: tuple[str, ...]
    values: np.ndarray
    std: np.ndarray  # physical units (delta method), inf where not determined
    rel_std: np.ndarray  # standard deviation of log(p)
    ci95: np.ndarray  # (P, 2)
    correlation: np.ndarray  # (P, P)
    singular_values: np.ndarray  # of the profiled, weighted Jacobian (log-parameter space)
    directions: np.ndarray  # (P, P) right singular vectors, columns, weakest last
    identifiable: np.ndarray  # (P,) bool
    scale: float  # s^2 applied to the covariance
    statements: list[str]
    # Covariance of the estimates where they are fitted: log(p) for a physical parameter, the
    # value itself [its unit] for a linear one (`linear`); NaN rows and columns where a
    # parameter is not determined.
    covariance: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))
    linear: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, bool))


def _combination_words(names, v, threshold=0.25):
    terms = [(names[i], v[i]) for i in np.argsort(-np.abs(v)) if abs(v[i]) >= threshold]
    if len(terms) == 1:
        return terms[0][0]
    lead = terms[0][1]
    num = [n for n, c in terms if np.sign(c) == np.sign(lead)]
    den = [n for n, c in terms if np.sign(c) != np.sign(lead)]
    text = " * ".join(num)
    if den:
        text = f"{text} / ({' * '.join(den)})" if len(den) > 1 else f"{text} / {den[0]}"
    return text


def gauss_newton_uncertainty(J: np.ndarray, residual: np.ndarray, n_params: int,
                             names, values, noise_known: bool,
                             row_inflation: np.ndarray | None = None,
                             linear: np.ndarray | None = None,
                             scales: np.ndarray | None = None) -> Uncertainty:
    """J: weighted Jacobian at the optimum (dense or in blocks), columns = P log-parameters
    then the states.

    row_inflation: per row of J, the factor by which correlation in time inflates that row's
    noise variance (the integrated autocorrelation time of its channel's residuals; 1 for
    white noise). The covariance is then the sandwich A^+ B A^+ with A = J^T J and
    B = J^T diag(row_inflation) J: the long-run variance of the score J^T r under noise whose
    correlation time is short against the time over which J changes (a per-channel
    Newey-West estimate). Identifiability is judged on A, the information the data carry.

    linear: (P,) True for parameters fitted on a linear scale, value = scales * theta (sensor
    offsets, identify/sensors.py): their std is scales * sigma_theta, their interval
    value +- 1.96 std, and they count as determined when sigma_theta < 1 (the std below
    the scale, their channel's noise level)."""
    names = tuple(names)
    P = n_params
    n, m = J.shape
    dof = max(n - m, 1)
    chi2_red = float(residual @ residual) / dof
    # With noise levels estimated from the residuals chi2_red is ~1 by construction; with
    # given levels, a poor model fit (chi2_red > 1) inflates the intervals, never shrinks them.
    scale = chi2_red if not noise_known else max(1.0, chi2_red)
    A = gram(J)
    if P == 0:
        return Uncertainty(names, np.array([]), np.array([]), np.array([]), np.zeros((0, 2)),
                           np.zeros((0, 0)), np.array([]), np.zeros((0, 0)),
                           np.array([], bool), scale, [])
    # Profile the states out: Schur complement of the state block.
    App, Aps, Ass = A[:P, :P], A[:P, P:], A[P:, P:]
    if Ass.size:
        S = App - Aps @ np.linalg.pinv(Ass, rcond=RCOND, hermitian=True) @ Aps.T
    else:
        S = App
    S = 0.5 * (S + S.T)
    evals, evecs = np.linalg.eigh(S)
    evals = np.clip(evals, 0.0, None)
    order = np.argsort(-evals)
    evals, evecs = evals[order], evecs[:, order]
    sv = np.sqrt(evals)
    top = max(sv[0], 1e-300)
    resolved = sv > np.sqrt(RCOND) * top
    inv = np.zeros_like(evals)
    inv[resolved] = 1.0 / evals[resolved]
    cov = scale * (evecs * inv) @ evecs.T
    if row_inflation is not None and np.any(np.asarray(row_inflation) > 1.0):
        A_pinv = np.linalg.pinv(A, rcond=RCOND, hermitian=True)
        B = gram(scaled_rows(J, np.sqrt(row_inflation)))
        sandwich = (A_pinv @ B @ A_pinv)[:P, :P]
        # The sandwich on the resolved directions only; unresolved ones stay infinite below.
        proj = (evecs[:, resolved]) @ evecs[:, resolved].T
        cov = scale * proj @ (0.5 * (sandwich + sandwich.T)) @ proj
    var = np.diag(cov).copy()
    # A parameter with weight in an unresolved direction has no finite variance.
    unresolved_weight = (evecs[:, ~resolved] ** 2).sum(axis=1) if (~resolved).any() else np.zeros(P)
    var[unresolved_weight > 1e-6] = np.inf
    rel = np.sqrt(var)
    values = np.asarray(values, dtype=float)
    linear = np.zeros(P, bool) if linear is None else np.asarray(linear, bool)
    scales = np.ones(P) if scales is None else np.asarray(scales, float)
    with np.errstate(over="ignore", invalid="ignore"):
        std = np.where(linear, scales * rel, values * rel)
        ci = np.where(linear[:, None],
                      np.stack([values - 1.96 * std, values + 1.96 * std], axis=1),
                      np.stack([values * np.exp(-1.96 * rel), values * np.exp(1.96 * rel)], axis=1))
        d = np.sqrt(np.where(np.isfinite(var), var, np.nan))
        corr = cov / np.outer(d, d)
    identifiable = np.isfinite(rel) & (rel < np.where(linear, 1.0, IDENTIFIABLE_REL_STD))
    statements = []
    for i, n_ in enumerate(names):
        if not np.isfinite(rel[i]):
            statements.append(f"{n_}: not identifiable - the data carry no information on it "
                              "(its columns of the Jacobian vanish); it stays at its start value")
        elif not identifiable[i] and linear[i]:
            statements.append(f"{n_}: not identifiable - std {std[i]:.3g}, more than its "
                              f"channel's noise level {scales[i]:.3g}")
        elif not identifiable[i]:
            statements.append(f"{n_}: not identifiable - relative std {rel[i]:.0%} "
                              "(the data barely constrain it)")
    for k in range(len(sv)):
        if not resolved[k]:
            continue
        rel_k = np.sqrt(scale) / sv[k]
        if rel_k >= IDENTIFIABLE_REL_STD and np.count_nonzero(np.abs(evecs[:, k]) >= 0.25) > 1:
            statements.append(f"poorly determined combination: {_combination_words(names, evecs[:, k])}"
                              f" (relative std {rel_k:.0%} along this direction)")
    s_lin = np.where(linear, scales, 1.0)
    fitted_cov = cov * np.outer(s_lin, s_lin)
    undetermined = ~np.isfinite(var)
    fitted_cov[undetermined, :] = np.nan
    fitted_cov[:, undetermined] = np.nan
    return Uncertainty(names, values, std, rel, ci, corr, sv, evecs, identifiable, scale,
                       statements, fitted_cov, linear)


def check_profiles(unc: Uncertainty, J, residual: np.ndarray, cost) -> Uncertainty:
    """The linearised intervals checked against the cost itself. Each identifiable parameter
    i is moved PROFILE_STEP standard deviations either way, every other unknown along its
    Gauss-Newton profile path (the least change of the model's output that moves theta_i
    so: A^+ e_i / (A^+)_ii, A = J^T J over J's free columns), and the sum of squared
    residuals there, `cost(delta)` with delta over those columns, less the share of the
    gradient (2 r^T J delta, r the `residual` at the estimate: a fit stopped short of its
    minimum tilts the two sides alike, which is the optimiser's verdict, not the data's),
    is held against the rise the quadratic model predicts (PROFILE_STEP^2 times the
    covariance's scale). A cost that rises by less than PROFILE_FLAT of that on one side is
    flat there (the estimate can wander along the flat to its edge, where the curvature
    makes a tight interval that need not cover the truth). Such a parameter is
    reported as not identifiable, with the side the data leave open and that side of its
    interval unbounded (docs/design/identification.md)."""
    P = len(unc.names)
    candidates = [i for i in range(P) if unc.identifiable[i]]
    if not candidates:
        return unc
    A_pinv = np.linalg.pinv(gram(J), rcond=RCOND, hermitian=True)
    base = cost(np.zeros(A_pinv.shape[0]))
    gradient = rmatvec(J, np.asarray(residual))
    predicted = PROFILE_STEP ** 2 * unc.scale
    identifiable, statements = unc.identifiable.copy(), list(unc.statements)
    ci95 = unc.ci95.copy()
    for i in candidates:
        var = A_pinv[i, i]
        if not var > 0:
            continue
        path = A_pinv[:, i] / var * PROFILE_STEP * np.sqrt(unc.scale * var)
        tilt = 2.0 * float(gradient @ path)
        rises = [(cost(sign * path) - base - sign * tilt) / predicted for sign in (1.0, -1.0)]
        flat = [k for k, rise in enumerate(rises) if not rise >= PROFILE_FLAT]
        if not flat:
            continue
        identifiable[i] = False
        side = ("above" if flat == [0] else "below" if flat == [1] else "either side")
        # The open side of the interval: unbounded (a physical parameter stays positive).
        if 0 in flat:
            ci95[i, 1] = np.inf
        if 1 in flat:
            ci95[i, 0] = -np.inf if unc.linear[i] else 0.0
        statements.append(
            f"{unc.names[i]}: not identifiable - {PROFILE_STEP:g} std {side} the estimate the "
            f"cost curves up by {min(rises[k] for k in flat):.0%} of what its interval "
            f"assumes: the data do not bound it {side}")
    return dataclasses.replace(unc, identifiable=identifiable, statements=statements, ci95=ci95)


def halves_agreement(J, residual: np.ndarray, n_params: int, halves, names, values,
                     noise_known: bool, row_inflation: np.ndarray | None = None,
                     linear: np.ndarray | None = None,
                     scales: np.ndarray | None = None) -> tuple[float, int]:
    """Do two disjoint parts of the data ask for the same parameters? J: the unrestricted
    weighted Jacobian in blocks at the joint optimum, residual its rows; halves: two (rows,
    columns) index pairs, each part's data and continuity rows and the parameters' and its
    own segments' state columns. Each part's own optimum is one Gauss-Newton step from the
    joint one, with its covariance as `gauss_newton_uncertainty` gives it (row_inflation:
    over J's rows). Returns the chi-square of the two estimates' difference against the sum
    of their covariances over the parameters each part determines, and its degrees of
    freedom (0: no parameter is determined by both). For a right model and noise as the
    weights say, it follows a chi-square distribution; a model that explains each part with
    other values lies far above it."""
    P = n_params
    if P == 0 or any(len(rows) == 0 for rows, _ in halves):
        return 0.0, 0
    steps, unc = [], []
    for rows, cols in halves:
        Jh = restrict(J, rows, cols)
        r = np.asarray(residual)[rows]
        A = gram(Jh)
        steps.append(-(np.linalg.pinv(A, rcond=RCOND, hermitian=True) @ rmatvec(Jh, r))[:P])
        inflation = None if row_inflation is None else np.asarray(row_inflation)[rows]
        unc.append(gauss_newton_uncertainty(Jh, r, P, names, values, noise_known,
                                            row_inflation=inflation, linear=linear,
                                            scales=scales))
    both = unc[0].identifiable & unc[1].identifiable
    if not both.any():
        return 0.0, 0
    # The covariance holds a linear parameter in its value, a physical one in its log.
    s_lin = np.where(unc[0].linear, scales if scales is not None else 1.0, 1.0)
    d = ((steps[0] - steps[1]) * s_lin)[both]
    V = (unc[0].covariance + unc[1].covariance)[np.ix_(both, both)]
    w, U = np.linalg.eigh(0.5 * (V + V.T))
    keep = w > RCOND * max(w.max(), 1e-300)
    return float(np.sum((U[:, keep].T @ d) ** 2 / w[keep])), int(keep.sum())
