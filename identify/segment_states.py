"""Segment initial states fitted with the parameters held: the model's own state estimate.

Every multiple-shooting segment's start state is an unknown of the fit. A guess read off
the measurements alone is poor exactly where the fit needs it good: a position with
centimetres of noise differentiates to metres per second of speed, a wheel that spins out
is nowhere near rolling, and a channel may not be logged at all. Started from such states,
even a fit at the true parameters leaves them, because the parameters are the cheapest way
to absorb a few grossly wrong segments. So before the parameters move, each segment's
states are fitted to its own samples with the parameters held: S small independent
least-squares problems (no continuity rows), each with its own Levenberg-Marquardt damping,
all segments rolled out together in the compiled programs of the fit. From several candidate
guesses per segment (identify/rovers.py: say, a wheel rolling or spinning as measured) the
one that explains the segment best is kept. The same solve refits held-out segments for
validation and restarts segments that a fit left in a wrong basin.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class StatesFit:
    states: np.ndarray  # (S, N) all segments, the fitted ones replaced
    rms: np.ndarray  # (S,) data RMS [noise std] of every segment at `states`
    iterations: int  # Jacobian evaluations


def _huber(r, k):
    if k is None:
        return r, np.ones_like(r)
    a = np.abs(r)
    s = np.sqrt(k * (2.0 * np.maximum(a, k) - k))
    big = a > k
    return np.where(big, np.sign(r) * s, r), np.where(big, k / s, 1.0)


def segment_rms(problem, theta, states) -> np.ndarray:
    """Data RMS [noise std] of each segment's counted samples."""
    r = problem.segment_residuals(theta, states)
    counted = np.maximum(problem.seg.mask.reshape(problem.S, -1).sum(1), 1)
    return np.sqrt(np.sum(r * r, axis=1) / counted)


def best_candidates(problem, theta, candidates: np.ndarray, huber_k: float | None = 3.0):
    """(S, N) the candidate start state (K, S, N) with the lowest robust cost per segment, and
    that cost; a candidate whose rollout is not finite loses."""
    costs = []
    for cand in candidates:
        r = problem.segment_residuals(theta, cand)
        p, _ = _huber(r, huber_k)
        c = 0.5 * np.sum(p * p, axis=1)
        costs.append(np.where(np.isfinite(c), c, np.inf))
    costs = np.array(costs)
    pick = np.argmin(costs, axis=0)
    return candidates[pick, np.arange(candidates.shape[1])], costs[pick, np.arange(costs.shape[1])]


def fit_segment_states(problem, theta, states, segments=None, max_iter: int = 15,
                       huber_k: float | None = None, ftol: float = 1e-6) -> StatesFit:
    """Levenberg-Marquardt on the start states of `segments` (default all), one damping per
    segment, parameters `theta` held. Each iteration is one evaluation of the fit's Jacobian
    program (all segments' state columns at once) and one of its residual program for the
    trial states; a segment's step is accepted or rejected on its own cost alone, so a
    segment far from its optimum does not hold back the others."""
    S, N = problem.S, problem.N
    states = np.array(states, dtype=float)
    active = np.zeros(S, bool)
    active[np.arange(S) if segments is None else np.asarray(segments, int)] = True
    lam = np.full(S, 1e-3)
    nu = np.full(S, 2.0)

    def evaluate(st):
        r, Js = problem.segment_blocks(theta, st)
        p, d = _huber(r, huber_k)
        return p, Js * d[..., None]

    r, J = evaluate(states)
    cost = 0.5 * np.sum(r * r, axis=1)
    evaluations = 1
    for _ in range(max_iter):
        if not active.any():
            break
        A = np.einsum("srn,srm->snm", J, J)
        g = np.einsum("srn,sr->sn", J, r)
        diag = np.einsum("snn->sn", A)
        diag = np.maximum(diag, 1e-12 * np.maximum(diag.max(axis=1, keepdims=True), 1e-300))
        # Up to a few damping increases per segment before the next Jacobian: the trial
        # rollouts are a fraction of a Jacobian's cost.
        moved = np.zeros(S, bool)
        pending = active.copy()
        for _ in range(4):
            if not pending.any():
                break
            step = np.zeros((S, N))
            idx = np.nonzero(pending)[0]
            M = A[idx] + lam[idx, None, None] * (np.eye(N)[None] * diag[idx, :, None])
            step[idx] = -np.linalg.solve(M, g[idx][..., None])[..., 0]
            trial = states + step
            r_t = problem.segment_residuals(theta, trial)
            p_t, _ = _huber(r_t, huber_k)
            cost_t = 0.5 * np.sum(p_t * p_t, axis=1)
            cost_t = np.where(np.isfinite(cost_t), cost_t, np.inf)
            predicted = -np.einsum("sn,sn->s", g, step) - 0.5 * np.einsum(
                "sn,snm,sm->s", step, A, step)
            with np.errstate(divide="ignore", invalid="ignore"):
                rho = np.where(predicted > 0, (cost - cost_t) / predicted, -1.0)
            good = pending & (rho > 0)
            tiny = pending & (predicted <= ftol * cost) & ~good
            lam[good] *= np.maximum(1.0 / 3.0, 1.0 - (2.0 * rho[good] - 1.0) ** 3)
            nu[good] = 2.0
            small = good & ((cost - cost_t) <= ftol * cost)
            states[good] = trial[good]
            cost[good] = cost_t[good]
            moved |= good
            bad = pending & ~good
            lam[bad] *= nu[bad]
            nu[bad] *= 2.0
            # Converged: no step reduces the cost noticeably, or the model promises nothing.
            active &= ~(tiny | small | (lam > 1e12))
            pending = bad & active
        if not moved.any():
            break
        r, J = evaluate(states)
        cost = 0.5 * np.sum(r * r, axis=1)
        evaluations += 1
    return StatesFit(states=states, rms=segment_rms(problem, theta, states),
                     iterations=evaluations)
