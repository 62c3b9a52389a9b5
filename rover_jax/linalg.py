"""Small linear algebra written out term by term: the entries of small arrays, products,
sums, and the 3x3 and 4x4 solves of both rovers' steps and controllers.

Under vmap XLA's CPU backend runs a batched tiny matmul, reduction or LAPACK call as a kernel
of its own, where the same terms written out fuse with their neighbours
(docs/design/performance.md); these helpers are that writing-out, in one place.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def unstack(x, axis: int = 0):
    """The entries of x along axis, as a list (jnp.split, then squeeze). Unlike indexing
    x[i] one entry at a time, whose reverse mode pads every entry's cotangent to x's full
    shape and adds the pads up, split transposes to one concatenate."""
    n = x.shape[axis]
    return [jnp.squeeze(p, axis) for p in jnp.split(x, n, axis=axis)]


def entries(A):
    """The entries of a matrix A (last two axes) as nested lists of scalars, A[i][j], by one
    split (see `unstack`)."""
    n, m = A.shape[-2:]
    flat = unstack(A.reshape(A.shape[:-2] + (n * m,)), -1)
    return [flat[i * m:(i + 1) * m] for i in range(n)]


def matvec(A, x):
    """A @ x written out term by term: under vmap XLA's CPU backend turns a batch of tiny
    matrix products into batched dot calls that do not fuse with their neighbours (the mass
    matrix's einsum alone took 11% of a step); elementwise terms fuse."""
    return sum(a * xj for a, xj in zip(unstack(A, -1), unstack(x)))


def vecmat(x, A):
    """x @ A written out term by term (see `matvec`)."""
    return sum(xi * a for xi, a in zip(unstack(x), unstack(A)))


def small_sum(x, axis: int = 0):
    """Sum over a short axis written out term by term: under vmap XLA's CPU backend hands
    every reduction to a YNNPACK kernel, which took 20-36 us to add the two wheels' terms of
    a batch of 2048 rovers, where the same add fused with its neighbours takes about 2 us
    (nine such sums were 11% of an open-loop step)."""
    parts = unstack(x, axis)
    return sum(parts[1:], parts[0])


def small_matmul(A, B):
    """A @ B for small matrices or vectors, written out term by term (see `matvec`): under
    vmap one batched 3x4 by 4x4 product ran at 0.8 us a rover, 18% of the kernel time of a
    closed-loop step on one CPU device, where the same terms fuse with their neighbours."""
    if A.ndim == 1 and B.ndim == 1:
        return sum(a * b for a, b in zip(unstack(A), unstack(B)))
    if B.ndim == 1:
        return matvec(A, B)
    if A.ndim == 1:
        return vecmat(A, B)
    return sum(a[:, None] * b[None, :] for a, b in zip(unstack(A, 1), unstack(B)))


def cholesky4(M):
    """Unrolled Cholesky factor L (nested lists of scalars) of a symmetric positive definite
    4x4 matrix, far cheaper than a batched LAPACK call for such tiny matrices, with the
    reciprocals 1 / L_ii in place of its diagonal: the substitutions then multiply. XLA's
    CPU backend does not copy a division into each of its consumers' fused loops, so every
    division was a loop of its own."""
    n = 4
    M = entries(M)
    Lm = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = M[i][j] - sum(Lm[i][k] * Lm[j][k] for k in range(j))
            Lm[i][j] = 1.0 / jnp.sqrt(s) if i == j else s * Lm[j][j]
    return Lm


def cho_solve4(Lm, b):
    """M^-1 b from `cholesky4(M)` (forward and back substitution)."""
    n = 4
    b = unstack(b)
    y = []
    for i in range(n):
        y.append((b[i] - sum(Lm[i][k] * y[k] for k in range(i))) * Lm[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(Lm[k][i] * x[k] for k in range(i + 1, n))) * Lm[i][i]
    return jnp.stack(x)


def factor4(M):
    """(M, its Cholesky factor): what `spd_solve4` solves with, factored once for several
    right-hand sides."""
    return M, cholesky4(M)


@jax.custom_jvp
def _spd_solve4(M, Lm, b):
    return cho_solve4(Lm, b)


@_spd_solve4.defjvp
def _spd_solve4_jvp(primals, tangents):
    (_, Lm, b), (dM, _, db) = primals, tangents
    x = cho_solve4(Lm, b)
    return x, cho_solve4(Lm, db - matvec(dM, x))


def spd_solve4(factor, b):
    """M^-1 b for factor = `factor4(M)` (M symmetric positive definite 4x4).

    Its derivative is M^-1 (b' - M' x), taken through M and not through the factorisation:
    reverse mode then meets two substitutions and a rank-one product instead of the
    transposed square roots and divisions of the factor and of both substitutions."""
    M, Lm = factor
    return _spd_solve4(M, Lm, b)


def solve_spd4(M, b):
    return spd_solve4(factor4(M), b)


def solve3(S, b):
    """x = S^-1 b for a 3x3 S by its adjugate (rows r_i: columns r1 x r2, r2 x r0, r0 x r1)."""
    r0, r1, r2 = S[0], S[1], S[2]
    c0, c1, c2 = jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)
    return (c0 * b[0] + c1 * b[1] + c2 * b[2]) / jnp.dot(r0, c0)


def spd_solve3(M, b):
    """M^-1 b for a symmetric positive definite (3, 3) M (unrolled Cholesky)."""
    l00 = jnp.sqrt(M[0, 0])
    l10 = M[1, 0] / l00
    l20 = M[2, 0] / l00
    l11 = jnp.sqrt(M[1, 1] - l10 * l10)
    l21 = (M[2, 1] - l20 * l10) / l11
    l22 = jnp.sqrt(M[2, 2] - l20 * l20 - l21 * l21)
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    x0 = (y0 - l10 * x1 - l20 * x2) / l00
    return jnp.stack([x0, x1, x2])
