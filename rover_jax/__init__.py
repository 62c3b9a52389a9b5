"""rover-jax: a differentiable JAX simulator of a planetary rover (suspension, Dugoff tyres,
one-joint arm; and a four-wheel steered variant) for identification, gain tuning and Monte
Carlo studies.

The engine (rollout, terrain, tyre, logs, the rover interface `rovers.RoverModel`) sits beside
two rover packages of the same shape, `planar` and `four_wheel`; the planar rover's names are
re-exported here.
"""

from . import four_wheel as four_wheel
from . import planar as planar
from . import trajectories as trajectories
from .four_wheel import FOUR_WHEEL as FOUR_WHEEL
from .four_wheel import allocation as allocation  # noqa: F401
from .four_wheel import controller as four_wheel_control  # noqa: F401
from .logs import Log as Log
from .logs import LogError as LogError
from .logs import read_log as read_log
from .logs import write_log as write_log
from .parameters import ParameterError as ParameterError
from .planar import PARAM_NAMES as PARAM_NAMES
from .planar import PLANAR as PLANAR
from .planar import SCHEMES as SCHEMES
from .planar import ForceLoop as ForceLoop
from .planar import OpenLoop as OpenLoop
from .planar import Params as Params
from .planar import State as State
from .planar import StaticRef as StaticRef
from .planar import energy as energy
from .planar import imex_step as imex_step
from .planar import initial_state as initial_state
from .planar import measurements as measurements
from .planar import paper_params as paper_params
from .planar import preset as preset
from .planar import rk4_step as rk4_step
from .planar import static_equilibrium as static_equilibrium
from .planar.controller import ControllerConfig as ControllerConfig
from .planar.controller import Gains as Gains
from .planar.controller import closed_loop_rollout as closed_loop_rollout
from .planar.controller import diagonal_gains as diagonal_gains
from .planar.controller import paper_gains as paper_gains
from .planar.controller import tracking_loss as tracking_loss
from .rollout import Inputs as Inputs
from .rollout import rollout as rollout
from .rollout import uniform_inputs as uniform_inputs
from .rovers import RoverModel as RoverModel
from .terrain import Terrain as Terrain
from .terrain import parse_terrain_spec as parse_terrain_spec

__version__ = "0.1.0"
