"""Monte Carlo robustness: N samples of parameter uncertainty and terrain for one gain set,
run in chunks that are written to disk as they finish, resumable.

Sample i of seed s draws its parameters from np.random.default_rng([s, i, PARAM_STREAM]) and
its terrain from default_rng([s, i, TERRAIN_STREAM]); nothing depends on the chunk it falls
in. Every chunk is evaluated at the full chunk size (the last one is padded), so every
chunk runs the same compiled function and sample i always sits in the same lane: a rerun,
a resumed run and an uninterrupted run give the same bits.

--vary syntax (comma-separated, names are the rover's parameters, docs/model.md symbols):
    NAME=LO:HI      absolute: uniform in [LO, HI]                 e.g. mu=0.6:0.9
    NAME=xLO:HI     relative: nominal times a uniform factor      e.g. K_F=x0.8:1.2
Derived values (J_wF = m_w R_F^2 / 2, ...) are not recomputed when their inputs vary; vary
them explicitly. Note K_F/K_R here are the strut stiffnesses, not the force-loop gain.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import math
import os
import time
from typing import Callable

import jax.numpy as jnp
import numpy as np

from rover_jax import distributed, rovers
from rover_jax.errors import UsageError

from .batch import DTYPE, evaluate
from .gains_io import gains_to_dict
from .objective import ObjectiveConfig, default_objective, summarize
from .scenarios import PARAM_STREAM, Scenario, terrain_batch

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def parse_vary(text: str | None, rover: "str | rovers.RoverModel | None" = None) -> dict:
    """{name: (mode, lo, hi)} with mode 'abs' or 'rel' (names: the rover's parameters,
    default planar); raises UsageError."""
    names = rovers.get(rover).parameters.names
    out = {}
    for part in (text or "").split(","):
        part = part.strip()
        if not part:
            continue
        name, eq, rng = part.partition("=")
        name = name.strip()
        if not eq or ":" not in rng:
            raise UsageError(f"--vary expects NAME=LO:HI or NAME=xLO:HI, got '{part}'")
        if name not in names:
            raise UsageError(f"--vary: unknown parameter '{name}' (known: {', '.join(names)})")
        rng = rng.strip()
        mode = "rel" if rng[:1] in "xX" else "abs"
        lo_s, _, hi_s = (rng[1:] if mode == "rel" else rng).partition(":")
        try:
            lo, hi = float(lo_s), float(hi_s)
        except ValueError:
            raise UsageError(f"--vary {name}: '{rng}' is not LO:HI") from None
        if not (math.isfinite(lo) and math.isfinite(hi)) or hi < lo:
            raise UsageError(f"--vary {name}: need finite LO <= HI, got {lo}:{hi}")
        out[name] = (mode, lo, hi)
    return out


def sample_params(nominal, vary: dict, seed: int, indices, rover=None, posterior=None):
    """A batched parameter set (len(indices),) of the samples `indices` of stream `seed`
    (the rover's parameter pytree: Params, or FourWheelParams for rover "four-wheel"): the
    nominal values, the posterior's parameters drawn from it (tune.posterior), the --vary
    ones from their ranges."""
    pm = rovers.get(rover).parameters
    base = pm.to_dict(nominal)
    cols = {k: np.full(len(indices), v) for k, v in base.items()}
    if posterior is not None:
        cols.update(posterior.draw(seed, indices))
    for j, i in enumerate(indices):
        rng = np.random.default_rng([int(seed), int(i), PARAM_STREAM])
        for name in sorted(vary):  # a fixed order: the same draws whatever the dict order
            mode, lo, hi = vary[name]
            u = rng.uniform(lo, hi)
            cols[name][j] = base[name] * u if mode == "rel" else u
    bad = [k for k in vary if np.any(cols[k] <= 0) and k != "psi0"]
    if bad:
        raise UsageError(f"--vary gives non-positive values of {', '.join(bad)}")
    return type(nominal)(**{k: jnp.asarray(cols[k], DTYPE) for k in pm.names})


def _settings(scenario, gains, nominal, vary, n, seed, chunk, cfg, posterior=None) -> dict:
    out = {"n": int(n), "seed": int(seed), "chunk": int(chunk),
           "vary": {k: list(v) for k, v in sorted(vary.items())},
           "scenario": _scenario_dict(scenario),
           "gains": {k: v for k, v in gains_to_dict(gains).items() if k != "meta"},
           "params": scenario.rover.parameters.to_dict(nominal),
           "objective": list(cfg or default_objective(scenario.rover))}
    if posterior is not None:  # absent otherwise: earlier folders keep their fingerprint
        out["posterior"] = posterior.settings()
    return out


def _scenario_dict(scenario) -> dict:
    """The scenario's settings as JSON values, its rover by name."""
    plain = dataclasses.asdict(dataclasses.replace(scenario, rover=None))
    return json.loads(json.dumps({**plain, "rover": scenario.rover.name}))


def _fingerprint(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def _save_npz(path: str, **arrays) -> None:
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)  # a killed run leaves no half-written chunk behind


def run_chunks(scenario: Scenario, gains, nominal, vary: dict, *, n: int, seed: int,
               out_dir: str, chunk: int = 256, cfg: ObjectiveConfig | None = None,
               max_chunks: int | None = None, progress: Callable[[str], None] | None = None,
               posterior=None) -> dict:
    """Compute the missing chunks (at most max_chunks of them in each process). Returns
    timing of this call: {computed, skipped, chunks, done, wall_s, rover_steps_per_s,
    complete} (computed: by this process; skipped: finished before; done: chunks on disk
    now; complete: all of them)."""
    if n < 1 or chunk < 1:
        raise UsageError("--n and --chunk must be positive")
    os.makedirs(out_dir, exist_ok=True)
    settings = _settings(scenario, gains, nominal, vary, n, seed, chunk, cfg, posterior)
    manifest = os.path.join(out_dir, "manifest.json")
    fp = _fingerprint(settings)
    if os.path.exists(manifest):
        with open(manifest) as fh:
            old = json.load(fh)
        if old.get("fingerprint") != fp:
            raise UsageError(f"{out_dir} holds a Monte Carlo run with other settings "
                             "(seed, n, chunk, vary, fit, gains or scenario); use another --out")
    elif distributed.is_main():
        with open(manifest + ".tmp", "w") as fh:
            json.dump({"fingerprint": fp, "settings": settings}, fh, indent=1)
        os.replace(manifest + ".tmp", manifest)
    n_chunks = -(-n // chunk)
    path = lambda c: os.path.join(out_dir, f"chunk_{c:05d}.npz")  # noqa: E731
    missing = [c for c in range(n_chunks) if not os.path.exists(path(c))]
    # Nobody writes a chunk before every process has listed the folder: all see one list.
    distributed.sync("chunks listed")
    mine = [missing[i] for i in distributed.share(len(missing))]
    if max_chunks is not None:
        mine = mine[:max_chunks]
    finished = n_chunks - len(missing)
    if finished and progress:
        progress(f"resumed from {finished} finished chunk(s) of {n_chunks} in {out_dir}")
    t0 = time.perf_counter()
    for c in mine:
        idx = np.arange(c * chunk, min(n, (c + 1) * chunk))
        lanes = np.arange(c * chunk, (c + 1) * chunk)  # padded: same shape for every chunk
        params = sample_params(nominal, vary, seed, lanes, scenario.rover, posterior)
        terrain = terrain_batch(scenario.terrain, seed, lanes)
        tc = time.perf_counter()
        m = evaluate(scenario, gains, params, terrain, cfg=cfg, keep_x=True)
        m = {k: v[: idx.size] for k, v in m.items()}
        _save_npz(path(c), index=idx, **m)
        if progress:
            progress(f"chunk {c + 1}/{n_chunks}: samples {idx[0]}-{idx[-1]}, "
                     f"{int(m['failed'].sum())} failed, {time.perf_counter() - tc:.1f} s")
    wall = time.perf_counter() - t0
    distributed.sync("chunks computed")
    computed = len(mine)
    steps = computed * chunk * scenario.steps
    done = sum(os.path.exists(path(c)) for c in range(n_chunks))
    return {"computed": computed, "skipped": finished, "chunks": n_chunks, "done": done,
            "wall_s": wall, "rover_steps_per_s": steps / wall if computed else None,
            "complete": done == n_chunks}


def load(out_dir: str) -> dict:
    """All finished chunks, concatenated in sample order."""
    files = sorted(glob.glob(os.path.join(out_dir, "chunk_*.npz")))
    if not files:
        raise UsageError(f"{out_dir}: no finished chunks")
    parts = [dict(np.load(f)) for f in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def analyse(data: dict, scenario: Scenario, level: float = 0.9) -> dict:
    """Summary: aggregates of every metric, failure counts, quantile bands of the task error."""
    tuning = scenario.rover.tuning
    TASK = tuning.task
    summary = summarize(data, level, tuning.terms)
    ok = ~data["failed"]
    err = data["x_d"] - data["x"]  # (n, K, 3)
    t = (np.arange(err.shape[1]) + 1) * scenario.record_every * scenario.dt
    bands = {}
    if ok.any():
        q = np.quantile(err[ok], QUANTILES, axis=0)  # (nq, K, 3)
        bands = {name: q[:, :, i] for i, name in enumerate(TASK)}
    summary["e_rms"] = {name: {"p50": float(np.quantile(data["e_rms"][ok, i], 0.5)),
                               "p95": float(np.quantile(data["e_rms"][ok, i], 0.95))}
                        if ok.any() else None for i, name in enumerate(TASK)}
    summary["failed_samples"] = data["index"][~ok].tolist()[:100]
    return {"summary": summary, "t": t, "bands": bands}
