import os

import jax

# Physics tests run in float64; float32 is checked separately where speed matters.
jax.config.update("jax_enable_x64", True)
# One on-disk cache of compiled programs for the whole run (and subprocesses, through the
# environment): several tests and the notebooks compile the same rollouts.
_CACHE = os.environ.setdefault("ROVER_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..",
                                                               ".pytest_cache", "xla"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
