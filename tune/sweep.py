"""Gain sweeps: a grid over one or two gain entries, every (grid point, terrain) pair one
rollout of a single vmapped batch (split over every process's devices in a run of several).

An axis is `NAME:COORD=LO:HI:N`: NAME one of M_des, K_d, K_p (COORD a task coordinate X,
theta, z_ee or 0..2: the diagonal entry) or K_F (COORD front/rear/both or 0..1); N values
spaced geometrically (the default) or linearly. Example: K_p:X=50:2000:6.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rover_jax import rovers
from rover_jax.closed_loop import Gains
from rover_jax.errors import UsageError
from rover_jax.four_wheel import FOUR_WHEEL
from rover_jax.planar import PLANAR

from .batch import broadcast, cast, evaluate
from .objective import ObjectiveConfig

GAINS = ("M_des", "K_d", "K_p", "K_F")


def _coordinates(rover: rovers.Tuning) -> dict:
    """Axis coordinate names: the rover's task coordinates (and their short names in the
    objective terms: z for z_ee) and wheels (front, rear / fl, fr, rl, rr); both or all:
    every wheel's K_F."""
    out = {n: i for names in (rover.task, rover.term_task) for i, n in enumerate(names)}
    out.update({w: i for i, w in enumerate(rover.wheels)}, both=-1, all=-1)
    return out


def coordinate_names(rover=None, gain: str = "K_p") -> list[str]:
    """The COORD names an axis of `gain` takes for `rover` (besides an index)."""
    rover = rovers.get(rover).tuning
    if gain == "K_F":
        return list(rover.wheels) + ["both" if len(rover.wheels) == 2 else "all"]
    return list(dict.fromkeys(rover.task + rover.term_task))


def _axis_help() -> str:
    def names(rover, gain):
        return ", ".join(coordinate_names(rover, gain))

    return ("An axis is NAME:COORD=LO:HI:N, N values from LO to HI (geometric, or --linear): "
            "NAME one of M_des, K_d, K_p with COORD the task coordinate of its diagonal entry "
            f"({names(PLANAR, 'K_p')}; four-wheel {names(FOUR_WHEEL, 'K_p')}; "
            f"or its index 0-2), or K_F with COORD a wheel ({names(PLANAR, 'K_F')}; "
            f"four-wheel {names(FOUR_WHEEL, 'K_F')}; or its index). "
            "Example: K_p:X=50:2000:6.")


AXIS_HELP = _axis_help()


class Axis(NamedTuple):
    name: str
    coord: int  # -1: every entry (K_F both wheels)
    values: np.ndarray

    @property
    def label(self) -> str:
        return f"{self.name}[{'both' if self.coord < 0 else self.coord}]"


def parse_axis(text: str, linear: bool = False, rover=None) -> Axis:
    model = rovers.get(rover)
    rover = model.tuning
    coords, n_wheels = _coordinates(rover), len(rover.wheels)
    try:
        head, rng = text.split("=", 1)
        name, _, coord = head.partition(":")
        lo, hi, num = rng.split(":")
        lo, hi, num = float(lo), float(hi), int(num)
    except ValueError:
        raise UsageError(f"sweep axis '{text}': expected NAME:COORD=LO:HI:N (e.g. K_p:X=50:2000:6)") from None
    name = name.strip()
    if name not in GAINS:
        raise UsageError(f"sweep axis '{text}': gain must be M_des, K_d, K_p or K_F")
    coord = coord.strip() or ("both" if name == "K_F" else "X")
    c = coords.get(coord)
    if c is None:
        try:
            c = int(coord)
        except ValueError:
            raise UsageError(f"sweep axis '{text}': unknown coordinate '{coord}' for {name} "
                             f"(known: {', '.join(coordinate_names(model, name))}, or an "
                             "index)") from None
    if c >= (n_wheels if name == "K_F" else 3) or (c < 0 and name != "K_F"):
        raise UsageError(f"sweep axis '{text}': coordinate {coord} out of range")
    if num < 1 or lo <= 0 and not linear or hi < lo:
        raise UsageError(f"sweep axis '{text}': need N >= 1 and 0 < LO <= HI (or --linear)")
    values = np.linspace(lo, hi, num) if linear else np.geomspace(lo, hi, num)
    return Axis(name, c, values)


def _set(gains: Gains, axis: Axis, value) -> Gains:
    a = getattr(gains, axis.name)
    if axis.name == "K_F":
        value = jnp.asarray(value, a.dtype)
        a = jnp.full_like(a, value) if axis.coord < 0 else a.at[axis.coord].set(value)
    else:
        a = a.at[axis.coord, axis.coord].set(jnp.asarray(value, a.dtype))
    return dataclasses.replace(gains, **{axis.name: a})


def grid_gains(base: Gains, axes: list[Axis]) -> tuple[Gains, list[tuple]]:
    """Batched gains over the grid (row-major, first axis slowest) and the grid points."""
    points = list(itertools.product(*[a.values for a in axes]))
    out = []
    for p in points:
        g = base
        for axis, v in zip(axes, p):
            g = _set(g, axis, v)
        out.append(g)
    stacked = Gains(*[jnp.stack([getattr(g, f) for g in out]) for f in ("M_des", "K_d", "K_p", "K_F")])
    return stacked, points


def run_sweep(scenario, base: Gains, params, terrain, axes: list[Axis],
              cfg: ObjectiveConfig | None = None) -> dict:
    """Mean objective, failures and mean normalised errors per grid point, shaped like the
    grid (len(axes[0].values), len(axes[1].values)) (or 1-D). params: one set, or one per
    terrain (batched like it), used at every grid point."""
    G, points = grid_gains(cast(base), axes)
    n_g, n_t = len(points), int(terrain.heights.shape[0])
    per_terrain = jnp.ndim(jax.tree_util.tree_leaves(params)[0]) > 0
    gains_b = Gains(*[jnp.repeat(getattr(G, f), n_t, axis=0) for f in ("M_des", "K_d", "K_p", "K_F")])
    terr_b = type(terrain)(**{f: jnp.tile(getattr(terrain, f), (n_g,) + (1,) * (getattr(terrain, f).ndim - 1))
                              for f in ("x0", "dx", "heights", "mu_scale")})
    params_b = (jax.tree_util.tree_map(lambda a: jnp.tile(a, n_g), cast(params)) if per_terrain
                else broadcast(cast(params), n_g * n_t))
    m = evaluate(scenario, gains_b, params_b, terr_b, cfg=cfg, across_processes=True)
    shape = tuple(len(a.values) for a in axes)
    per = lambda v: np.asarray(v).reshape(n_g, n_t)
    J = per(m["objective"])
    failed = per(m["failed"])
    out = {"axes": [{"gain": a.label, "values": a.values.tolist()} for a in axes],
           "mean_objective": J.mean(axis=1).reshape(shape),
           "failures": failed.sum(axis=1).reshape(shape), "terrains": n_t}
    for k in scenario.rover.tuning.terms[:4]:
        v = np.where(failed, np.nan, per(m[k]))
        with np.errstate(all="ignore"):
            out[k] = np.nanmean(v, axis=1).reshape(shape)
    best = int(np.argmin(J.mean(axis=1)))
    out["best"] = {a.label: float(v) for a, v in zip(axes, points[best])}
    return out
