"""The planar rover (docs/model.md 1-8) as a `RoverModel`: its measured channels, and the
model `PLANAR` that every job takes (registered as "planar")."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import linalg
from ..logs import PLANAR_INPUTS, PLANAR_OUTPUTS, PLANAR_SENSORS
from ..rovers import RoverModel, Tuning, register
from ..terrain import Terrain
from . import controller as C
from . import model
from .actuators import OpenLoop
from .identification import identification
from .integrators import FIRST_SAME_AS_LAST, ROLLED_STAGES, SCHEMES
from .model import State, StaticRef
from .params import PARAMETERS, Params
from .statics import initial_state, static_equilibrium


def measurements(params: Params, ref: StaticRef, terrain: Terrain, law, command, state: State,
                 classic: bool = False, start=None) -> dict:
    """The measured log channels of docs/interfaces.md for a state under a held command (start: the
    integrator's evaluation at that state, `integrators.StepStart`, whose kinematics are then
    reused)."""
    kin = (model.kinematics(params, ref, terrain, state.q, state.qd) if start is None
           else start.kin)
    F = model.tyre_traction(params, kin, state.qd[4:], classic)
    q, qd = state.q, state.qd
    torques = law.wheel_torques(command, F)
    tau_arm = law.arm_torque(command)
    acc_x, acc_z = _accelerometer(params, ref, kin, q, F, torques, tau_arm,
                                  None if start is None else start.Mf)
    return {
        "x": q[0], "z": q[1], "pitch": q[2], "arm": q[3],
        "vx": qd[0], "vz": qd[1], "pitch_rate": qd[2], "arm_rate": qd[3],
        "omega_f": qd[4], "omega_r": qd[5],
        "susp_f": kin.compression[0], "susp_r": kin.compression[1],
        "fx_f": F[0], "fx_r": F[1], "fz_f": kin.normal_load[0], "fz_r": kin.normal_load[1],
        "torque_f": torques[0], "torque_r": torques[1],
        "torque_arm": tau_arm,
        "acc_x": acc_x, "acc_z": acc_z,
    }


measurements.uses_start = True


def _accelerometer(params: Params, ref: StaticRef, kin, q, traction, torques, tau_arm, Mf=None):
    """(acc_x, acc_z): the specific force at the chassis CoM (its acceleration minus gravity)
    along the chassis and normal to it (docs/interfaces.md, Sensor channels). The CoM's
    acceleration is the model's own X'', Z'' at this state under this command (the
    equations of motion, not a difference of samples), so the reading at rest on level ground
    is g cos(theta0) along z and g sin(theta0) along x. Mf: the factored mass matrix when the
    step has it (`integrators.StepStart`)."""
    if Mf is None:
        qbdd = model.body_acceleration(params, kin, traction, torques, tau_arm)
    else:
        rhs = (model.generalized_forces(params, kin, traction, torques, tau_arm)
               - model.bias_forces(params, kin))
        qbdd = linalg.spd_solve4(Mf, rhs)
    ax, az = qbdd[0], qbdd[1] + params.g
    a = ref.theta0 + q[2]
    c, s = jnp.cos(a), jnp.sin(a)
    return ax * c + az * s, -ax * s + az * c


def controller_config(dtype) -> C.ControllerConfig:
    """The controller's default limits (torque limits, friction use 0.9, split damping 1 m)
    in `dtype`."""
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), C.ControllerConfig())


def _closed_loop(scenario, gains, params, terrain):
    config = controller_config(params.m0.dtype)
    traj = scenario.trajectory(params, params.m0.dtype)
    res = C.closed_loop_rollout(params, gains, terrain, traj, scenario.duration, scenario.dt,
                                config=config, record_every=scenario.record_every)
    return res, config.T_max


TUNING = Tuning(
    task=("X", "theta", "z_ee"), task_units=("m", "rad", "m"), term_task=("X", "theta", "z"),
    wheels=("front", "rear"),
    headline=("e_X", "e_z"),  # pitch is not controllable on level ground (docs/controller.md)
    paper_gains=C.paper_gains,
    # 0.1 mm, 10 mrad and 0.1 mm of rms error count as one unit of the objective, pitch's
    # square weighted 0.1.
    objective_scales=(1e-4, 1e-2, 1e-4), objective_weights=(1.0, 0.1, 1.0),
    closed_loop=_closed_loop)

_PARTS = dict(
    name="planar", log_kind="planar", parameters=PARAMETERS, step=SCHEMES.__getitem__,
    reference=static_equilibrium, measurements=measurements, initial_state=initial_state,
    default_law=OpenLoop, inputs=PLANAR_INPUTS, outputs=PLANAR_OUTPUTS + PLANAR_SENSORS,
    first_same_as_last=FIRST_SAME_AS_LAST.get)
# The planar rover with the IMEX step's stages 2-3 lowered as a loop: the same numbers to
# rounding (XLA fuses the loop otherwise; 1e-13 relative over 300 steps in float64), faster to
# compile and to run under the identification's forward-mode Jacobians
# (`integrators._UNROLL_STAGES`): the model a fit rolls out.
PLANAR_ROLLED = RoverModel(**dict(_PARTS, first_same_as_last=ROLLED_STAGES.get))
PLANAR = register(RoverModel(**_PARTS, identification=identification(PLANAR_ROLLED),
                             tuning=TUNING))
