"""A run recorded as a log, for every rover: the sample schedule, the run in jitted chunks,
the log's columns with sensor noise, its metadata sidecar, and the run's JSON and figure.

Row k of a log holds the measured outputs at t_k and the inputs applied from t_k to t_{k+1};
the first row is the initial state. Inputs are held over each log interval (zero-order hold
at the log's own sample times) and integrated in `substeps` steps, so a log is an exact
record of what was applied: replaying it reproduces its outputs to rounding. A policy (an
arm servo) is evaluated once per log interval from the state at its start, for the same
reason. The run goes in chunks of fixed length (one jitted function, compiled once for every
chunk and every run of the same shapes), carrying the state, so a long run reports progress.
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import UsageError
from ..logs import si_unit
from ..planar import PLANAR
from ..rollout import Inputs, rollout

__all__ = ["CHUNK_SECONDS", "run_intervals", "run_with_progress", "uniform_schedule",
           "replay_schedule", "log_metadata", "log_columns", "write_json", "plot_run"]

# Simulated time per jitted chunk (progress granularity).
CHUNK_SECONDS = 2.0


def _record_raw(params, ref, terrain, law, command, state):
    return state, command


@functools.partial(jax.jit, static_argnames=("substeps", "scheme", "policy", "rover"))
def _chunk(params, ref, terrain, state, t, dt, u, *, substeps, scheme, policy, rover):
    """Integrate len(t) log intervals from `state`. Returns (state at the end, the measured
    channels of each interval's start state under its command)."""
    law = rover.default_law()
    final, _, (ends, commands) = rollout(
        params, terrain, state, Inputs(t=t, dt=dt, u=u), law=law,
        policy=policy, substeps=substeps, scheme=scheme,
        record=_record_raw, checkpoint=False, ref=ref, rover=rover)
    starts = jax.tree_util.tree_map(lambda s, e: jnp.concatenate([s[None], e[:-1]]), state, ends)
    rows = jax.vmap(lambda s, c: rover.measurements(params, ref, terrain, law, c, s))(starts,
                                                                                     commands)
    return final, rows


def run_intervals(params, terrain, state0, t, dt, u, *, substeps: int, scheme: str = "imex",
                  chunk: int, policy=None, progress=None, rover=PLANAR) -> dict[str, np.ndarray]:
    """Simulate len(t) log intervals (numpy arrays t, dt (K,), u (K, n_inputs)) in chunks of
    `chunk` intervals; returns the measured channels per interval start, (K,) numpy arrays
    each. rover: the model (`rover_jax.rovers.RoverModel`); policy: the rollout's policy hook, evaluated once
    per log interval (an arm servo), or None to hold each row's input."""
    K = t.shape[0]
    n_chunks = -(-K // chunk)
    pad = n_chunks * chunk - K
    if pad:  # the padding repeats the last interval; its rows are dropped
        t = np.concatenate([t, t[-1] + dt[-1] * np.arange(1, pad + 1)])
        dt = np.concatenate([dt, np.full(pad, dt[-1])])
        u = np.concatenate([u, np.repeat(u[-1:], pad, axis=0)])
    ref = jax.jit(rover.reference)(params)
    state = state0
    pieces = []
    start = time.perf_counter()
    for c in range(n_chunks):
        sl = slice(c * chunk, (c + 1) * chunk)
        state, rows = _chunk(params, ref, terrain, state, jnp.asarray(t[sl]), jnp.asarray(dt[sl]),
                             jnp.asarray(u[sl]), substeps=substeps, scheme=scheme, policy=policy,
                             rover=rover)
        pieces.append(jax.device_get(rows))
        if progress is not None:
            done = min((c + 1) * chunk, K)
            progress(done, K, time.perf_counter() - start)
    return {k: np.concatenate([p[k] for p in pieces])[:K].astype(np.float64) for k in pieces[0]}


def run_with_progress(params, terrain, state0, t, dt, u, *, substeps: int, scheme: str,
                      duration: float, quiet: bool, policy=None, rover=PLANAR):
    """`run_intervals` in chunks of CHUNK_SECONDS of log time, with a line on stderr after
    each chunk unless `quiet`. Returns (the channels, the wall time [s])."""
    chunk = max(1, int(round(CHUNK_SECONDS / float(np.median(dt)))))
    show = (not quiet) and t.size > chunk
    shown = []

    def progress(done, total, elapsed):
        # The last chunk may hold only the final row (the state at t = duration), which
        # advances no simulated time: its line would repeat the one before.
        line = f"simulate: {float(t[done - 1] - t[0]):.1f}/{duration:.1f} s simulated"
        if show and line not in shown:
            shown.append(line)
            print(f"{line} ({elapsed:.1f} s)", file=sys.stderr, flush=True)

    wall = time.perf_counter()
    rows = run_intervals(params, terrain, state0, t, dt, u, substeps=substeps, scheme=scheme,
                         chunk=chunk, policy=policy, progress=progress, rover=rover)
    return rows, time.perf_counter() - wall


# ---------------------------------------------------------------------------------------------
# Sample schedules


# ---------------------------------------------------------------------------------------------
# Pieces of the rovers' --excite programs (numpy, at the log times)


def random_steps(t: np.ndarray, duration: float, rng, count: int) -> list[np.ndarray]:
    """`count` step signals, one per wheel: levels alternating +1, -0.6, each held 0.4-1.2 s
    at random (drawn from rng, wheel after wheel)."""
    steps = []
    for _ in range(count):
        edges = (np.cumsum(rng.uniform(0.4, 1.2, size=int(duration / 0.4) + 3))
                 - rng.uniform(0.0, 0.4))
        n = np.searchsorted(edges, t, side="right")
        steps.append(np.where(n % 2 == 0, 1.0, -0.6))
    return steps


def bursts(t: np.ndarray, duration: float) -> np.ndarray:
    """Every 4 s from t = 2.5 s a 0.3 s burst (raised edges) of height 1, alternately driving
    (x 1) and braking (x -0.55)."""
    burst = np.zeros_like(t)
    for k, t0 in enumerate(np.arange(2.5, duration, 4.0)):
        u = np.clip((t - t0) / 0.3, 0.0, 1.0)
        window = np.where((u > 0) & (u < 1), np.sin(np.pi * u) ** 0.25, 0.0)
        burst += (1.0 if k % 2 == 0 else -0.55) * window
    return burst


def uniform_schedule(duration: float, rate: float, dt: float):
    """Log times (K + 1,), intervals and the integrator steps per interval of a run of
    `duration` logged at `rate` with steps of `dt`."""
    record_every = int(round(1.0 / (rate * dt)))
    if record_every < 1 or abs(record_every * rate * dt - 1.0) > 1e-9:
        raise UsageError(f"--rate {rate:g} Hz does not divide the step: 1/(rate*dt) = "
                         f"{1.0 / (rate * dt):.6g} must be an integer (dt = {dt:g} s)")
    n = duration * rate
    K = int(round(n))
    if K < 1 or abs(n - K) > 1e-6 * max(1.0, n):
        raise UsageError(f"--duration {duration:g} s is not a whole number of log intervals at "
                         f"--rate {rate:g} Hz")
    # K intervals end at t = duration; one more row holds the state (and command) there.
    t = np.arange(K + 1, dtype=np.float64) / rate
    return t, np.full(K + 1, 1.0 / rate), record_every


def replay_schedule(log, duration: float | None, dt: float):
    """Log times, intervals, integrator steps per interval (the longest gap over `dt`) and the
    number of rows of `log` replayed (all, or those within `duration`)."""
    t_all = log.t
    if t_all.size < 2:
        raise UsageError(f"--inputs {log.path}: needs at least 2 rows to replay, has {t_all.size}")
    span = float(t_all[-1] - t_all[0])
    if duration is None:
        n = t_all.size
    else:
        if duration > span * (1 + 1e-12) + 1e-12:
            raise UsageError(f"--duration {duration:g} s exceeds the span of --inputs "
                             f"{log.path} ({span:g} s)")
        n = int(np.searchsorted(t_all - t_all[0], duration * (1 + 1e-12) + 1e-12, side="right"))
        if n < 2:
            raise UsageError(f"--duration {duration:g} s covers fewer than 2 rows of {log.path}")
    t = t_all[:n].astype(np.float64)
    gaps = np.diff(t)
    dts = np.append(gaps, gaps[-1])
    substeps = int(math.ceil(float(gaps.max()) / dt - 1e-6))
    return t, dts, max(substeps, 1), n


def log_metadata(args, truth, overrides, terrain_spec, dt, substeps, rate, duration, noise_std,
                 program, columns, **extra) -> dict:
    """The sidecar of a simulated log: what made it (preset, overrides, the full truth, terrain,
    steps, noise, seed, inputs) and each column's unit; `extra` adds rover-specific keys."""
    return {
        "generator": "rover-jax simulate",
        **{k: v for k, v in extra.items() if k == "rover"},
        "preset": args.preset,
        "overrides": overrides,
        "parameters": truth,
        "truth": truth,
        "terrain": terrain_spec,
        "dt": dt,
        "substeps": substeps,
        "rate": rate,
        "duration": duration,
        "v0": float(args.v0),
        "seed": int(args.seed),
        "noise": float(args.noise),
        "noise_std": noise_std,
        "scheme": args.scheme,
        "inputs": program,
        **{k: v for k, v in extra.items() if k != "rover"},
        "units": {c: si_unit(c) for c in columns},
    }


def log_columns(t, rows, inputs, outputs, noise: float, seed: int):
    """The log's columns from a run's records, with Gaussian sensor noise of `noise` times
    each measured column's spread (its std goes to the metadata). A run that diverged is
    bad input (exit 2), not a log with NaN in it."""
    bad = [c for c in outputs if not np.all(np.isfinite(rows[c]))]
    if bad:
        k = int(np.flatnonzero(~np.isfinite(rows[bad[0]]))[0])
        raise UsageError(f"the simulation diverged at t = {t[k]:g} s (column {bad[0]}); try a "
                         f"smaller --dt or --scheme imex")
    columns = {"t": t}
    columns.update({c: rows[c] for c in inputs})
    columns.update({c: rows[c] for c in outputs})
    rng = np.random.default_rng([int(seed), 2])
    noise_std = {}
    for c in outputs:
        std = float(noise * np.std(columns[c]))
        noise_std[c] = std
        if std > 0:
            columns[c] = columns[c] + rng.normal(0.0, std, size=columns[c].shape)
    return columns, noise_std


def write_json(path: str, data: dict) -> None:
    """`data` as indented JSON, written to a temporary file and renamed into place."""
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=2, sort_keys=True)
        fh.write("\n")
    os.replace(tmp, path)


def plot_run(path: str, columns: dict, title: str, panels) -> None:
    """A run's log as six panels (3 x 2) of (column names, axis label), a PNG at `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = columns["t"]
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for ax, (names, label) in zip(axes.ravel(), panels):
        for c in names:
            ax.plot(t, columns[c], label=c, lw=1)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if len(names) > 1:
            ax.legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"rover-jax simulate: {title}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
