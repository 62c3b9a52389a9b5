"""The Jacobian of the multiple-shooting residual in its block form.

Rows: the S segments' data rows (R each, segment after segment), then N continuity rows per
link k (segment j_k's end state against segment n_k's start state). Columns: the P
parameters, then N initial states per segment. A data row sees the parameters and its own
segment's states only; a continuity row the parameters, the states of j_k (through its end
state) and those of n_k (the identity, over the continuity scale). Stored as those blocks,
J takes about (R + N) (P + N) numbers per segment instead of the dense P + N S per row:
4 MB against 107 MB on the example log (40 segments; its dense Levenberg-Marquardt steps
spent about 5 s in NumPy copying and multiplying zeros), 13 MB against 0.95 GB for a 60 s
log: the dense matrix grows with the square of a log's length.

Levenberg-Marquardt and the Gauss-Newton covariance need only J^T J and J^T r, formed here
block by block; `dense()` gives the matrix itself (for tests and the SciPy baseline).
"""

from __future__ import annotations

import numpy as np


class SegmentJacobian:
    """J in blocks: data_p (S, R, P), data_s (S, R, N); link_p (K, N, P), link_from (K, N, N)
    with respect to the states of segment link_seg[k], link_to (K, N) the diagonal with
    respect to those of segment link_next[k].

    `scale_rows` multiplies rows in place (the Huber weights); `restrict` selects rows and
    free columns as `J[np.ix_(rows, free)]` would (the blocks copied once with the rows
    left out set to zero)."""

    def __init__(self, data_p, data_s, link_p, link_from, link_to, link_seg, link_next,
                 rows=None, free=None):
        self.link_seg, self.link_next = np.asarray(link_seg), np.asarray(link_next)
        self.S, self.R, self.P = data_p.shape
        self.N = data_s.shape[2]
        self.K = link_p.shape[0]
        self.n_rows = self.S * self.R + self.K * self.N
        self.n_cols = self.P + self.N * self.S
        self.rows = None if rows is None else np.asarray(rows)
        self.free = np.arange(self.n_cols) if free is None else np.asarray(free)
        if self.rows is not None:
            # The rows left out are set to zero (a copy), not multiplied by it: a held-out
            # segment's rollout may have overflowed at a trial point far off, and NaN * 0
            # would carry its NaNs into the normal equations of the rows selected.
            kept = np.zeros(self.n_rows, bool)
            kept[self.rows] = True
            data = kept[:self.S * self.R].reshape(self.S, self.R, 1)
            link = kept[self.S * self.R:].reshape(self.K, self.N)
            data_p, data_s = np.where(data, data_p, 0.0), np.where(data, data_s, 0.0)
            link_p, link_from = (np.where(link[..., None], b, 0.0) for b in (link_p, link_from))
            link_to = np.where(link, link_to, 0.0)
        self.data_p, self.data_s = data_p, data_s
        self.link_p, self.link_from, self.link_to = link_p, link_from, link_to

    @property
    def shape(self):
        return (self.n_rows if self.rows is None else len(self.rows), len(self.free))

    def scale_rows(self, d):
        """Multiply row i by d[i] (every row: before any restriction), in place."""
        if self.rows is not None or len(self.free) != self.n_cols:
            raise ValueError("scale_rows applies to the unrestricted Jacobian")
        n_data = self.S * self.R
        dd = d[:n_data].reshape(self.S, self.R, 1)
        self.data_p *= dd
        self.data_s *= dd
        dl = d[n_data:].reshape(self.K, self.N)
        self.link_p *= dl[..., None]
        self.link_from *= dl[..., None]
        self.link_to *= dl
        return self

    def restrict(self, rows, free):
        """The rows `rows` (None: all) and columns `free` of this J."""
        if self.rows is not None or len(self.free) != self.n_cols:
            raise ValueError("restrict applies to the unrestricted Jacobian")
        return SegmentJacobian(self.data_p, self.data_s, self.link_p, self.link_from,
                               self.link_to, self.link_seg, self.link_next, rows, free)

    def _full_rows(self, r):
        if self.rows is None:
            return np.asarray(r, dtype=float)
        out = np.zeros(self.n_rows)
        out[self.rows] = r
        return out

    def gram(self) -> np.ndarray:
        """J^T J over the selected rows and free columns."""
        S, P, N = self.S, self.P, self.N
        # The rows left out are zero in the blocks (the constructor), so every row counts.
        dp, ds = self.data_p, self.data_s
        lp, lf, lt = self.link_p, self.link_from, self.link_to
        A = np.zeros((self.n_cols, self.n_cols))
        A[:P, :P] = np.einsum("srp,srq->pq", dp, dp) + np.einsum("knp,knq->pq", lp, lp)
        ps = np.einsum("srp,srn->spn", dp, ds)  # (S, P, N)
        ss = np.einsum("srn,srm->snm", ds, ds)  # (S, N, N)
        for k, (j, n) in enumerate(zip(self.link_seg, self.link_next)):
            ps[j] += lp[k].T @ lf[k]
            ps[n] += lp[k].T * lt[k]
            ss[j] += lf[k].T @ lf[k]
            ss[n] += np.diag(lt[k] * lt[k])
            cross = lf[k].T * lt[k]  # (N over j) x (N over n)
            cj, cn = P + N * j, P + N * n
            A[cj:cj + N, cn:cn + N] += cross
            A[cn:cn + N, cj:cj + N] += cross.T
        for j in range(S):
            c = P + N * j
            A[:P, c:c + N] = ps[j]
            A[c:c + N, :P] = ps[j].T
            A[c:c + N, c:c + N] += ss[j]
        return A[np.ix_(self.free, self.free)]

    def rmatvec(self, r) -> np.ndarray:
        """J^T r for r over the selected rows."""
        S, R, P, N = self.S, self.R, self.P, self.N
        rf = self._full_rows(r)
        rd, rl = rf[:S * R].reshape(S, R), rf[S * R:].reshape(self.K, N)
        g = np.zeros(self.n_cols)
        g[:P] = np.einsum("srp,sr->p", self.data_p, rd) + np.einsum("knp,kn->p", self.link_p, rl)
        gs = np.einsum("srn,sr->sn", self.data_s, rd)
        np.add.at(gs, self.link_seg, np.einsum("knm,kn->km", self.link_from, rl))
        np.add.at(gs, self.link_next, self.link_to * rl)
        g[P:] = gs.ravel()
        return g[self.free]

    def dense(self) -> np.ndarray:
        """The matrix itself (selected rows and free columns)."""
        S, R, P, N = self.S, self.R, self.P, self.N
        J = np.zeros((self.n_rows, self.n_cols))
        n_data = S * R
        J[:n_data, :P] = self.data_p.reshape(n_data, P)
        for j in range(S):
            J[j * R:(j + 1) * R, P + N * j:P + N * (j + 1)] = self.data_s[j]
        for k, (j, n) in enumerate(zip(self.link_seg, self.link_next)):
            rows = slice(n_data + N * k, n_data + N * (k + 1))
            J[rows, :P] = self.link_p[k]
            J[rows, P + N * j:P + N * (j + 1)] = self.link_from[k]
            J[rows, P + N * n:P + N * (n + 1)] += np.diag(self.link_to[k])
        rows = slice(None) if self.rows is None else self.rows
        return J[rows][:, self.free]


