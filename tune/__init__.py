"""tune: gain tuning, gain sweeps and Monte Carlo robustness on rover_jax's closed loop."""

from .batch import enable_compilation_cache as enable_compilation_cache
from .batch import evaluate as evaluate
from .gains_io import load_gains as load_gains
from .gains_io import save_gains as save_gains
from .montecarlo import analyse as analyse
from .montecarlo import load as load_chunks  # noqa: F401 - the public name differs
from .montecarlo import parse_vary as parse_vary
from .montecarlo import run_chunks as run_chunks
from .montecarlo import sample_params as sample_params
from .objective import ObjectiveConfig as ObjectiveConfig
from .objective import aggregate as aggregate
from .objective import cvar as cvar
from .objective import summarize as summarize
from .scenarios import SCENARIOS as SCENARIOS
from .scenarios import Scenario as Scenario
from .scenarios import TerrainDistribution as TerrainDistribution
from .scenarios import get_scenario as get_scenario
from .scenarios import terrain_batch as terrain_batch
from .sweep import parse_axis as parse_axis
from .sweep import run_sweep as run_sweep
from .tuning import tune_gains as tune_gains
