"""The planar rover (docs/model.md 1-8, paper sections 2-4): chassis pitching on two
suspension struts, two driven wheels on Dugoff tyres, a one-joint arm.

- params: `Params` (pytree of scalar leaves, docs/model.md symbols), `PARAMETERS` (names,
  bounds, units, presets), `preset(name, overrides)`, `paper_params(**overrides)`.
- state: `State(q (6,) = (X, Z, theta, psi, phi_F, phi_R), qd (6,))`; `initial_state(params,
  v0)` at the static equilibrium (`static_equilibrium(params)` -> `StaticRef`).
- step: `imex_step`, `rk4_step`, `SCHEMES`; actuator laws `OpenLoop`, `ForceLoop`.
- controller: the two-layer controller (`controller.closed_loop_rollout`, `Gains`,
  `paper_gains`).
- `PLANAR`: the `rover_jax.rovers.RoverModel` every job takes (`rover_jax.rollout(...)` uses
  it for planar parameters).
"""

from .actuators import ForceLoop as ForceLoop, OpenLoop as OpenLoop
from .integrators import SCHEMES as SCHEMES, imex_step as imex_step, rk4_step as rk4_step
from .model import State as State, StaticRef as StaticRef, energy as energy
from .params import (PARAM_NAMES as PARAM_NAMES, PARAMETERS as PARAMETERS, Params as Params,
                     paper_params as paper_params, preset as preset)
from .rover import PLANAR as PLANAR, PLANAR_ROLLED as PLANAR_ROLLED, measurements as measurements
from .statics import initial_state as initial_state, static_equilibrium as static_equilibrium
