"""Parameter identification from logs (`rover-jax identify`)."""
