"""`rover-jax bench`: the performance benchmark of docs/interfaces.md (Benchmark section).

Measured in one run, for float32 and float64:
- compile_s: time to trace and compile the batched open-loop rollout (jit lower + compile);
- open_loop: throughput of that rollout in rover-steps per second (batch size x steps / wall
  time of the fastest of THROUGHPUT_REPEATS calls after a first one) at dt = 1 ms, vmapped
  over a batch of rovers whose stiffness, damping and tyre parameters are perturbed by up to
  +-10%, on one terrain, with no records kept;
- grad_over_forward: wall time of the reverse-mode gradient (jax.grad, all parameters) of a
  loss on the final states of a batched rollout, over the time of the forward rollout (each
  the fastest of GRAD_ROUNDS alternating calls);
- closed_loop_grad_over_forward (per dtype): the same ratio for the batch-mean tracking loss
  of a closed-loop rollout, differentiated with respect to the gains;
- peak memory of the open-loop gradient for 64 rovers over 20 s at dt = 1 ms, from XLA's compiled
  memory analysis (arguments + outputs + temporaries, in bytes);
- numpy_steps_per_s: the plain NumPy port of the same model and IMEX step
  (bench/numpy_ref.py), one rover at a time, and the speed-up of the batched JAX rollout
  over it;
- closed_loop: throughput of the closed-loop workload (bench/workloads.py), timed as the
  open loop;
- identify_s: the wall time of the default fit of the example log, compilation included
  (`bench.identify_baseline.bench_identify`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench.workloads import closed_loop_workload

from ..devices import per_device, shard_if_divisible
from ..errors import UsageError

DTYPES = ("float32", "float64")
FULL = dict(batches=(1, 16, 256, 4096, 8192), steps=500, grad_batch=64, grad_steps=200,
            numpy_steps=500, memory=True)
QUICK = dict(batches=(1, 64), steps=100, grad_batch=None, grad_steps=None, numpy_steps=100,
             memory=False)
DT = 1e-3
MEMORY_BATCH, MEMORY_SECONDS = 64, 20.0
TERRAIN = "sine:0.02,2.0"
V0 = 0.5
# Timings are the fastest of several calls: on the 2-core machine a call's wall time moves by
# up to 2x with the host's load from one call to the next (a batch-64 closed-loop forward
# pass took 12 to 26 ms in one sequence of 15 calls; twelve calls of one compiled batch-4096
# open-loop rollout of 500 steps ran at 1.24e6 to 2.03e6 rover-steps/s), so the throughputs
# are the fastest of five calls after a warm-up call.
THROUGHPUT_REPEATS = 5
GRAD_ROUNDS = 10


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "bench", help="performance benchmark (throughput, gradients, NumPy baseline)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="reduced set: batches 1 and 64 (closed loop at 64 only), 100-step "
                        "horizons, no gradient, memory or identification measurement (the "
                        "gradient's compile alone takes over a minute on a small CPU); under "
                        "a minute")
    p.add_argument("--grad", action="store_true",
                   help="with --quick: also measure grad_over_forward (slow to compile)")
    p.add_argument("--identify", action="store_true",
                   help="with --quick: also time the full identification of the example log "
                        "(minutes; the full mode always does)")
    p.add_argument("--batches", default=None, metavar="B,B,...",
                   help="override the batch sizes")
    p.add_argument("--dtypes", default=",".join(DTYPES), metavar="D,D",
                   help="which of float32,float64 to run (default: both)")
    p.add_argument("--json", metavar="FILE", help="write the docs/interfaces.md keys as JSON")
    return p


# ---------------------------------------------------------------------------------------------
# Set-up


def _params_batch(dtype, batch: int, seed: int = 0):
    from ..planar.params import PARAM_NAMES, preset, to_dict

    base = to_dict(preset("paper"))
    rng = np.random.default_rng(seed)
    cols = {k: np.full(batch, base[k]) for k in PARAM_NAMES}
    for k in ("K_F", "K_R", "C_F", "C_R", "mu", "C_x"):
        cols[k] = cols[k] * (1.0 + 0.1 * rng.uniform(-1.0, 1.0, batch))
    from ..planar.params import Params

    return Params(**{k: jnp.asarray(v, dtype=dtype) for k, v in cols.items()})


def _terrain(dtype):
    from ..terrain import parse_terrain_spec

    ter = parse_terrain_spec(TERRAIN)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=dtype), ter)


def _inputs(dtype, steps: int):
    from ..rollout import uniform_inputs

    t = np.arange(steps) * DT
    u = np.stack([5.0 + 3.0 * np.sin(2 * np.pi * 1.3 * t), 15.0 + 9.0 * np.sin(2 * np.pi * 0.7 * t),
                  np.full(steps, 26.25)], axis=1)
    return uniform_inputs(jnp.asarray(u, dtype=dtype), DT)


def _forward_fn(terrain):
    from ..planar import initial_state
    from ..rollout import rollout

    def one(params, inputs):
        state0 = initial_state(params, V0)
        final, _, _ = rollout(params, terrain, state0, inputs, record=None)
        return final

    return jax.vmap(one, in_axes=(0, None))


def _loss_fn(terrain, forward=None):
    forward = _forward_fn(terrain) if forward is None else forward

    def loss(params, inputs):
        final = forward(params, inputs)
        return jnp.mean(final.q[:, 0] ** 2 + final.q[:, 2] ** 2 + final.qd[:, 0] ** 2)

    return loss


def _split(forward, params_batch, batch: int):
    """The batched forward rollout run per device on its slice of the rovers
    (`rover_jax.devices.per_device`), and the rovers placed that way."""
    return per_device(forward, (True, False)), shard_if_divisible(params_batch, batch)


def _block(x):
    return jax.block_until_ready(x)


def _compile(fn, *args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def _time(compiled, *args, repeats: int = 1, warm: bool = True) -> float:
    """Fastest of `repeats` calls, after a warm-up call (allocations, thread pools) unless
    the caller has just made one."""
    if warm:
        _block(compiled(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        _block(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _log(msg: str) -> None:
    print(f"bench: {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# Measurements


def measure_open_loop(dtype_name: str, batches, steps: int):
    dtype = jnp.dtype(dtype_name)
    terrain = _terrain(dtype)
    inputs = _inputs(dtype, steps)
    rates, compile_s = {}, None
    for B in batches:
        fwd, pb = _split(_forward_fn(terrain), _params_batch(dtype, B), B)
        compiled, c = _compile(fwd, pb, inputs)
        if compile_s is None:
            compile_s = c
        elapsed = _time(compiled, pb, inputs, repeats=THROUGHPUT_REPEATS)
        final = compiled(pb, inputs)
        if not bool(jnp.all(jnp.isfinite(final.q))):
            _log(f"warning: non-finite final state in {dtype_name} batch {B}")
        rates[str(B)] = B * steps / elapsed
        _log(f"{dtype_name} batch {B:5d}: {rates[str(B)]:12.4g} rover-steps/s "
             f"(compile {c:.1f} s)")
    return rates, compile_s


def measure_grad(dtype_name: str, batch: int, steps: int) -> float:
    dtype = jnp.dtype(dtype_name)
    terrain = _terrain(dtype)
    inputs = _inputs(dtype, steps)
    fwd_fn, pb = _split(_forward_fn(terrain), _params_batch(dtype, batch), batch)
    fwd, _ = _compile(fwd_fn, pb, inputs)
    grad, c = _compile(jax.grad(_loss_fn(terrain, fwd_fn)), pb, inputs)
    t_fwd, t_grad = _alternate(fwd, grad, (pb, inputs))
    _log(f"{dtype_name} gradient: {t_grad / t_fwd:.2f} x forward (compile {c:.1f} s)")
    return t_grad / t_fwd


def _alternate(fwd, grad, args, rounds: int = GRAD_ROUNDS, warm: bool = True):
    """(fastest forward, fastest gradient) of `rounds` alternating timings of each, after a
    warm-up call of each unless the caller has made them: the host's load moves both, by up
    to 2x from one call to the next on the 2-core machine."""
    if warm:
        _block(fwd(*args))
        _block(grad(*args))
    t_fwd = t_grad = float("inf")
    for _ in range(rounds):
        t_fwd = min(t_fwd, _time(fwd, *args, warm=False))
        t_grad = min(t_grad, _time(grad, *args, warm=False))
    return t_fwd, t_grad


def measure_memory(dtype_name: str = "float64") -> dict:
    """XLA's memory analysis of the compiled gradient over MEMORY_SECONDS for MEMORY_BATCH."""
    dtype = jnp.dtype(dtype_name)
    terrain = _terrain(dtype)
    steps = int(round(MEMORY_SECONDS / DT))
    inputs = _inputs(dtype, steps)
    pb = _params_batch(dtype, MEMORY_BATCH)
    compiled, c = _compile(jax.grad(_loss_fn(terrain)), pb, inputs)
    mem = compiled.memory_analysis()
    out = {"batch": MEMORY_BATCH, "seconds": MEMORY_SECONDS, "dtype": dtype_name}
    if mem is None:
        out["bytes"] = None
        return out
    fields = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes",
              "generated_code_size_in_bytes", "alias_size_in_bytes")
    for f in fields:
        out[f] = int(getattr(mem, f, 0) or 0)
    out["bytes"] = (out["argument_size_in_bytes"] + out["output_size_in_bytes"]
                    + out["temp_size_in_bytes"] - out["alias_size_in_bytes"])
    _log(f"gradient memory (64 rovers, 20 s, {dtype_name}): {out['bytes'] / 1e9:.3f} GB "
         f"(compile {c:.1f} s)")
    return out


