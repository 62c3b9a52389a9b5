"""The planar rover's place on its terrain read off the struts, for logs without a position.

With the chassis height and pitch measured, each strut's deflection is a function of the
forward position X alone: the wheel rides on the known terrain (docs/model.md 2). A log
without x or vx leaves X to the integrated wheel speed, which runs metres ahead once the
wheels spin out; the terrain under the wheels is a map the deflections can be matched to.

`register` finds the path X(t) that explains both deflections best among the paths whose
speed stays within bounds: dynamic programming over a grid of X (a Viterbi search), with
each deflection's constant offset searched too (the deflections are measured from a static
sag that moves with the stiffnesses the fit has yet to find). It serves as one more start
candidate per segment (each rover's identification.py); where the terrain is flat under the wheels it
carries no information and the other candidates win. docs/design/identification.md has the
story.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..signals import difference_noise, filled, local_quadratic
from ..terrain import prepare
from . import model
from .statics import static_equilibrium

# The search grid: X cells [m] and the sample interval [s] the path is resolved at.
_CELL = 0.01
_INTERVAL = 0.05
# A deflection residual counts up to this many standard deviations squared (a sample the
# model cannot place, e.g. a wheel in the air, must not drag the path).
_ROBUST_CAP = 9.0
# Residual scale per strut [m]: the noise of the deflection and of the chassis pose it is
# predicted from, times a margin, never below the floor (the search is coarse: 1 cm of X on
# a 10% slope is 1 mm of deflection).
_SCALE_FLOOR = 1e-3
_SCALE_MARGIN = 3.0
# Speed bounds: the slower wheel's rim speed with this margin (a spinning wheel overstates
# the speed, a braked one may understate it) plus a constant [m/s].
_SPEED_MARGIN = 1.2
_SPEED_SLACK = 0.3
# Offsets searched around the mean mismatch [m]: coarse, then fine.
_OFFSET_SPANS = ((0.02, 0.0025), (0.003, 0.0005))

_NEEDED = ("z", "pitch", "susp_f", "susp_r", "omega_f", "omega_r")
# Samples per compiled evaluation of the deflections.
_BLOCK = 32


def register(log, params, terrain) -> np.ndarray | None:
    """X at every sample of `log` (n,), or None where the log has a position or forward speed
    already, or lacks the channels it needs (z, pitch, both deflections and both spin rates;
    samples missing from them are read off their neighbours)."""
    cols, t = log.columns, log.t
    if "x" in cols or "vx" in cols or any(c not in cols for c in _NEEDED):
        return None
    step = max(1, int(round(_INTERVAL / float(np.median(np.diff(t))))))
    at = np.arange(0, len(t), step)
    pose = [local_quadratic(t, cols[c], at, 0.5 * _INTERVAL + 1e-9)[0] for c in ("z", "pitch")]
    arm = (local_quadratic(t, cols["arm"], at, 0.5 * _INTERVAL + 1e-9)[0] if "arm" in cols
           else np.full(at.size, float(params.psi0)))
    # The deflections as sampled, and where a sample was not taken at that instant (a strut
    # logged at a lower rate) read off its neighbours.
    measured = np.stack([filled(t, cols["susp_f"])[at], filled(t, cols["susp_r"])[at]], 1)

    radii = np.array([float(params.R_F), float(params.R_R)])
    rims = [radii[i] * local_quadratic(t, cols[f"omega_{w}"], at, _INTERVAL)[0]
            for i, w in enumerate(("f", "r"))]
    slower = np.where(np.abs(rims[0]) < np.abs(rims[1]), rims[0], rims[1])
    # Per step of the path: how far ahead and behind it may move, in cells.
    dt = np.diff(t[at])
    ahead = _SPEED_MARGIN * np.maximum(slower[1:], 0.0) + _SPEED_SLACK
    behind = _SPEED_MARGIN * np.maximum(-slower[1:], 0.0) + _SPEED_SLACK
    bounds = np.stack([-np.ceil(behind * dt / _CELL), np.ceil(ahead * dt / _CELL)], 1).astype(int)
    # The path stays within the distance the bounds allow from a start near 0.
    grid = np.arange(-1.0 - float(np.sum(behind * dt)),
                     1.0 + float(np.sum(ahead * dt)) + _CELL, _CELL)

    predicted = _deflections(params, terrain, grid, pose[0], pose[1], arm)  # (n, G, 2)
    # The deflection's noise and the chassis height's (pitch adds little over half a
    # wheelbase at these noise levels, and the floor covers it).
    noise = np.array([np.hypot(difference_noise(t, cols[f"susp_{w}"]),
                               difference_noise(t, cols["z"])) for w in ("f", "r")])
    scale = np.maximum(_SCALE_FLOOR, _SCALE_MARGIN * noise)
    valid = np.all(np.isfinite(predicted), axis=-1)
    base = (np.nanmean(np.where(valid[..., None], predicted, np.nan), axis=(0, 1))
            - np.mean(measured, axis=0))
    # Both offsets on a coarse grid (a wrong one in the rear misleads the front's search),
    # then each refined in turn.
    (span, spacing), (fine_span, fine_spacing) = _OFFSET_SPANS
    ticks = np.arange(-span, span + 0.5 * spacing, spacing)
    best = (np.inf, base)
    for a in ticks:
        trial = base + np.stack([np.full(ticks.size, a), ticks], 1)
        total = _viterbi(predicted, measured, trial, scale, valid, bounds)
        k = int(np.argmin(total.min(axis=-1)))
        if total[k].min() < best[0]:
            best = (float(total[k].min()), trial[k])
    offsets = best[1]
    ticks = np.arange(-fine_span, fine_span + 0.5 * fine_spacing, fine_spacing)
    for w in (0, 1):
        trial = np.repeat(offsets[None], ticks.size, 0)
        trial[:, w] += ticks
        total = _viterbi(predicted, measured, trial, scale, valid, bounds)
        offsets = trial[int(np.argmin(total.min(axis=-1)))]
    D = np.empty((len(at), grid.size))
    _viterbi(predicted, measured, offsets[None], scale, valid, bounds, table=D)
    path = np.zeros(len(at), int)
    path[-1] = int(np.argmin(D[-1]))
    for i in range(len(at) - 1, 0, -1):
        lo, hi = bounds[i - 1]
        k = np.arange(max(path[i] - hi, 0), min(path[i] - lo, grid.size - 1) + 1)
        path[i - 1] = k[int(np.argmin(D[i - 1, k]))]
    return np.interp(t, t[at], grid[path])


def _deflections(params, terrain, grid, z, pitch, arm):
    """Both struts' deflections at every (sample, grid X): (n, G, 2), evaluated in blocks of
    samples so that the kinematics' intermediates stay small for a long log."""
    ref = static_equilibrium(params)
    surface = prepare(terrain)
    n = len(z)
    out = np.empty((n, grid.size, 2))
    pad = (-n) % _BLOCK
    z, pitch, arm = (np.concatenate([a, np.repeat(a[-1:], pad)]) for a in (z, pitch, arm))
    X = jnp.asarray(grid)
    for k in range(0, n, _BLOCK):
        block = _block_deflections(params, ref, surface, X, jnp.asarray(z[k:k + _BLOCK]),
                                   jnp.asarray(pitch[k:k + _BLOCK]),
                                   jnp.asarray(arm[k:k + _BLOCK]))
        out[k:k + _BLOCK] = np.asarray(block)[:min(_BLOCK, n - k)]
    return out


