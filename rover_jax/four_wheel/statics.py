"""The four-wheel rover at rest: its static reference (the level rover's normal load split)
and its initial state."""

from __future__ import annotations

import jax.numpy as jnp

from . import model
from .model import FourWheelRef, FourWheelState
from .params import FourWheelParams


def reference(p: FourWheelParams) -> FourWheelRef:
    """The static reference: the normal loads of the level rover at rest."""
    return FourWheelRef(normal_load=model.static_normal_loads(p))


def initial_state(params: FourWheelParams, v0=0.0, dtype=None, yaw=0.0) -> FourWheelState:
    """At the origin heading `yaw`, rolling straight ahead at speed v0 without slip (every
    wheel's rim speed equals its forward speed); v0 = 0: at rest."""
    dtype = dtype or params.m.dtype
    v0 = jnp.asarray(v0, dtype=dtype)
    yaw = jnp.asarray(yaw, dtype=dtype)
    zero = jnp.zeros((), dtype)
    q = jnp.concatenate([jnp.stack([zero, zero, yaw]), jnp.zeros((4,), dtype)])
    qd = jnp.concatenate([jnp.stack([v0 * jnp.cos(yaw), v0 * jnp.sin(yaw), zero]),
                          v0 / model.radii(params).astype(dtype)])
    return FourWheelState(q=q, qd=qd, acc=jnp.zeros((2,), dtype))