def measure_numpy(steps: int) -> float:
    from bench import numpy_ref as ref

    from ..planar.params import preset, to_dict
    from ..terrain import parse_terrain_spec

    p = to_dict(preset("paper"))
    terrain = ref.NpTerrain(parse_terrain_spec(TERRAIN))
    u = np.asarray(_inputs(jnp.float64, steps).u)
    q0, qd0 = ref.initial_state(p, V0)
    ref.rollout(p, terrain, q0, qd0, u[:5], DT, record=False)  # warm
    t0 = time.perf_counter()
    ref.rollout(p, terrain, q0, qd0, u, DT, record=False)
    rate = steps / (time.perf_counter() - t0)
    _log(f"numpy reference: {rate:.4g} steps/s")
    return rate


def measure_closed_loop(dtype_name: str, batches, steps: int):
    rates = {}
    for B in batches:
        fn, fn_args = closed_loop_workload(batch=B, steps=steps, dtype=dtype_name)
        t0 = time.perf_counter()
        _block(fn(*fn_args))
        _log(f"{dtype_name} closed loop batch {B:5d}: compile+first run "
             f"{time.perf_counter() - t0:.1f} s")
        elapsed = _time(fn, *fn_args, repeats=THROUGHPUT_REPEATS, warm=False)
        rates[str(B)] = B * steps / elapsed
        _log(f"{dtype_name} closed loop batch {B:5d}: {rates[str(B)]:12.4g} rover-steps/s")
    return rates


