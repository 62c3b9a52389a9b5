"""The four-wheel rover as a `rollout` model: initial state, measured channels, and the
`Rover` descriptions `FOUR_WHEEL` (static load split) and `four_wheel_rover(load_transfer)`.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp

from ..logs import FOUR_WHEEL_INPUTS
from ..rollout import Rover
from ..terrain import Terrain
from . import model
from .actuators import OpenLoop4
from .integrators import SCHEMES
from .model import WHEELS, FourWheelRef, FourWheelState
from .params import FourWheelParams

# The measured outputs this planar-motion model produces (the log schema's z, pitch, roll and
# struts belong to the suspended variant, docs/model.md 9, which is not built).
OUTPUTS: tuple[str, ...] = (
    ("x", "y", "yaw", "vx", "vy", "yaw_rate")
    + tuple(f"omega_{w}" for w in WHEELS) + tuple(f"fx_{w}" for w in WHEELS)
    + tuple(f"fy_{w}" for w in WHEELS) + tuple(f"fz_{w}" for w in WHEELS)
)
INPUTS: tuple[str, ...] = FOUR_WHEEL_INPUTS  # torque_fl.. then steer_fl..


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


def measurements(params: FourWheelParams, ref: FourWheelRef, terrain: Terrain, law, command,
                 state: FourWheelState, classic: bool = False, load_transfer: bool = False
                 ) -> dict:
    """The four-wheel log channels of docs/interfaces.md for a state under a held command.
    fx_i, fy_i: wheel-frame longitudinal and lateral tyre forces (eq 40); vx, vy: world
    rates of x, y."""
    f = model.evaluate(params, ref, terrain, law, command, state, load_transfer, classic)
    q, qd = state.q, state.qd
    delta = law.steering(command)
    out = {"x": q[0], "y": q[1], "yaw": q[2], "vx": qd[0], "vy": qd[1], "yaw_rate": qd[2]}
    for i, w in enumerate(WHEELS):
        out[f"omega_{w}"] = qd[3 + i]
        out[f"fx_{w}"] = f.F_x[i]
        out[f"fy_{w}"] = f.F_y[i]
        out[f"fz_{w}"] = f.F_z[i]
        out[f"torque_{w}"] = f.T[i]
        out[f"steer_{w}"] = delta[i]
    return out


def _step(load_transfer: bool, scheme: str):
    return functools.partial(SCHEMES[scheme], load_transfer=load_transfer)


@functools.lru_cache(maxsize=None)
def four_wheel_rover(load_transfer: bool = False) -> Rover:
    """The four-wheel `Rover` for `rollout(..., rover=)`; load_transfer=True moves the normal
    loads with the lagged body acceleration (model.normal_loads). Cached, so equal options
    give the same (hashable) object and jitted callers do not retrace."""
    return Rover(
        name="four_wheel" + ("+load_transfer" if load_transfer else ""),
        step=functools.partial(_step, load_transfer),
        reference=model.reference,
        measurements=functools.partial(measurements, load_transfer=load_transfer),
        initial_state=initial_state,
        default_law=OpenLoop4,
        inputs=INPUTS,
        outputs=OUTPUTS,
    )


FOUR_WHEEL = four_wheel_rover(False)
