"""The model-free pieces of identification: smoothing, noise levels read off the samples,
residual autocorrelation, and the verdict's rules."""

from __future__ import annotations

import numpy as np

from rover_jax.signals import (autocorrelation, difference_noise,
                              integrated_autocorrelation_time, local_quadratic)
from identify.verdict import judge


def test_local_quadratic_slope_beats_neighbour_differences():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 4.0, 0.01)
    x = 0.3 * t ** 2 + np.sin(3 * t) * 0.05
    v = 0.6 * t + 0.15 * np.cos(3 * t)
    noisy = x + 0.01 * rng.standard_normal(t.size)
    at = np.arange(20, 380, 7)
    value, slope = local_quadratic(t, noisy, at, 0.15)
    naive = np.gradient(noisy, t)[at]
    err = np.sqrt(np.mean((slope - v[at]) ** 2))
    assert err < 0.08, err
    assert err < 0.1 * np.sqrt(np.mean((naive - v[at]) ** 2))
    assert np.sqrt(np.mean((value - x[at]) ** 2)) < 0.006


def test_local_quadratic_skips_missing_samples():
    t = np.arange(0.0, 1.0, 0.01)
    y = 2.0 * t + 1.0
    y[40:60:2] = np.nan
    value, slope = local_quadratic(t, y, np.array([50]), 0.1)
    assert abs(value[0] - 2.0) < 1e-9 and abs(slope[0] - 2.0) < 1e-9


def test_difference_noise_reads_white_noise_under_a_signal_with_a_jump():
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 10.0, 0.01)
    signal = 5.0 * np.sin(0.7 * t) + np.where(t > 5.0, 30.0, 0.0)  # a wheel breaking loose
    for s in (0.02, 0.5):
        est = difference_noise(t, signal + s * rng.standard_normal(t.size))
        assert abs(est / s - 1.0) < 0.08, (s, est)


def test_difference_noise_takes_uneven_sampling():
    rng = np.random.default_rng(2)
    t = np.cumsum(rng.uniform(0.005, 0.015, 2000))
    est = difference_noise(t, np.sin(t) + 0.1 * rng.standard_normal(t.size))
    assert abs(est / 0.1 - 1.0) < 0.15, est


def test_autocorrelation_time_of_ar1_residuals():
    rng = np.random.default_rng(3)
    phi = 0.7
    e = rng.standard_normal((40, 500))
    r = np.zeros_like(e)
    for k in range(1, e.shape[1]):
        r[:, k] = phi * r[:, k - 1] + e[:, k]
    rho = autocorrelation(r[:, 50:], np.ones_like(r[:, 50:], bool), 40)
    assert abs(rho[1] - phi) < 0.03
    tau = integrated_autocorrelation_time(rho)
    assert abs(tau / ((1 + phi) / (1 - phi)) - 1.0) < 0.15, tau
    white = autocorrelation(e, np.ones_like(e, bool), 40)
    assert integrated_autocorrelation_time(white) < 1.2


def _verdict(rms, noise_known=True, lag1=None, seg_rms=None, val=None, conv=True, bound=()):
    S = 10
    return judge(channels=("a", "b"), rms=rms, noise_level={"a": 1.0, "b": 2.0},
                 noise_known=noise_known, lag1=lag1 or {"a": 0.0, "b": 0.0},
                 tau={"a": 1.0, "b": 1.0},
                 segment_rms=np.ones(S) if seg_rms is None else seg_rms,
                 segment_times=np.stack([np.arange(S) * 0.5, np.arange(S) * 0.5 + 0.5], 1),
                 training=np.ones(S, bool), validation_rms=val or {},
                 optimiser_converged=conv, optimiser_message="max iterations",
                 at_bound=list(bound))


def test_verdict_rules():
    ok = _verdict({"a": 1.02, "b": 2.1})
    assert ok.adequate and ok.converged and not ok.warnings
    high = _verdict({"a": 1.4, "b": 2.0})
    assert not high.adequate and high.converged and "a: residual RMS" in high.warnings[0]
    # Against a level read off the samples the margin is wider.
    assert _verdict({"a": 1.4, "b": 2.0}, noise_known=False).adequate
    far = _verdict({"a": 3.5, "b": 2.0})
    assert not far.converged and not far.adequate
    coloured = _verdict({"a": 1.0, "b": 2.0}, lag1={"a": 0.8, "b": 0.0})
    assert coloured.adequate and "correlated in time" in coloured.warnings[0]
    segs = np.ones(10)
    segs[3] = 8.0
    one_bad = _verdict({"a": 1.0, "b": 2.0}, seg_rms=segs)
    assert not one_bad.adequate and "1.50-2.00 s" in one_bad.warnings[0]
    holdout = _verdict({"a": 1.0, "b": 2.0}, val={"a": 2.0, "b": 2.1})
    assert not holdout.adequate
    stuck = _verdict({"a": 1.0, "b": 2.0}, bound=("C_x",))
    assert not stuck.converged and not stuck.adequate
    assert not _verdict({"a": 1.0, "b": 2.0}, conv=False).converged
