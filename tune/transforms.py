"""Unconstrained coordinates for the gains: the fit moves theta, the controller sees only
positive (definite) gains.

"diagonal": theta holds log of the diagonals of M_des, K_d, K_p (3 each) and log K_F (2).
"full": each of M_des, K_d, K_p is L L^T with L lower triangular and a log-diagonal
(log-Cholesky), so any theta gives a symmetric positive definite matrix; K_F stays log.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from rover_jax.closed_loop import Gains

MATRICES = ("M_des", "K_d", "K_p")
MODES = ("diagonal", "full")
_TRIL = np.tril_indices(3, -1)


def init(gains: Gains, mode: str = "diagonal") -> dict:
    """theta (a dict of arrays) whose `to_gains` is `gains` (its symmetric part if full)."""
    if mode not in MODES:
        raise ValueError(f"unknown gain parametrisation '{mode}' (known: {', '.join(MODES)})")
    theta = {"K_F": jnp.log(gains.K_F)}
    for name in MATRICES:
        A = getattr(gains, name)
        if mode == "diagonal":
            theta[name] = jnp.log(jnp.diag(A))
        else:
            L = jnp.linalg.cholesky(0.5 * (A + A.T))
            theta[name] = {"log_diag": jnp.log(jnp.diag(L)), "lower": L[_TRIL]}
    return theta


def to_gains(theta: dict, mode: str = "diagonal") -> Gains:
    out = {"K_F": jnp.exp(theta["K_F"])}
    for name in MATRICES:
        t = theta[name]
        if mode == "diagonal":
            out[name] = jnp.diag(jnp.exp(t))
        else:
            L = jnp.diag(jnp.exp(t["log_diag"]))
            L = L.at[_TRIL].set(t["lower"])
            out[name] = L @ L.T
    return Gains(**out)


def is_positive(gains: Gains) -> bool:
    """Every matrix symmetric positive definite and K_F > 0 (NumPy check)."""
    for name in MATRICES:
        A = np.asarray(getattr(gains, name), np.float64)
        if not np.allclose(A, A.T, rtol=1e-6, atol=1e-9) or np.linalg.eigvalsh(A).min() <= 0:
            return False
    return bool(np.all(np.asarray(gains.K_F) > 0))
