"""tune: gain tuning, gain sweeps and Monte Carlo robustness on rover_jax's closed loop."""

from .batch import enable_compilation_cache as enable_compilation_cache, evaluate as evaluate
from .gains_io import load_gains as load_gains, save_gains as save_gains
from .montecarlo import (analyse as analyse, load as load_chunks, parse_vary as parse_vary,
                         run_chunks as run_chunks, sample_params as sample_params)
from .objective import (ObjectiveConfig as ObjectiveConfig, aggregate as aggregate, cvar as cvar,
                        summarize as summarize)
from .scenarios import (SCENARIOS as SCENARIOS, Scenario as Scenario,
                        TerrainDistribution as TerrainDistribution, get_scenario as get_scenario,
                        terrain_batch as terrain_batch)
from .sweep import parse_axis as parse_axis, run_sweep as run_sweep
from .tuning import tune_gains as tune_gains