def restrict(J, rows, free):
    """Rows `rows` (None: all) and columns `free` of a dense J (copied once) or of a block J
    (not copied)."""
    if isinstance(J, SegmentJacobian):
        return J.restrict(rows, free)
    return J[:, free] if rows is None else J[np.ix_(rows, free)]


def scale_rows(J, d):
    """J with row i multiplied by d[i], in place, dense or in blocks."""
    if isinstance(J, SegmentJacobian):
        return J.scale_rows(d)
    J *= d[:, None]
    return J


def scaled_rows(J, d):
    """A copy of J (dense or in blocks, restricted or not) with its row i multiplied by d[i],
    d over J's own rows."""
    if not isinstance(J, SegmentJacobian):
        return J * np.asarray(d)[:, None]
    full = np.ones(J.n_rows)
    full[slice(None) if J.rows is None else J.rows] = d
    n_data = J.S * J.R
    dd = full[:n_data].reshape(J.S, J.R, 1)
    dl = full[n_data:].reshape(J.K, J.N)
    return SegmentJacobian(J.data_p * dd, J.data_s * dd, J.link_p * dl[..., None],
                           J.link_from * dl[..., None], J.link_to * dl, J.link_seg,
                           J.link_next, J.rows, J.free)


def gram(J) -> np.ndarray:
    """J^T J of a dense or a block Jacobian."""
    return J.gram() if isinstance(J, SegmentJacobian) else J.T @ J


def rmatvec(J, r) -> np.ndarray:
    """J^T r of a dense or a block Jacobian."""
    return J.rmatvec(r) if isinstance(J, SegmentJacobian) else J.T @ r
