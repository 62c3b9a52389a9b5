"""Devices for batched work: every CPU core as a JAX device, and a mesh over the batch axis.

XLA's CPU backend runs one program on one device mostly on one thread: a batched rollout is
a long chain of small fused loops over the batch, and the thread pool only overlaps
independent ones (about 1.5 cores busy on a 2-core machine). Exposing each core as its own
CPU device (`--xla_force_host_platform_device_count`) and running each device's slice of the
batch under `jax.shard_map` (`per_device`) keeps one slice per core busy. The flag has to be
set before JAX starts its backends, so the command line sets it first thing for the batch
commands (bench, identify, tune, sweep, montecarlo). ROVER_JAX_CPU_DEVICES=N chooses the
count (1 turns it off); an XLA_FLAGS that already sets the count wins. GPU runs are
unaffected: the flag only concerns the host platform, and meshes are built over
`jax.local_devices()` of the default backend.

`prefer_fast_compile` asks XLA's CPU compiler for its FAST_COMPILE preset
(`--xla_cpu_opt_preset`), which every command sets: it compiles faster and the programs run
no slower (docs/design/performance.md).
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

# Programs that took at least this long to compile are kept on disk.
_CACHE_MIN_COMPILE_S = 1.0

_FLAG = "--xla_force_host_platform_device_count"
_PRESET_FLAG = "--xla_cpu_opt_preset"
_EMITTER_FLAG = "--xla_cpu_use_fusion_emitters"


def cpu_core_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _backends_started() -> bool:
    """True once JAX has created its backends (the flag would then be ignored, and only leak
    into subprocesses through the environment)."""
    try:
        from jax._src import xla_bridge
        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # pragma: no cover - other JAX versions
        return False


def expose_cpu_cores() -> int:
    """Ask XLA for one CPU device per core (see the module doc). Returns the count asked for
    (1: nothing changed). Does nothing once JAX has initialised its backends."""
    flags = os.environ.get("XLA_FLAGS", "")
    if _FLAG in flags or _backends_started():
        return 1
    wanted = os.environ.get("ROVER_JAX_CPU_DEVICES", "")
    n = int(wanted) if wanted.strip().isdigit() else cpu_core_count()
    if n <= 1:
        return 1
    os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}={n}".strip()
    return n


def _knows_preset_flag() -> bool:
    """Whether the installed jaxlib's XLA has `--xla_cpu_opt_preset` (checked on 0.10.2; an
    unknown flag in XLA_FLAGS aborts the process, so older versions are left alone)."""
    try:
        from importlib.metadata import version

        major, minor = (int(v) for v in version("jaxlib").split(".")[:2])
    except Exception:  # noqa: BLE001 - no metadata, odd version string: do not risk it
        return False
    return (major, minor) >= (0, 10)


def prefer_fast_compile(compile_bound: bool = False) -> bool:
    """Ask XLA's CPU compiler for its FAST_COMPILE optimisation preset (see the module doc),
    and for a compile-bound job (`compile_bound`) also for its older loop emitters
    (`--xla_cpu_use_fusion_emitters=false`). Returns whether the preset was asked for. Does
    nothing when ROVER_JAX_FAST_COMPILE=0 or once JAX has initialised its backends; a preset
    or an emitter choice already in XLA_FLAGS wins.

    The emitters are a trade (2-core Xeon, cold cache, alternating runs): `rover-jax
    identify` on the example log took 155-161 s against 211-213 s with half the peak memory,
    and the closed-loop gradient of `rover-jax bench` compiled in 82 s against 109-134 s,
    but batch-4096 rollouts ran 15-25% slower (closed loop 2.0e5-2.2e5 against 2.2e5-2.6e5
    rover-steps/s). So identify, simulate, reproduce and the test suite take them; bench,
    tune, sweep and montecarlo, whose time is the rollouts', keep the newer ones."""
    flags = os.environ.get("XLA_FLAGS", "")
    if (os.environ.get("ROVER_JAX_FAST_COMPILE", "1") == "0" or not _knows_preset_flag()
            or _backends_started()):
        return False
    asked = _PRESET_FLAG not in flags
    if asked:
        flags = f"{flags} {_PRESET_FLAG}=FAST_COMPILE".strip()
    if compile_bound and _EMITTER_FLAG not in flags:
        flags = f"{flags} {_EMITTER_FLAG}=false"
    os.environ["XLA_FLAGS"] = flags
    return asked


def batch_mesh(devices=None) -> Mesh:
    """A one-axis mesh ("batch") over the local devices."""
    devices = jax.local_devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("batch",))


def shard_batch(tree, mesh: Mesh | None = None):
    """device_put every leaf with its leading (batch) axis split over the mesh."""
    mesh = batch_mesh() if mesh is None else mesh
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec("batch")))