@jax.jit
def _block_deflections(params, ref, surface, grid, z, pitch, arm):
    def one(x, zi, pi, ai):
        q = jnp.stack([x, zi, pi, ai, jnp.zeros_like(x), jnp.zeros_like(x)])
        return model.kinematics(params, ref, surface, q, jnp.zeros(6, q.dtype)).compression

    return jax.vmap(jax.vmap(one, in_axes=(0, None, None, None)),
                    in_axes=(None, 0, 0, 0))(grid, z, pitch, arm)


def _sample_costs(predicted, measured, offsets, scale, valid):
    """(K, G) robust costs of one sample at every X, for K offset pairs: predicted (G, 2),
    measured (2,), valid (G,)."""
    r = (predicted[None] - measured - offsets[:, None, :]) / scale
    c = np.sum(np.minimum(r * r, _ROBUST_CAP), axis=-1)
    return np.where(valid[None], c, 2 * _ROBUST_CAP)


def _window_min(D, lo, hi):
    """out[..., j] = min of D[..., k] over k in [j - hi, j - lo] (inf beyond the grid), in
    O(G) whatever the width (van Herk / Gil-Werman: minima within blocks of the width, from
    the left and from the right)."""
    w = hi - lo + 1
    G = D.shape[-1]
    lead = D.shape[:-1]
    a = np.concatenate([np.full(lead + (hi,), np.inf), D, np.full(lead + (-lo,), np.inf)], -1)
    a = np.concatenate([a, np.full(lead + ((-a.shape[-1]) % w,), np.inf)], -1)
    blocks = a.reshape(lead + (-1, w))
    left = np.minimum.accumulate(blocks, axis=-1).reshape(a.shape)
    right = np.minimum.accumulate(blocks[..., ::-1], axis=-1)[..., ::-1].reshape(a.shape)
    return np.minimum(right[..., :G], left[..., w - 1:w - 1 + G])


def _viterbi(predicted, measured, offsets, scale, valid, bounds, table=None):
    """The best paths' total costs (K, G) ending in each cell, for K offset pairs, a step
    from sample i-1 to i moving between bounds[i-1] cells. table (n, G): filled with the
    cumulative costs (K = 1), for the backtrack."""
    n = predicted.shape[0]
    D = _sample_costs(predicted[0], measured[0], offsets, scale, valid[0])
    if table is not None:
        table[0] = D[0]
    for i in range(1, n):
        lo, hi = bounds[i - 1]
        D = (_window_min(D, int(lo), int(hi))
             + _sample_costs(predicted[i], measured[i], offsets, scale, valid[i]))
        if table is not None:
            table[i] = D[0]
    return D
