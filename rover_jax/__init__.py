"""rover-jax: a differentiable JAX simulator of a planar planetary rover (suspension, Dugoff
tyres, one-joint arm) for identification, gain tuning and Monte Carlo studies."""

from .actuators import ForceLoop as ForceLoop, OpenLoop as OpenLoop
from .integrators import SCHEMES as SCHEMES, imex_step as imex_step, rk4_step as rk4_step
from .logs import Log as Log, LogError as LogError, read_log as read_log, write_log as write_log
from .model import State as State, StaticRef as StaticRef, energy as energy
from .params import (PARAM_NAMES as PARAM_NAMES, ParameterError as ParameterError,
                     Params as Params, paper_params as paper_params, preset as preset)
from .rollout import (PLANAR as PLANAR, Inputs as Inputs, Rover as Rover,
                      initial_state as initial_state, measurements as measurements,
                      rollout as rollout, uniform_inputs as uniform_inputs)
from .statics import static_equilibrium as static_equilibrium
from .terrain import Terrain as Terrain, parse_terrain_spec as parse_terrain_spec

__version__ = "0.1.0"
from .controller import (ControllerConfig as ControllerConfig, Gains as Gains,
                         closed_loop_rollout as closed_loop_rollout,
                         diagonal_gains as diagonal_gains, paper_gains as paper_gains,
                         tracking_loss as tracking_loss)
from . import trajectories as trajectories
from . import four_wheel as four_wheel
from .four_wheel import FOUR_WHEEL as FOUR_WHEEL
from . import allocation as allocation
from . import four_wheel_control as four_wheel_control