def shard_if_divisible(tree, batch: int):
    """`shard_batch` over all local devices when there are several and they divide the
    batch; otherwise the tree unchanged (one device)."""
    n = len(jax.local_devices())
    if n > 1 and batch % n == 0:
        return shard_batch(tree)
    return tree


def per_device(fn, batched: tuple[bool, ...], devices=None):
    """fn with each local device running it on its own slice of the batch (`jax.shard_map`
    over a one-axis mesh): `batched` flags the arguments whose leading axis is the batch (the
    others are replicated), and every output must carry the batch axis first. With a single
    device, or a batch the devices do not divide (seen at call time), fn in chunks
    (`in_chunks`: only a batch that is a multiple of the chunk and larger than it is split),
    as each device's slice is.

    Why not just jit with sharded inputs: the rollouts' Newton loops stop when every lane of
    the batch has converged, and under automatic partitioning that test is global, so the
    devices meet at every iteration; measured on 2 CPU devices at batch 64, the closed-loop
    forward pass became 5x slower than on one device. Under shard_map each device runs its
    own loops on its own lanes. They stop when its own lanes have converged, so a lane may
    get fewer extra iterations than on one device: results differ at the Newton tolerance's
    level (the 10,000-sample Monte Carlo statistics agree to every printed digit)."""
    devices = jax.local_devices() if devices is None else devices
    # Within a device, large slices run in chunks that stay in cache (`in_chunks`).
    fn = in_chunks(fn, batched)
    if len(devices) < 2:
        return fn
    specs = tuple(PartitionSpec("batch") if b else PartitionSpec() for b in batched)
    split = jax.shard_map(fn, mesh=batch_mesh(devices), in_specs=specs,
                          out_specs=PartitionSpec("batch"), check_vma=False)
    first = batched.index(True)

    def call(*args):
        batch = jax.tree_util.tree_leaves(args[first])[0].shape[0]
        return (split if batch % len(devices) == 0 else fn)(*args)

    return call


# Rovers per chunk inside one device (`in_chunks`); ROVER_JAX_CHUNK=0 turns chunking off.
CHUNK = 512


def chunk_size() -> int:
    """ROVER_JAX_CHUNK (a non-negative integer; 0: no chunks), CHUNK when it is unset."""
    wanted = os.environ.get("ROVER_JAX_CHUNK", "").strip()
    if not wanted:
        return CHUNK
    if not wanted.isdigit():
        raise ValueError(f"ROVER_JAX_CHUNK={wanted!r}: expected a non-negative integer "
                         "(rovers per chunk, 0 for none)")
    return int(wanted)


def in_chunks(fn, batched: tuple[bool, ...], chunk: int | None = None):
    """fn (batched along the leading axis of the arguments flagged in `batched`, every output
    batch-first) run on consecutive chunks of `chunk` rovers, one after another (`lax.map`),
    when the batch is a multiple of it larger than one chunk; otherwise fn itself.

    Why: a step is a chain of a few hundred small fused loops over the batch, each reading
    and writing a handful of arrays of the batch's length; at 512 rovers they stay in a
    core's 1 MB L2 cache, at 2048 they do not (docs/design/performance.md). Results differ
    from one chunk at the Newton tolerance's level only (each chunk's loops stop when its own
    lanes have converged, as each device's do under `per_device`)."""
    chunk = chunk_size() if chunk is None else chunk
    if chunk <= 0:
        return fn
    first = batched.index(True)

    def call(*args):
        batch = jax.tree_util.tree_leaves(args[first])[0].shape[0]
        if batch <= chunk or batch % chunk:
            return fn(*args)
        n = batch // chunk
        split = lambda a: a.reshape((n, chunk) + a.shape[1:])
        xs = tuple(jax.tree_util.tree_map(split, a) if b else None
                   for a, b in zip(args, batched))

        def one(x):
            return fn(*(xi if b else a for xi, a, b in zip(x, args, batched)))

        out = jax.lax.map(one, xs)
        return jax.tree_util.tree_map(lambda a: a.reshape((batch,) + a.shape[2:]), out)

    return call


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Keep compiled XLA programs on disk: in `path`, else ROVER_JAX_CACHE, else
    ~/.cache/rover-jax/xla; ROVER_JAX_CACHE=0 (or empty) leaves the cache off. The rollouts
    and their Jacobians take tens of seconds to compile on a small machine, and a second run
    with the same shapes then skips that. Returns the folder, or None where the cache is off
    or its folder cannot be made (a cache is an optimisation, never a failure)."""
    where = path or os.environ.get("ROVER_JAX_CACHE",
                                   os.path.join(os.path.expanduser("~"), ".cache", "rover-jax",
                                                "xla"))
    if where in ("0", ""):
        return None
    try:
        os.makedirs(where, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", _CACHE_MIN_COMPILE_S)
    except Exception:  # noqa: BLE001 - see the docstring
        return None
    return where
