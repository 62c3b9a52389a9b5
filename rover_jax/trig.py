"""Cosine and sine as plain arithmetic that XLA's CPU backend vectorises and fuses.

Why. XLA on CPU fuses each elementwise producer into every fusion that consumes it, so a
cosine that feeds a dozen entries of the Jacobian is evaluated once per entry, and its own
cos and sin are the expensive kind to repeat; `cos_sin` costs a few multiplies and adds per
call, so repeating it is cheap (docs/design/performance.md has the measurement).

How. Cody-Waite reduction x = k pi/2 + r with |r| <= pi/4 (pi/2 in two parts, the first with
trailing zero bits, so k (pi/2)_1 is exact), Taylor polynomials in r to the dtype's precision,
and the quadrant from k. Accurate to about 1 ulp for |x| < 1e5 in float32 and float64 (a test
checks against jnp.cos and jnp.sin); the rover's pitch and arm angles stay far inside that.
Derivatives are defined by the identities cos' = -sin, sin' = cos (custom JVP), so every order
of derivative is that of the exact functions evaluated by the same polynomials.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

# pi/2 = _PIO2_HI + _PIO2_LO; _PIO2_HI has 33 significant bits (float64) or 17 (float32),
# so k * _PIO2_HI is exact for the k that occur (fdlibm's pio2_1, pio2_1t and the float32
# port's).
_SPLITS = {
    "float64": (1.57079632673412561417e00, 6.07710050650619224932e-11),
    "float32": (1.5707855225e00, 1.0804334124e-05),
}
# Taylor coefficients of sin r / r and cos r in r^2, enough that the first term left out is
# below half an ulp at |r| = pi/4.
_SIN = [(-1.0) ** n / math.factorial(2 * n + 1) for n in range(1, 9)]
_COS = [(-1.0) ** n / math.factorial(2 * n) for n in range(1, 10)]
_TERMS = {"float64": (8, 9), "float32": (4, 5)}


def _poly(r2, coefficients):
    acc = coefficients[-1]
    for c in reversed(coefficients[:-1]):
        acc = c + r2 * acc
    return acc


def _cos_sin(x):
    name = "float64" if x.dtype == jnp.float64 else "float32"
    hi, lo = _SPLITS[name]
    n_sin, n_cos = _TERMS[name]
    k = jnp.round(x * (2.0 / math.pi))
    r = (x - k * hi) - k * lo
    r2 = r * r
    s = r + r * r2 * _poly(r2, _SIN[:n_sin])
    c = 1.0 + r2 * _poly(r2, _COS[:n_cos])
    q = k.astype(jnp.int32)
    swap = (q & 1) == 1
    sin = jnp.where(swap, c, s)
    cos = jnp.where(swap, s, c)
    sin = jnp.where((q & 2) == 2, -sin, sin)
    cos = jnp.where(((q + 1) & 2) == 2, -cos, cos)
    return cos, sin


@jax.custom_jvp
def cos_sin(x):
    """(cos x, sin x), elementwise, for a floating array x (see the module doc)."""
    return _cos_sin(x)


@cos_sin.defjvp
def _cos_sin_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    c, s = cos_sin(x)
    return (c, s), (-s * dx, c * dx)
