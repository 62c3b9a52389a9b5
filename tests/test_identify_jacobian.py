"""The block form of the multiple-shooting Jacobian (identify/jacobian.py) against its dense
matrix: the normal equations Levenberg-Marquardt and the covariance are formed from."""

import numpy as np

from identify.jacobian import SegmentJacobian, gram, rmatvec, scale_rows
from identify.solvers import levenberg_marquardt


def _blocks(rng, S=5, R=7, P=3, N=4, links=((0, 1), (1, 2), (3, 4), (2, 4))):
    seg, nxt = np.array(links).T
    K = len(links)
    return SegmentJacobian(rng.normal(size=(S, R, P)), rng.normal(size=(S, R, N)),
                           rng.normal(size=(K, N, P)), rng.normal(size=(K, N, N)),
                           rng.uniform(0.5, 2.0, size=(K, N)), seg, nxt)


def _dense_reference(J):
    """The dense matrix written row by row from the blocks' definition."""
    S, R, P, N = J.S, J.R, J.P, J.N
    D = np.zeros((J.n_rows, J.n_cols))
    for s in range(S):
        for i in range(R):
            D[s * R + i, :P] = J.data_p[s, i]
            D[s * R + i, P + N * s:P + N * (s + 1)] = J.data_s[s, i]
    for k, (j, n) in enumerate(zip(J.link_seg, J.link_next)):
        for i in range(N):
            row = S * R + N * k + i
            D[row, :P] = J.link_p[k, i]
            D[row, P + N * j:P + N * (j + 1)] = J.link_from[k, i]
            D[row, P + N * n + i] += J.link_to[k, i]
    return D


def test_normal_equations_equal_the_dense_ones_after_scaling_and_restriction():
    rng = np.random.default_rng(3)
    J = _blocks(rng)
    D = _dense_reference(J)
    np.testing.assert_array_equal(J.dense(), D)
    d = rng.uniform(0.1, 1.0, size=J.n_rows)
    assert scale_rows(J, d) is J
    D = scale_rows(D, d)
    rows = np.sort(rng.choice(J.n_rows, size=J.n_rows - 9, replace=False))
    free = np.sort(rng.choice(J.n_cols, size=J.n_cols - 5, replace=False))
    Jr, Dr = J.restrict(rows, free), D[np.ix_(rows, free)]
    assert Jr.shape == Dr.shape
    r = rng.normal(size=len(rows))
    scale = np.abs(Dr.T @ Dr).max()
    assert np.abs(gram(Jr) - Dr.T @ Dr).max() <= 1e-13 * scale
    assert np.abs(rmatvec(Jr, r) - Dr.T @ r).max() <= 1e-13 * np.abs(Dr.T @ r).max()
    np.testing.assert_array_equal(Jr.dense(), Dr)
    # Unrestricted: every row and column.
    J2 = _blocks(np.random.default_rng(4))
    D2 = _dense_reference(J2)
    assert np.abs(J2.gram() - D2.T @ D2).max() <= 1e-13 * np.abs(D2.T @ D2).max()


def test_rows_left_out_do_not_reach_the_normal_equations_even_when_not_finite():
    """A held-out segment's rollout that overflowed (NaN, inf in its rows) leaves J^T J and
    J^T r of the selected rows what they are without it."""
    rng = np.random.default_rng(5)
    J = _blocks(rng)
    D = _dense_reference(J)
    J.data_p[4, 2:] = np.nan  # segment 4's data rows, and the link out of it
    J.data_s[4, 3] = np.inf
    J.link_from[3, 1] = np.nan
    out = set(range(4 * J.R, 5 * J.R)) | set(range(J.S * J.R + 3 * J.N, J.S * J.R + 4 * J.N))
    rows = np.array([i for i in range(J.n_rows) if i not in out])
    free = np.arange(J.n_cols)
    Jr, Dr = J.restrict(rows, free), D[np.ix_(rows, free)]
    r = rng.normal(size=len(rows))
    assert np.all(np.isfinite(gram(Jr)))
    assert np.abs(gram(Jr) - Dr.T @ Dr).max() <= 1e-13 * np.abs(Dr.T @ Dr).max()
    assert np.abs(rmatvec(Jr, r) - Dr.T @ r).max() <= 1e-13 * np.abs(Dr.T @ r).max()


def test_levenberg_marquardt_takes_the_same_steps_with_blocks_as_dense():
    # A linear least-squares problem r(x) = J x - b with a block J: both forms of J reach
    # the same solution, the least-squares one on the selected rows and free columns.
    rng = np.random.default_rng(5)
    J = _blocks(rng)
    D = J.dense()
    b = rng.normal(size=J.n_rows)
    rows = np.arange(J.n_rows - 6)
    free = np.arange(J.n_cols - J.N)  # the last segment's states held at zero
    x0 = np.zeros(J.n_cols)
    res = lambda x: D @ x - b
    blocks = levenberg_marquardt(lambda x: (res(x), J), res, x0, free, rows, max_iter=20)
    dense = levenberg_marquardt(lambda x: (res(x), D), res, x0, free, rows, max_iter=20)
    exact = np.linalg.lstsq(D[np.ix_(rows, free)], b[rows], rcond=None)[0]
    np.testing.assert_allclose(blocks.x[free], dense.x[free], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(blocks.x[free], exact, rtol=1e-6, atol=1e-9)
    assert np.all(blocks.x[J.n_cols - J.N:] == 0.0)
