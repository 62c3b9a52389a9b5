"""rover-jax: a differentiable JAX simulator of a planetary rover (suspension, Dugoff tyres,
one-joint arm; and a four-wheel steered variant) for identification, gain tuning and Monte
Carlo studies.

The engine (rollout, terrain, tyre, logs, the rover interface `rovers.RoverModel`) sits beside
two rover packages of the same shape, `planar` and `four_wheel`; the planar rover's names are
re-exported here.
"""

from .logs import Log as Log, LogError as LogError, read_log as read_log, write_log as write_log
from .parameters import ParameterError as ParameterError
from .rollout import Inputs as Inputs, rollout as rollout, uniform_inputs as uniform_inputs
from .rovers import RoverModel as RoverModel
from .terrain import Terrain as Terrain, parse_terrain_spec as parse_terrain_spec

from . import planar as planar
from . import four_wheel as four_wheel
from .planar import (PARAM_NAMES as PARAM_NAMES, PLANAR as PLANAR, SCHEMES as SCHEMES,
                     ForceLoop as ForceLoop, OpenLoop as OpenLoop, Params as Params,
                     State as State, StaticRef as StaticRef, energy as energy,
                     imex_step as imex_step, initial_state as initial_state,
                     measurements as measurements, paper_params as paper_params,
                     preset as preset, rk4_step as rk4_step,
                     static_equilibrium as static_equilibrium)
from .planar.controller import (ControllerConfig as ControllerConfig, Gains as Gains,
                                closed_loop_rollout as closed_loop_rollout,
                                diagonal_gains as diagonal_gains, paper_gains as paper_gains,
                                tracking_loss as tracking_loss)
from .four_wheel import FOUR_WHEEL as FOUR_WHEEL
from .four_wheel import allocation as allocation  # noqa: F401
from .four_wheel import controller as four_wheel_control  # noqa: F401
from . import trajectories as trajectories

__version__ = "0.1.0"
