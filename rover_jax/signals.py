"""Model-free views of a measured channel: local polynomial smoothing, a noise level from the
samples alone, and the autocorrelation of residuals.

These serve the fit where it must not trust the model yet (first guesses of the segment
states) or must judge the model (is the residual at the noise level, is it white?).
"""

from __future__ import annotations

import numpy as np

# Normal-consistent scale of the median absolute deviation.
_MAD_TO_STD = 1.4826


def local_quadratic(t: np.ndarray, y: np.ndarray, at: np.ndarray, half_width: float):
    """Value and slope at the sample indices `at` of a least-squares quadratic in time over
    the finite samples within +-half_width [s] (a Savitzky-Golay filter that takes uneven
    sampling and missing samples). Where a window has fewer than four samples the nearest
    sample's value and a zero slope are returned.

    Noise on the slope falls as n^-1.5 with the n samples of the window: the slope at 100 Hz
    of a position with 1 cm of noise is 1.4 m/s off by differences of neighbours, 0.04 m/s
    off over +-0.15 s.
    """
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    ok = np.isfinite(y)
    value = np.zeros(len(at))
    slope = np.zeros(len(at))
    for k, i in enumerate(np.asarray(at, int)):
        w = ok & (np.abs(t - t[i]) <= half_width)
        if np.count_nonzero(w) < 4:
            near = np.nonzero(ok)[0]
            value[k] = y[near[np.argmin(np.abs(t[near] - t[i]))]] if near.size else 0.0
            continue
        tau = t[w] - t[i]
        A = np.stack([np.ones_like(tau), tau, tau * tau], 1)
        c, *_ = np.linalg.lstsq(A, y[w], rcond=None)
        value[k], slope[k] = c[0], c[1]
    return value, slope


def filled(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """y with its missing samples (NaN) linearly interpolated in time from the samples taken
    (held at the ends): for guesses that need a value at every sample."""
    y = np.asarray(y, float)
    ok = np.isfinite(y)
    if ok.all() or not ok.any():
        return y
    return np.interp(np.asarray(t, float), np.asarray(t, float)[ok], y[ok])


def difference_noise(t: np.ndarray, y: np.ndarray) -> float:
    """Noise std of a channel from its samples alone: the median absolute second difference
    of neighbouring samples over sqrt(6) (white noise of std s gives second differences of
    std s sqrt(6); a signal smooth on the sample scale adds little, and the median ignores
    the few samples where it does not, a wheel that breaks loose, say).

    It reads only the part of the noise that changes from sample to sample: noise correlated
    over many samples (drift, a low-pass sensor) is underestimated, and a fit judged against
    it is then called inadequate, which is what such residuals deserve unless the log states
    its noise levels.
    """
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    ok = np.isfinite(y)
    t, y = t[ok], y[ok]
    if len(y) < 5:
        return 0.0
    # Second divided difference scaled back to the uniform-grid form, so uneven sampling does
    # not read as noise.
    h1, h2 = np.diff(t)[:-1], np.diff(t)[1:]
    d2 = 2.0 * ((y[2:] - y[1:-1]) / h2 - (y[1:-1] - y[:-2]) / h1) / (h1 + h2) * (0.5 * (h1 + h2)) ** 2
    return float(_MAD_TO_STD * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0))


def autocorrelation(r: np.ndarray, mask: np.ndarray, max_lag: int) -> np.ndarray:
    """Autocorrelation at lags 0..max_lag of residual series r (S, L) counted where mask
    (S, L) is true, pooled over the S series (pairs never straddle two series or a missing
    sample)."""
    r = np.where(mask, r, 0.0)
    m = mask.astype(float)
    var = np.sum(r * r) / max(np.sum(m), 1.0)
    out = np.ones(max_lag + 1)
    if var <= 0:
        out[1:] = 0.0
        return out
    for k in range(1, max_lag + 1):
        if k >= r.shape[1]:
            out[k:] = 0.0
            break
        pairs = m[:, k:] * m[:, :-k]
        n = np.sum(pairs)
        out[k] = np.sum(r[:, k:] * r[:, :-k] * pairs) / max(n, 1.0) / var if n else 0.0
    return out


def integrated_autocorrelation_time(rho: np.ndarray) -> float:
    """tau = 1 + 2 sum_k rho_k over the initial positive sequence of pair sums (Geyer): the
    factor by which correlated residuals inflate the variance of a mean, so n samples carry
    the information of n / tau independent ones. At least 1: a negatively correlated
    residual is not taken as more informative than white noise."""
    tau = 1.0
    for k in range(1, len(rho) - 1, 2):
        pair = rho[k] + rho[k + 1]
        if pair <= 0:
            break
        tau += 2.0 * pair
    return max(tau, 1.0)
