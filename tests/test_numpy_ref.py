"""The NumPy port of the model and IMEX step gives the JAX trajectory (float64)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from bench import numpy_ref as ref
from rover_jax.planar.params import paper_params, to_dict
from rover_jax.planar import initial_state
from rover_jax.rollout import rollout, uniform_inputs
from rover_jax.planar.statics import static_equilibrium
from rover_jax.terrain import flat, sine


def test_static_equilibrium_matches():
    p = paper_params()
    jx = static_equilibrium(p)
    z_s, theta0, tau = ref.static_equilibrium(to_dict(p))
    assert z_s == pytest.approx(float(jx.z_s), abs=1e-13)
    assert theta0 == pytest.approx(float(jx.theta0), abs=1e-13)
    assert tau == pytest.approx(float(jx.tau_hold), abs=1e-11)


@pytest.mark.parametrize("terrain, v0", [(flat(), 0.0), (sine(0.05, 2.0), 0.8)],
                         ids=["flat_from_rest", "sine_rolling"])
def test_trajectory_matches_jax(terrain, v0):
    p = paper_params(K_F=30000.0, mu=0.8)
    dt, K = 1e-3, 200  # 0.2 s
    t = np.arange(K) * dt
    u = np.stack([10 + 20 * np.sin(7 * t), 30 - 40 * np.sin(5 * t), 26 + 5 * np.cos(3 * t)], 1)
    s0 = initial_state(p, v0)
    record = lambda params, r, ter, law, command, state: state  # noqa: E731
    _, _, states = jax.jit(lambda p: rollout(p, terrain, s0, uniform_inputs(jnp.asarray(u), dt),
                                             record=record))(p)
    _, (qs, qds) = ref.rollout(p, terrain, np.asarray(s0.q), np.asarray(s0.qd), u, dt)
    scale_q = np.maximum(1.0, np.max(np.abs(qs), axis=0))
    scale_qd = np.maximum(1.0, np.max(np.abs(qds), axis=0))
    assert np.max(np.abs(qs - np.asarray(states.q)) / scale_q) < 1e-9
    assert np.max(np.abs(qds - np.asarray(states.qd)) / scale_qd) < 1e-9
    assert np.max(np.abs(qds[:, 0])) > 0.01  # it actually moved
