import jax

# Physics tests run in float64; float32 is checked separately where speed matters.
jax.config.update("jax_enable_x64", True)
