"""Parameter identification from logs (`rover-jax identify`)."""


def bench_identify() -> float:
    """Wall time [s] of the default fit of the example log (see identify.baseline)."""
    from .baseline import bench_identify as _bench_identify

    return _bench_identify()
