"""`rover_jax.trig.cos_sin`: accuracy against jnp.cos and jnp.sin, its derivatives, and that
the model's kinematics use it (no cosine or sine left in their compiled program)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rover_jax
from rover_jax.planar import model
from rover_jax.trig import cos_sin

from _scenarios import P, REF, SINE


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_cos_sin_is_accurate_to_an_ulp(dtype):
    x = np.concatenate([np.linspace(-20.0, 20.0, 400001), np.linspace(-1e5, 1e5, 20001),
                        [0.0, 1e-30, -1e-30, np.pi / 4, np.pi / 2, np.pi, 3 * np.pi / 2]])
    x = jnp.asarray(x, dtype)
    c, s = jax.jit(cos_sin)(x)
    assert c.dtype == s.dtype == dtype
    exact = np.asarray(x, np.float64)
    eps = float(jnp.finfo(dtype).eps)
    err_c = np.max(np.abs(np.asarray(c, np.float64) - np.cos(exact)))
    err_s = np.max(np.abs(np.asarray(s, np.float64) - np.sin(exact)))
    assert err_c < eps and err_s < eps, (err_c / eps, err_s / eps)
    # tiny angles keep their relative precision
    assert float(cos_sin(jnp.asarray(1e-30, dtype))[1]) == pytest.approx(1e-30, rel=eps)


def test_cos_sin_derivatives_are_the_exact_functions():
    x = jnp.linspace(-7.0, 7.0, 101)
    c, s = cos_sin(x)
    (dc, ds) = jax.jvp(cos_sin, (x,), (jnp.ones_like(x),))[1]
    np.testing.assert_allclose(dc, -np.sin(x), atol=1e-15)
    np.testing.assert_allclose(ds, np.cos(x), atol=1e-15)
    d2 = jax.vmap(jax.hessian(lambda v: cos_sin(v)[0] + 2.0 * cos_sin(v)[1]))(x)
    np.testing.assert_allclose(d2, -np.cos(x) - 2.0 * np.sin(x), atol=1e-14)
    g = jax.grad(lambda v: jnp.sum(cos_sin(v)[1] * v))(x)
    np.testing.assert_allclose(g, np.sin(x) + x * np.cos(x), atol=1e-14)
    np.testing.assert_allclose(c, np.cos(x), atol=1e-15)
    np.testing.assert_allclose(s, np.sin(x), atol=1e-15)


def test_kinematics_compile_without_cosine_or_sine():
    """XLA's CPU cosine and sine were evaluated again in each fusion that used them (a step
    1.14x slower, float32 batch 4096); the kinematics keep to `cos_sin`."""
    state = rover_jax.initial_state(P, 1.0)
    hlo = jax.jit(lambda q, qd: model.kinematics(P, REF, SINE, q, qd)).lower(
        state.q, state.qd).as_text()
    assert "multiply" in hlo and "gather" in hlo  # the program is there
    for op in ("cosine", "sine"):
        assert f" {op}(" not in hlo and f".{op} " not in hlo and f"stablehlo.{op}" not in hlo
