"""The four-wheel rover (docs/model.md 9) as a `RoverModel`: its measured channels, the model
`FOUR_WHEEL` (static load split) that every job takes (registered as "four-wheel") and
`four_wheel_rover(load_transfer)` for the variant whose loads move.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ..logs import FOUR_WHEEL_INPUTS
from ..rovers import RoverModel, Tuning, register
from ..terrain import Terrain
from . import controller as FC
from . import model
from .actuators import OpenLoop4
from .identification import IDENTIFICATION
from .integrators import SCHEMES
from .model import WHEELS, FourWheelRef, FourWheelState
from .params import PARAMETERS, FourWheelParams
from .statics import initial_state, reference

# The measured outputs this planar-motion model produces (the log schema's z, pitch, roll and
# struts belong to the suspended variant, docs/model.md 9, which is not built).
OUTPUTS: tuple[str, ...] = (
    ("x", "y", "yaw", "vx", "vy", "yaw_rate")
    + tuple(f"omega_{w}" for w in WHEELS) + tuple(f"fx_{w}" for w in WHEELS)
    + tuple(f"fy_{w}" for w in WHEELS) + tuple(f"fz_{w}" for w in WHEELS)
)
INPUTS: tuple[str, ...] = FOUR_WHEEL_INPUTS  # torque_fl.. then steer_fl..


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


def _closed_loop(scenario, gains, params, terrain):
    dtype = params.m.dtype
    config = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), FC.FourWheelConfig())
    traj = scenario.trajectory(params, dtype)
    res = FC.closed_loop_rollout(params, gains, terrain, traj, scenario.duration, scenario.dt,
                                 config=config, substeps=scenario.substeps,
                                 record_every=scenario.record_every)
    return res, config.T_max


TUNING = Tuning(
    task=("X", "Y", "yaw"), task_units=("m", "m", "rad"), term_task=("X", "Y", "yaw"),
    wheels=WHEELS, headline=("e_X", "e_Y"), paper_gains=FC.paper_four_wheel_gains,
    # 1 mm, 1 mm and 1 mrad of rms error count as one unit of the objective.
    objective_scales=(1e-3, 1e-3, 1e-3), objective_weights=(1.0, 1.0, 1.0),
    closed_loop=_closed_loop)


@functools.lru_cache(maxsize=None)
def four_wheel_rover(load_transfer: bool = False) -> RoverModel:
    """The four-wheel model for `rollout(..., rover=)`; load_transfer=True moves the normal
    loads with the lagged body acceleration (model.normal_loads; not identified or tuned).
    Cached, so equal options give the same (hashable) object and jitted callers do not
    retrace."""
    return RoverModel(
        name="four-wheel" + ("+load_transfer" if load_transfer else ""),
        log_kind="four_wheel",
        parameters=PARAMETERS,
        step=functools.partial(_step, load_transfer),
        reference=reference,
        measurements=functools.partial(measurements, load_transfer=load_transfer),
        initial_state=initial_state,
        default_law=OpenLoop4,
        inputs=INPUTS,
        outputs=OUTPUTS,
        flat_ground=True,
        identification=None if load_transfer else IDENTIFICATION,
        tuning=None if load_transfer else TUNING,
        variants=four_wheel_rover,
    )


FOUR_WHEEL = register(four_wheel_rover(False))
