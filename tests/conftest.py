import json
import os
import sys


def _pin_xdist_worker() -> None:
    """Under pytest-xdist with no more workers than cores, keep each worker (and the
    subprocesses it starts: CLI runs, notebook kernels) on cores of its own, the cores dealt
    out evenly (one each on the 2-core machine; `--maxprocesses 4` caps the workers, so a
    larger machine gives each several). Unpinned, every worker's XLA spreads its compilation
    and execution threads over all cores and the workers trade places: on the 2-core machine
    one test ran 1.9x slower beside another than alone, where pinned to one core it runs
    1.2x slower."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
    try:
        cores = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return
    if not worker.startswith("gw") or not 1 < count <= len(cores):
        return
    os.sched_setaffinity(0, set(cores[int(worker[2:]) % count::count]))


_pin_xdist_worker()

import jax  # noqa: E402

# XLA's CPU FAST_COMPILE preset and its faster-compiling loop emitters, as the command line
# sets them for identify (rover_jax.devices): the suite is compile-bound. Set before any
# test starts JAX's backends; the notebooks' kernels and the CLI subprocesses inherit them
# through the environment.
from rover_jax.devices import prefer_fast_compile  # noqa: E402

prefer_fast_compile(compile_bound=True)
# Physics tests run in float64; float32 is checked separately where speed matters.
jax.config.update("jax_enable_x64", True)
# One on-disk cache of compiled programs for the whole run (and subprocesses, through the
# environment): several tests and the notebooks compile the same rollouts.
_CACHE = os.environ.setdefault("ROVER_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..",
                                                               ".pytest_cache", "xla"))
jax.config.update("jax_compilation_cache_dir", os.path.abspath(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)

# The notebooks run in a kernel of this interpreter: a kernelspec written here and put first
# on JUPYTER_PATH (which outranks the user's and the environment's), so a stale user-level
# "python3" kernelspec pointing at another environment cannot hijack the notebook tests.
_KERNELS = os.path.join(os.path.abspath(os.path.join(os.path.dirname(__file__), "..",
                                                     ".pytest_cache")), "jupyter")
os.makedirs(os.path.join(_KERNELS, "kernels", "python3"), exist_ok=True)
# Written to a private file and renamed into place: concurrent pytest runs never see half a file.
_SPEC = os.path.join(_KERNELS, "kernels", "python3", "kernel.json")
with open(f"{_SPEC}.{os.getpid()}", "w", encoding="utf-8") as _fh:
    json.dump({"argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
               "display_name": "Python 3 (rover-jax tests)", "language": "python"}, _fh)
os.replace(f"{_SPEC}.{os.getpid()}", _SPEC)
os.environ["JUPYTER_PATH"] = os.pathsep.join(
    [_KERNELS] + [p for p in os.environ.get("JUPYTER_PATH", "").split(os.pathsep) if p])

# Files whose tests take longest (measured: a cold-cache run of the whole suite, 2 workers,
# seconds summed over each file's tests), run first. `--dist loadfile` hands whole files to
# the workers in collection order, so the run ends on short files instead of one worker
# finishing a two-minute notebook while the other waits. A file missing from the list
# keeps its place after them.
_LONGEST_FIRST = ("test_notebook_05.py", "test_notebook_02.py", "test_distributed.py",
                  "test_identify_robust.py", "test_design.py", "test_identify.py",
                  "test_gradients.py", "test_integrators.py", "test_tune.py",
                  "test_four_wheel.py", "test_batching.py", "test_controller.py",
                  "test_identify_baseline.py", "test_tune_four_wheel.py", "test_controller4.py",
                  "test_physics.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order within a file kept
