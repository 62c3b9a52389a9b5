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

from .actuators import ForceLoop as ForceLoop
from .actuators import OpenLoop as OpenLoop
from .integrators import SCHEMES as SCHEMES
from .integrators import imex_step as imex_step
from .integrators import rk4_step as rk4_step
from .model import State as State
from .model import StaticRef as StaticRef
from .model import energy as energy
from .params import PARAM_NAMES as PARAM_NAMES
from .params import PARAMETERS as PARAMETERS
from .params import Params as Params
from .params import paper_params as paper_params
from .params import preset as preset
from .rover import PLANAR as PLANAR
from .rover import PLANAR_ROLLED as PLANAR_ROLLED
from .rover import measurements as measurements
from .statics import initial_state as initial_state
from .statics import static_equilibrium as static_equilibrium