def measure_closed_loop_grad(dtype_name: str, batch: int, steps: int):
    """Wall time of the reverse-mode gradient (d loss / d gains, `closed_loop_workload(
    grad=True)`) of the batch-mean closed-loop tracking loss over the forward loss, each
    the fastest of alternating timings (`_alternate`)."""
    fwd, args = closed_loop_workload(batch=batch, steps=steps, dtype=dtype_name)
    grad, _ = closed_loop_workload(batch=batch, steps=steps, dtype=dtype_name, grad=True)
    t0 = time.perf_counter()
    _block(fwd(*args))
    _block(grad(*args))
    c = time.perf_counter() - t0
    t_fwd, t_grad = _alternate(fwd, grad, args, warm=False)
    _log(f"{dtype_name} closed-loop gradient: {t_grad / t_fwd:.2f} x forward "
         f"(compile {c:.1f} s)")
    return t_grad / t_fwd


def measure_identify():
    from bench.identify_baseline import bench_identify

    value = bench_identify()
    _log(f"identification of the example log: {value:.2f} s")
    return value


# ---------------------------------------------------------------------------------------------


def _parse_list(text, cast, what):
    try:
        values = [cast(v.strip()) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{what}: cannot parse {text!r}") from None
    if not values:
        raise UsageError(f"{what}: empty list")
    return values


def run(args) -> int:
    jax.config.update("jax_enable_x64", True)
    cfg = dict(QUICK if args.quick else FULL, quick=bool(args.quick))
    if args.batches is not None:
        cfg["batches"] = tuple(_parse_list(args.batches, int, "--batches"))
        if min(cfg["batches"]) < 1:
            raise UsageError("--batches must be positive integers")
    dtypes = _parse_list(args.dtypes, str, "--dtypes")
    for d in dtypes:
        if d not in DTYPES:
            raise UsageError(f"--dtypes: unknown dtype {d!r} (use float32, float64)")
    if args.quick and args.grad:
        cfg["grad_batch"], cfg["grad_steps"] = 64, 100
    if args.json is not None and not os.path.isdir(os.path.dirname(os.path.abspath(args.json))):
        raise UsageError(f"--json {args.json}: directory does not exist")

    wall = time.perf_counter()
    result: dict = {"open_loop": {}}
    compile_by_dtype, grad_by_dtype = {}, {}
    for d in dtypes:
        result["open_loop"][d], compile_by_dtype[d] = measure_open_loop(d, cfg["batches"],
                                                                        cfg["steps"])
    # --quick measures the closed loop at its largest batch only (each batch size is one
    # more compilation, most of the quick run's minute).
    closed_batches = cfg["batches"][-1:] if args.quick else cfg["batches"]
    result["closed_loop"] = {d: measure_closed_loop(d, closed_batches, cfg["steps"])
                             for d in dtypes}
    result["numpy_steps_per_s"] = measure_numpy(cfg["numpy_steps"])
    if cfg["grad_batch"]:
        for d in dtypes:
            grad_by_dtype[d] = measure_grad(d, cfg["grad_batch"], cfg["grad_steps"])
        result["grad_over_forward"] = grad_by_dtype.get("float64", next(iter(grad_by_dtype.values())))
        result["closed_loop_grad_over_forward"] = {
            d: measure_closed_loop_grad(d, cfg["grad_batch"], cfg["grad_steps"]) for d in dtypes}
    result["compile_s"] = compile_by_dtype.get("float64", next(iter(compile_by_dtype.values())))
    memory = measure_memory() if cfg["memory"] else None
    identify_s = measure_identify() if (not args.quick or args.identify) else None
    if identify_s is not None:
        result["identify_s"] = identify_s
    wall = time.perf_counter() - wall

    _print_table(result, compile_by_dtype, grad_by_dtype, memory, wall, cfg)
    if args.json is not None:
        tmp = args.json + ".tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(result, fh, indent=2)
            fh.write("\n")
        os.replace(tmp, args.json)
    return 0


def _print_table(result, compile_by_dtype, grad_by_dtype, memory, wall, cfg) -> None:
    out = sys.stdout
    np_rate = result["numpy_steps_per_s"]
    print(f"rover-jax bench ({'quick' if cfg.get('quick') else 'full'}; "
          f"dt = {DT:g} s, {cfg['steps']} steps, terrain {TERRAIN}, "
          f"{len(jax.devices())} {jax.devices()[0].platform} device(s), batches split over "
          f"them where they divide it)", file=out)
    print(f"{'':10s}{'batch':>8s}{'open loop':>16s}{'closed loop':>16s}{'vs numpy':>12s}", file=out)
    for d, rates in result["open_loop"].items():
        for B, r in rates.items():
            cl = result.get("closed_loop", {}).get(d, {}).get(B)
            cl_text = f"{cl:16.4g}" if cl is not None else f"{'-':>16s}"
            print(f"{d:10s}{B:>8s}{r:16.4g}{cl_text}{r / np_rate:11.1f}x", file=out)
    print("(rover-steps per second)", file=out)
    for d, c in compile_by_dtype.items():
        print(f"compile {d}: {c:.2f} s", file=out)
    for d, g in grad_by_dtype.items():
        print(f"gradient / forward {d} (batch {cfg['grad_batch']}, {cfg['grad_steps']} steps): "
              f"{g:.2f}", file=out)
    for d, g in result.get("closed_loop_grad_over_forward", {}).items():
        print(f"closed-loop gradient / forward {d} (batch {cfg['grad_batch']}, "
              f"{cfg['grad_steps']} steps, d loss / d gains): {g:.2f}", file=out)
    if memory is not None and memory.get("bytes") is not None:
        print(f"gradient peak memory ({memory['batch']} rovers, {memory['seconds']:g} s, "
              f"{memory['dtype']}, XLA memory analysis): {memory['bytes']} bytes = "
              f"{memory['bytes'] / 1e9:.3f} GB (temporaries {memory['temp_size_in_bytes'] / 1e9:.3f} GB)",
              file=out)
    best = max(r for rates in result["open_loop"].values() for r in rates.values())
    print(f"numpy reference (one rover, float64): {np_rate:.4g} steps/s; best batched JAX "
          f"speed-up {best / np_rate:.1f}x", file=out)
    if "identify_s" in result:
        print(f"identification of the example log: {result['identify_s']:.2f} s", file=out)
    print(f"total wall time {wall:.1f} s", file=out)
