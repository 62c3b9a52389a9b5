"""Several processes, one run, on JAX's own distributed runtime (docs/design/distributed.md).

`start` joins this process to a run of several: `jax.distributed.initialize` with the
launcher's settings (SLURM and Open MPI are read by JAX itself) or explicit ones, CPU
collectives over gloo. After it, `jax.devices()` spans every process's devices and
`global_mesh` is a one-axis mesh over them. The rest is what the batch jobs need on top:

- `share(n)`: this process's contiguous part of n items (every process computes the same
  split, so no scheduler is needed);
- `to_global` / `to_host`: a host batch (the same on every process) as one array sharded
  over the global mesh, and back as a NumPy array on every process (an all-gather);
- `sync(name)`: a barrier over all processes.

A lost process surfaces in the others in one of two ways: a collective with it fails at once
(its connections close), which `sync`, `to_host` and `collective` raise as `PeerLost`, or
the runtime's heartbeat (`--timeout`) notices it and stops this process from C++
(rover_jax/cli/distributed.py turns that into the same one-line error).
"""

from __future__ import annotations

import contextlib
import dataclasses

import numpy as np

from .errors import InputError

# The runtime's default heartbeat timeout; a process unheard of for this long is lost.
DEFAULT_TIMEOUT_S = 100


class PeerLost(RuntimeError):
    """Another process of the run was lost (died, or cut off); this one cannot go on."""


@dataclasses.dataclass(frozen=True)
class Settings:
    """How to join the run: everything None lets JAX read the launcher's environment."""

    coordinator: str | None = None  # HOST:PORT of process 0
    num_processes: int | None = None
    process_id: int | None = None
    timeout_s: int = DEFAULT_TIMEOUT_S

    def check(self) -> None:
        if self.coordinator is not None:
            host, colon, port = self.coordinator.rpartition(":")
            if not (colon and host and port.isdigit()):
                raise InputError(f"--coordinator {self.coordinator}: expected HOST:PORT")
        if self.num_processes is not None and self.num_processes < 1:
            raise InputError(f"--num-processes must be positive, got {self.num_processes}")
        if self.process_id is not None and self.num_processes is not None and not (
                0 <= self.process_id < self.num_processes):
            raise InputError(f"--process-id must be in 0..{self.num_processes - 1}, "
                             f"got {self.process_id}")
        if self.timeout_s < 1:
            raise InputError(f"--timeout must be at least 1 s, got {self.timeout_s}")


_state = {"active": False}


def active() -> bool:
    """Whether this process has joined a run of several (`start`)."""
    return _state["active"]


def start(settings: Settings) -> None:
    """Join the run (before any JAX computation). Raises PeerLost when the others cannot be
    reached within the timeout, InputError for settings JAX refuses."""
    import jax

    settings.check()
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            coordinator_address=settings.coordinator, num_processes=settings.num_processes,
            process_id=settings.process_id, initialization_timeout=settings.timeout_s,
            heartbeat_timeout_seconds=settings.timeout_s)
    except (ValueError, TypeError) as err:  # settings missing and no launcher to read
        raise InputError(f"--distributed: {' '.join(str(err).split())} (give --coordinator "
                         "HOST:PORT --num-processes N --process-id K, or start the command "
                         "under SLURM or Open MPI)") from None
    except Exception as err:  # noqa: BLE001 - the runtime's connection errors
        raise PeerLost(f"could not join the run at {settings.coordinator or 'the launcher'}"
                       f"'s coordinator within {settings.timeout_s} s "
                       f"({_first_line(err)})") from None
    _state["active"] = True
    # Collectives connect lazily; one now makes every pair connected, so a process lost later
    # closes its connections and the others' next collective fails at once.
    sync("start")


def process_index() -> int:
    import jax

    return jax.process_index() if active() else 0


def process_count() -> int:
    import jax

    return jax.process_count() if active() else 1


def is_main() -> bool:
    """Process 0 writes the run's results; every process runs the same program."""
    return process_index() == 0


def share(n: int, index: int | None = None, count: int | None = None) -> range:
    """This process's contiguous part of range(n): the first n % count processes one more."""
    index = process_index() if index is None else index
    count = process_count() if count is None else count
    base, extra = divmod(n, count)
    lo = index * base + min(index, extra)
    return range(lo, lo + base + (index < extra))


def global_mesh(across_processes: bool = True):
    """A one-axis mesh ("batch") over every process's devices (this process's alone when it
    runs alone or `across_processes` is false)."""
    import jax

    from .devices import batch_mesh

    return batch_mesh(jax.devices() if active() and across_processes else None)


def to_global(tree, mesh=None):
    """Every leaf (the same host array on every process) as one array split over the mesh
    along its leading axis; each process places only its own devices' slices."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    mesh = global_mesh() if mesh is None else mesh
    sharding = NamedSharding(mesh, PartitionSpec("batch"))

    def put(leaf):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree_util.tree_map(put, tree)


def to_host(tree):
    """Every leaf as a NumPy array on this process: local arrays as they are, arrays spread
    over several processes gathered from all of them."""
    import jax

    def get(leaf):
        if getattr(leaf, "is_fully_addressable", True) or leaf.is_fully_replicated:
            return np.asarray(leaf)
        from jax.experimental import multihost_utils

        with collective("gathering the results"):
            return np.asarray(multihost_utils.process_allgather(leaf, tiled=True))

    return jax.tree_util.tree_map(get, tree)


def sync(name: str) -> None:
    """Wait here until every process has come here (nothing when alone)."""
    if not active():
        return
    from jax.experimental import multihost_utils

    with collective(f"waiting for the others at '{name}'"):
        multihost_utils.sync_global_devices(f"rover-jax {name}")


@contextlib.contextmanager
def collective(what: str):
    """Raise a runtime failure inside the block (a collective whose peer has gone) as
    PeerLost naming `what`; other errors pass through."""
    try:
        yield
    except PeerLost:
        raise
    except Exception as err:  # noqa: BLE001 - the runtime raises several types
        if active() and _is_runtime_failure(err):
            raise PeerLost(f"process {process_index()} of {process_count()} lost another "
                           f"process while {what} ({_first_line(err)})") from None
        raise


def _is_runtime_failure(err: Exception) -> bool:
    import jax

    text = str(err)
    markers = ("Gloo", "NCCL", "Connection closed", "UNAVAILABLE", "DEADLINE_EXCEEDED",
               "coordination", "heartbeat")
    return isinstance(err, jax.errors.JaxRuntimeError) or any(m in text for m in markers)


def _first_line(err: Exception) -> str:
    text = " ".join(str(err).split())
    return text[:200] + ("..." if len(text) > 200 else "")
