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
guesses per segment (the rover's `identification`: say, a wheel rolling or spinning as measured) the
one that explains the segment best is kept. The same solve refits held-out segments for
validation and restarts segments that a fit left in a wrong basin.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .solvers import huber_residuals

# The shifts `shift_unmeasured` tries along an unmeasured position: a grid of this step over
# +-(floor + rate * distance from the log's origin) [m], the carry's drift growing with the
# distance rolled.
_SHIFT_STEP = 0.02
_SHIFT_FLOOR = 0.1
_SHIFT_RATE = 0.1
_SHIFT_STARTS = 3


@dataclasses.dataclass
class StatesFit:
    states: np.ndarray  # (S, N) all segments, the fitted ones replaced
    rms: np.ndarray  # (S,) data RMS [noise std] of every segment at `states`
    iterations: int  # Jacobian evaluations


def segment_rms(problem, theta, states) -> np.ndarray:
    """Data RMS [noise std] of each segment's counted samples."""
    r = problem.segment_residuals(theta, states)
    return _rms(problem, r, np.arange(problem.S))


def candidate_costs(problem, theta, candidates: np.ndarray, huber_k: float | None = 3.0):
    """(K, S) robust cost of every candidate start state (K, S, N) of every segment; inf where
    a rollout is not finite. One primal rollout of all segments per candidate."""
    costs = []
    for cand in candidates:
        p, _ = huber_residuals(problem.segment_residuals(theta, cand), huber_k)
        c = 0.5 * np.sum(p * p, axis=1)
        costs.append(np.where(np.isfinite(c), c, np.inf))
    return np.array(costs)


def _counted(problem, slots):
    """Counted samples of segments `slots` (at least one)."""
    return np.maximum(problem.seg.mask.reshape(problem.S, -1).sum(1), 1)[slots]


def _rms(problem, r, slots):
    return np.sqrt(np.sum(r * r, axis=1) / _counted(problem, slots))


def fit_segment_states(problem, theta, states, segments=None, max_iter: int = 15,
                       huber_k: float | None = None, candidates: np.ndarray | None = None,
                       ftol: float = 1e-6, held: np.ndarray | None = None) -> StatesFit:
    """The start states of `segments` (default all) fitted with the parameters `theta` held,
    from `states` or, given `candidates` (K, S, N), from every candidate side by side (a
    multi-start in the compiled programs' slots), keeping per segment the fitted start with
    the lowest data RMS. held (S, N): the components kept at their start values (default
    the problem's). Returns all segments' states, the fitted ones replaced."""
    S = problem.S
    states = np.array(states, dtype=float)
    segs = np.arange(S) if segments is None else np.asarray(segments, int)
    if candidates is None:
        slots, starts = segs, states[segs]
    else:
        K = candidates.shape[0]
        slots = np.tile(segs, K)
        starts = candidates[:, segs].reshape(K * len(segs), -1)
    fitted, rms, evaluations = solve_slots(problem, theta, starts, slots, max_iter, huber_k,
                                           ftol, held)
    rms_all = np.full(S, np.nan)
    for m, s in enumerate(slots):
        if not rms[m] >= rms_all[s]:  # also where rms_all is still NaN
            rms_all[s] = rms[m]
            states[s] = fitted[m]
    if segments is None:
        rms_out = segment_rms(problem, theta, states)
    else:  # NaN for the segments not fitted
        rms_out = np.full(S, np.nan)
        rms_out[segs] = rms_all[segs]
    return StatesFit(states=states, rms=rms_out, iterations=evaluations)


def solve_slots(problem, theta, starts, slots, max_iter: int = 15,
                huber_k: float | None = None, ftol: float = 1e-6,
                held: np.ndarray | None = None):
    """Levenberg-Marquardt on M start states (M, N) of segments `slots` (M,), one damping
    per slot, parameters `theta` held. Each iteration is one evaluation of the fit's
    Jacobian program per S slots and one of its residual program for the trial states; a
    slot's step is accepted or rejected on its own cost alone, so a start far from its
    optimum does not hold back the others. Returns the fitted starts, their data RMS [noise
    std] and the number of Jacobian evaluations. held (S, N): as in `fit_segment_states`."""
    slots = np.asarray(slots, int)
    states = np.array(starts, dtype=float)
    M, N = states.shape
    active = np.ones(M, bool)
    lam = np.full(M, 1e-3)
    nu = np.full(M, 2.0)

    def evaluate(st):
        r, Js = problem.slot_residuals(theta, st, slots, jacobian=True)
        p, d = huber_residuals(r, huber_k)
        return p, Js * d[..., None]

    def cost_of(st):
        p, _ = huber_residuals(problem.slot_residuals(theta, st, slots), huber_k)
        c = 0.5 * np.sum(p * p, axis=1)
        return np.where(np.isfinite(c), c, np.inf)

    # A held component keeps its start value: its column is taken out.
    free = ~(problem.held if held is None else held)[slots]
    holding = not free.all()
    r, J = evaluate(states)
    cost = 0.5 * np.sum(r * r, axis=1)
    evaluations = 1
    for _ in range(max_iter):
        if not active.any():
            break
        if holding:
            J = J * free[:, None, :]
        A = np.einsum("srn,srm->snm", J, J) + np.eye(N)[None] * ~free[:, :, None]
        g = np.einsum("srn,sr->sn", J, r)
        diag = np.einsum("snn->sn", A)
        diag = np.maximum(diag, 1e-12 * np.maximum(diag.max(axis=1, keepdims=True), 1e-300))
        # Up to a few damping increases per slot before the next Jacobian: the trial
        # rollouts are a fraction of a Jacobian's cost.
        moved = np.zeros(M, bool)
        pending = active.copy()
        for _ in range(4):
            if not pending.any():
                break
            step = np.zeros((M, N))
            idx = np.nonzero(pending)[0]
            Mx = A[idx] + lam[idx, None, None] * (np.eye(N)[None] * diag[idx, :, None])
            step[idx] = -np.linalg.solve(Mx, g[idx][..., None])[..., 0]
            trial = states + step
            cost_t = cost_of(trial)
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
    r = problem.slot_residuals(theta, states, slots)
    rms = _rms(problem, r, slots)
    return states, np.where(np.isfinite(rms), rms, np.inf), evaluations


def initial_states(problem, theta, candidates: np.ndarray, segments=None, max_iter: int = 15,
                   huber_k: float | None = 3.0, restart_rms: float = 2.0,
                   states: np.ndarray | None = None, starts: int = 3) -> StatesFit:
    """Start states of `segments` (default all) with the parameters held: the best of the
    candidate guesses (K, S, N) by robust cost, fitted; a segment still above `restart_rms`
    [noise std] then from its `starts` best candidates side by side, the best fit kept.
    `states` (S, N): the other segments' states (default the first candidate)."""
    S = problem.S
    segs = np.arange(S) if segments is None else np.asarray(segments, int)
    costs = candidate_costs(problem, theta, candidates, huber_k)  # (K, S)
    order = np.argsort(costs, axis=0)
    start = np.array(candidates[0] if states is None else states, dtype=float)
    start[segs] = candidates[order[0, segs], segs]
    fit = fit_segment_states(problem, theta, start, segs, max_iter, huber_k)
    bad = segs[fit.rms[segs] > restart_rms]
    evaluations = fit.iterations
    if bad.size and candidates.shape[0] > 1:
        n = min(starts, candidates.shape[0])
        ranked = np.stack([candidates[order[k], np.arange(S)] for k in range(n)])  # (n, S, N)
        multi = fit_segment_states(problem, theta, fit.states, bad, max_iter, huber_k,
                                   candidates=ranked)
        evaluations += multi.iterations
        better = bad[multi.rms[bad] < fit.rms[bad]]
        fit.states[better] = multi.states[better]
        fit.rms[better] = multi.rms[better]
    return StatesFit(states=fit.states, rms=fit.rms, iterations=evaluations)


def chain_from_previous(problem, theta, states, rms, segments, threshold: float,
                        max_iter: int = 10, huber_k: float | None = None,
                        accept: float = np.inf):
    """Each of `segments` (in time order) still above `threshold` [noise std] refitted once
    more, started at the end state the model `theta` carries the segment before it (of the
    same log) to. Its place on the terrain and its wheels' spin then come from the model
    rolled on from a segment that fits, not from the measurements alone: what a log without
    a position needs after a stretch the guesses cannot place. A chained start is kept where
    it fits better; given a finite `accept` [noise std], only below it and only after a
    segment below it (a carry from a segment the model does not explain is no guide).
    Returns the states, their RMS (both updated where a chained start is kept), the number
    of Jacobian evaluations and the segments changed. The end states are rolled out again
    only after a change."""
    states = np.array(states, dtype=float)
    rms = np.array(rms, dtype=float)
    log_index = problem.seg.log_index
    end, evaluations, changed = None, 0, []
    for v in sorted(int(s) for s in segments):
        prev = v - 1
        if prev < 0 or log_index[prev] != log_index[v] or not rms[v] > threshold:
            continue
        if np.isfinite(accept) and not rms[prev] <= accept:
            continue
        if end is None:
            end = problem.predictions(theta, states)[1]
        trial = states.copy()
        trial[v] = np.where(problem.held[v], states[v], end[prev])
        out = fit_segment_states(problem, theta, trial, [v], max_iter, huber_k)
        evaluations += out.iterations
        if out.rms[v] < min(rms[v], accept):
            states[v], rms[v] = out.states[v], out.rms[v]
            changed.append(v)
            end = None
    return states, rms, evaluations, changed


def carried_states(problem, theta, states, segments, carried, max_iter: int = 10):
    """Each of `segments` (in time order) refitted with its `carried` (S, N) components held
    at the end state the model `theta` carries the segment before it (of the same log) to,
    the other components started there and at `states`, the better fit kept. For what the
    log does not measure, the model rolled on from the segments before is the only
    estimate, and a solve left free to move it could slide it to wherever the samples fit
    best (docs/design/identification.md). Returns the states, their data RMS [noise std]
    (NaN for the segments not fitted) and the number of Jacobian evaluations."""
    states = np.array(states, dtype=float)
    rms = np.full(problem.S, np.nan)
    log_index = problem.seg.log_index
    held = problem.held | carried
    evaluations = 0
    for v in sorted(int(s) for s in segments):
        prev = v - 1
        if prev < 0 or log_index[prev] != log_index[v]:
            continue
        end = problem.predictions(theta, states)[1][prev]
        candidates = np.stack([states, states])
        candidates[0, v] = end
        candidates[1, v] = np.where(carried[v], end, states[v])
        out = fit_segment_states(problem, theta, states, [v], max_iter, candidates=candidates,
                                 held=held)
        evaluations += out.iterations
        states[v], rms[v] = out.states[v], out.rms[v]
    return states, rms, evaluations


def shift_unmeasured(problem, theta, states, rms, segments, unmeasured, threshold: float,
                     max_iter: int = 8, huber_k: float | None = None, tries: int = 3):
    """In each log, from the first of `segments` (in time order) still above `threshold`
    [noise std] on: that segment and every later one of its log shifted together along its
    `unmeasured` (S, N) components by the shift of a grid whose rollouts fit those segments
    best (robust cost; the few best local minima of the grid, each), then refitted
    states-only; the best refit kept where it lowers their total data cost. Then the same
    from the next segment still above the threshold, up to `tries` times per log.

    A log without a position places its segments on the terrain by the model rolled on from
    its start; where that carry went wrong (a spin-out the parameters do not yet reproduce)
    every later segment sits in a wrong match of its struts to the terrain, a bump's length
    away, which neither a solve nor the restart from the segment before can leave
    (docs/design/identification.md). Returns the states, their RMS, the number of Jacobian
    evaluations and the segments changed."""
    states = np.array(states, dtype=float)
    rms = np.array(rms, dtype=float)
    log_index = problem.seg.log_index
    segments = np.array(sorted(int(s) for s in segments))
    shiftable = unmeasured & ~problem.held
    evaluations, changed = 0, []
    for li in np.unique(log_index[segments]):
        mine = segments[log_index[segments] == li]
        done = 0
        k = 0
        while done < tries:
            bad = mine[(mine >= k) & (rms[mine] > threshold) & shiftable[mine].any(axis=1)]
            if not bad.size:
                break
            k = int(bad[0])
            run = mine[mine >= k]
            done += 1
            travelled = float(np.max(np.abs(states[run][shiftable[run]])))
            span = _SHIFT_FLOOR + _SHIFT_RATE * travelled
            n = int(np.ceil(span / _SHIFT_STEP))
            grid = span / n * np.arange(-n, n + 1)
            candidates = np.repeat(states[None], grid.size, axis=0)
            candidates[:, run] += grid[:, None, None] * shiftable[run][None]
            cost = candidate_costs(problem, theta, candidates, huber_k)[:, run].sum(axis=1)
            # The grid's rollouts keep the other states, so the cost only ranks the shifts:
            # the lowest few local minima are refitted (side by side), the no-shift left out.
            padded = np.r_[np.inf, cost, np.inf]
            minima = np.nonzero((cost <= padded[:-2]) & (cost <= padded[2:])
                                & np.isfinite(cost))[0]
            minima = minima[minima != n]
            minima = minima[np.argsort(cost[minima])][:_SHIFT_STARTS]
            if not minima.size:
                k += 1
                continue
            starts = candidates[minima][:, run].reshape(-1, states.shape[1])
            fitted, fitted_rms, n_eval = solve_slots(problem, theta, starts,
                                                     np.tile(run, minima.size), max_iter,
                                                     huber_k)
            evaluations += n_eval
            # The run moves as one, from the shift that fits it best: it is the chain's
            # place that was wrong, and a run half shifted breaks its links.
            counted = _counted(problem, run)
            totals = (counted * fitted_rms.reshape(minima.size, run.size) ** 2).sum(axis=1)
            best = int(np.argmin(totals))
            if totals[best] < np.sum(counted * rms[run] ** 2):
                states[run] = fitted.reshape(minima.size, run.size, -1)[best]
                rms[run] = fitted_rms.reshape(minima.size, run.size)[best]
                changed += run.tolist()
            k += 1
    return states, rms, evaluations, sorted(set(changed))
