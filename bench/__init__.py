"""`rover-jax bench`: the performance benchmark (rover_jax/cli/bench.py), its workloads
(bench/workloads.py) and the plain NumPy port of the model it compares against
(bench/numpy_ref.py). Nothing in rover_jax, identify or tune imports it."""
