"""What tune, sweep and Monte Carlo need to know about each rover: one small description.

The batch evaluation, the objective, tuning, sweeps and Monte Carlo (batch.py, objective.py,
tuning.py, sweep.py, montecarlo.py, cli.py) are written once against `TuneRover`; a rover
brings

- `params`: its parameter module (PARAM_NAMES, preset, from_dict, to_dict,
  parse_assignments), so `--set` and `--vary` take its docs/model.md symbols;
- `task`: the names of the three controlled task coordinates (`task_units` their SI
  units), `term_task` their names in
  the objective's error terms e_<name>, `headline` the two error terms the Monte Carlo
  histograms show, and `wheels`: the force loops (the length of K_F);
- `paper_gains(dtype)`, the default gains, and `objective`, the default ObjectiveConfig
  (error scales in the units of its task);
- `scenarios`: the named scenarios (scenarios.py) of that rover;
- `closed_loop(scenario, gains, params, terrain)` -> (ClosedLoopResult, T_max): one
  closed-loop rollout whose stats carry sq_error (3,), friction_saturations,
  torque_saturations, periods and whose records carry x, x_d, torque, normal_load (and
  tau_arm where there is an arm).

`PLANAR` (docs/model.md 1-8) and `FOUR_WHEEL` (docs/model.md 9: body in the horizontal plane, four
steered wheels, flat ground whose friction scale varies) are the two.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from rover_jax import controller as C
from rover_jax import four_wheel_control as FC
from rover_jax import params as planar_params
from rover_jax.errors import UsageError
from rover_jax.four_wheel import params as fw_params

from .objective import ObjectiveConfig
from .scenarios import FOUR_WHEEL_SCENARIOS, SCENARIOS, FourWheelScenario, Scenario


@dataclasses.dataclass(frozen=True, eq=False)
class TuneRover:
    """A rover as tune, sweep and montecarlo see it (see the module docstring)."""

    name: str
    params: object
    task: tuple[str, str, str]  # task coordinates (Monte Carlo bands, messages)
    task_units: tuple[str, str, str]  # their SI units (figure axes)
    term_task: tuple[str, str, str]  # their short names in the objective's terms e_<name>
    wheels: tuple[str, ...]
    headline: tuple[str, str]  # the two error terms Monte Carlo's histograms show
    paper_gains: Callable
    objective: ObjectiveConfig
    scenarios: dict
    closed_loop: Callable

    def nominal(self, overrides: dict, dtype):
        return self.params.preset("paper", overrides, dtype=dtype)

    @property
    def terms(self) -> tuple[str, ...]:
        return tuple(f"e_{n}" for n in self.term_task) + ("effort", "saturation", "liftoff")


def _in_dtype(config, dtype):
    """A controller config's array leaves (its limits) in the rollout's dtype."""
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), config)


def planar_config(dtype) -> C.ControllerConfig:
    """The planar controller's default limits (torque limits, friction use 0.9, split
    damping 1 m) in `dtype`."""
    return _in_dtype(C.ControllerConfig(), dtype)


def _planar_closed_loop(scenario: Scenario, gains, params, terrain):
    config = planar_config(params.m0.dtype)
    traj = scenario.trajectory(params, params.m0.dtype)
    res = C.closed_loop_rollout(params, gains, terrain, traj, scenario.duration, scenario.dt,
                                config=config, record_every=scenario.record_every)
    return res, config.T_max


def _four_wheel_closed_loop(scenario: FourWheelScenario, gains, params, terrain):
    dtype = params.m.dtype
    config = _in_dtype(FC.FourWheelConfig(), dtype)
    traj = scenario.trajectory(params, dtype)
    res = FC.closed_loop_rollout(params, gains, terrain, traj, scenario.duration, scenario.dt,
                                 config=config, substeps=scenario.substeps,
                                 record_every=scenario.record_every)
    return res, config.T_max


PLANAR = TuneRover(
    name="planar", params=planar_params, task=("X", "theta", "z_ee"), task_units=("m", "rad", "m"),
    term_task=("X", "theta", "z"), wheels=("front", "rear"),
    headline=("e_X", "e_z"),  # pitch is not controllable on level ground (docs/controller.md)
    paper_gains=C.paper_gains, objective=ObjectiveConfig(), scenarios=SCENARIOS,
    closed_loop=_planar_closed_loop)

FOUR_WHEEL = TuneRover(
    name="four-wheel", params=fw_params, task=("X", "Y", "yaw"), task_units=("m", "m", "rad"),
    term_task=("X", "Y", "yaw"),
    wheels=("fl", "fr", "rl", "rr"), headline=("e_X", "e_Y"), paper_gains=FC.paper_four_wheel_gains,
    # 1 mm, 1 mm and 1 mrad of rms error count as one unit of the objective; a rollout
    # fails beyond 0.5 m or 0.5 rad of error. No arm: the effort is the wheel torques only.
    objective=ObjectiveConfig(scales=(1e-3, 1e-3, 1e-3), weights=(1.0, 1.0, 1.0)),
    scenarios=FOUR_WHEEL_SCENARIOS, closed_loop=_four_wheel_closed_loop)

ROVERS = {"planar": PLANAR, "four-wheel": FOUR_WHEEL, "four_wheel": FOUR_WHEEL}


def get(name: "str | TuneRover | None") -> TuneRover:
    if name is None:
        return PLANAR
    if isinstance(name, TuneRover):
        return name
    if name not in ROVERS:
        raise UsageError(f"unknown rover '{name}' (known: planar, four-wheel)")
    return ROVERS[name]
