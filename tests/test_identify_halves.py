"""The verdict's agreement of two halves (identify/uncertainty.py `halves_agreement`) on a
linear multiple-shooting problem whose answer is known: eight segments, two parameters and
one start state (an offset) per segment, unit noise. For a right model the statistic follows
its chi-square distribution; when the second half's data come from other parameters it
lies far above the verdict's threshold."""

from __future__ import annotations

import numpy as np

from identify.jacobian import SegmentJacobian
from identify.uncertainty import halves_agreement
from identify.verdict import HALVES_LEVEL, chi2_quantile

S, R, P, N = 8, 40, 2, 1


def _problem(rng, shift: float):
    """Residual and Jacobian at the least-squares optimum, and the two halves."""
    t = np.linspace(0.0, 1.0, R)
    data_p = 5.0 * np.stack([np.stack([np.sin(3 * t + s), t * (1 + 0.1 * s)], -1)
                             for s in range(S)])
    data_s = np.ones((S, R, N))
    theta = np.array([0.3, -0.2])
    offsets = rng.normal(size=S)
    y = np.einsum("srp,p->sr", data_p, theta) + offsets[:, None] + rng.normal(size=(S, R))
    y[S // 2:] += shift * data_p[S // 2:, :, 0]  # the second half: theta_0 + shift
    J = SegmentJacobian(data_p, data_s, np.zeros((0, N, P)), np.zeros((0, N, N)),
                        np.zeros((0, N)), np.zeros(0, int), np.zeros(0, int))
    dense = J.dense()
    x = np.linalg.lstsq(dense, y.ravel(), rcond=None)[0]
    r = dense @ x - y.ravel()
    halves = []
    for segs in (np.arange(S // 2), np.arange(S // 2, S)):
        rows = (segs[:, None] * R + np.arange(R)).ravel()
        cols = np.concatenate([np.arange(P), P + segs])
        halves.append((rows, cols))
    return J, r, halves


def _agreement(rng, shift: float):
    J, r, halves = _problem(rng, shift)
    return halves_agreement(J, r, P, halves, ("a", "b"), np.ones(P), True)


def test_a_right_model_follows_the_chi_square_distribution():
    rng = np.random.default_rng(3)
    values = [_agreement(rng, 0.0) for _ in range(300)]
    chi2 = np.array([v[0] for v in values])
    assert all(v[1] == P for v in values)
    # Mean P (std of the mean sqrt(2 P / 300) = 0.12), and almost never above the threshold.
    assert abs(chi2.mean() - P) < 0.4, chi2.mean()
    assert np.mean(chi2 > chi2_quantile(P)) <= 3 * (1 - HALVES_LEVEL) + 0.01


def test_halves_from_other_parameters_are_told_apart():
    rng = np.random.default_rng(4)
    chi2, dof = _agreement(rng, 1.0)
    assert dof == P
    assert chi2 > 3 * chi2_quantile(P), chi2
