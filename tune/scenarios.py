"""Scenarios: a desired task motion, a terrain distribution and a duration.

A terrain batch is one `rover_jax.Terrain` pytree with a leading batch axis (every generator
shares the grid `GRID`, so the profiles stack). Sample i of a batch drawn with seed s comes
from `np.random.default_rng([s, i])` alone, so a sample is the same whether it is drawn in a
batch of 8 or in chunk 37 of a Monte Carlo run: chunking and resuming cannot change it.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from rover_jax import rovers
from rover_jax import terrain as T
from rover_jax import trajectories as TR
from rover_jax.four_wheel import FOUR_WHEEL
from rover_jax.planar import PLANAR
from rover_jax.planar import controller as C
from rover_jax.planar.params import Params
from rover_jax.planar.statics import initial_state, static_equilibrium
from rover_jax.rovers import RoverModel

# 30 m of ground from x = -10 m (601 points): the rover moves at most a few metres, and a
# short grid keeps a batch of 10^4 terrains at 5 MB.
GRID = dict(length=30.0, dx=0.05, x_start=-10.0)

# Seed streams: terrains and parameter samples of the same (seed, index) must not share
# random numbers.
TERRAIN_STREAM, PARAM_STREAM, POSTERIOR_STREAM = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class TerrainDistribution:
    """Mixture of ground kinds, each drawn with probability proportional to its weight.

    iso: ISO 8608 classes (uniform among them) starting at x_begin ~ U(feature_x);
    bump: raised-cosine bump, height ~ U(bump_height) [m], base width ~ U(bump_width) [m];
    step: smoothed step up, height ~ U(step_height) [m]; flat: level ground.
    Every sample also gets a friction multiplier mu_scale ~ U(mu_scale) on the whole ground
    (Terrain.mu_scale multiplies the rover's own mu).
    """

    iso: float = 0.5
    bump: float = 0.2
    step: float = 0.1
    flat: float = 0.2
    iso_classes: tuple[str, ...] = ("B", "C", "D")
    bump_height: tuple[float, float] = (0.01, 0.03)
    bump_width: tuple[float, float] = (0.6, 1.2)
    step_height: tuple[float, float] = (0.005, 0.02)
    feature_x: tuple[float, float] = (0.3, 1.0)
    mu_scale: tuple[float, float] = (0.8, 1.0)

    def kinds(self):
        w = np.array([self.iso, self.bump, self.step, self.flat], float)
        if np.any(w < 0) or w.sum() <= 0:
            raise ValueError("terrain weights must be >= 0 and not all zero")
        return ("iso", "bump", "step", "flat"), w / w.sum()


def sample_terrain(dist: TerrainDistribution, seed: int, index: int) -> T.Terrain:
    """The terrain of sample `index` of stream `seed` (NumPy float64 leaves as jnp)."""
    rng = np.random.default_rng([int(seed), int(index), TERRAIN_STREAM])
    names, p = dist.kinds()
    kind = names[rng.choice(len(names), p=p)]
    mu = float(rng.uniform(*dist.mu_scale))
    x = float(rng.uniform(*dist.feature_x))
    if kind == "iso":
        cls = dist.iso_classes[rng.integers(len(dist.iso_classes))]
        return T.iso8608(cls, int(rng.integers(2**31)), x_begin=x, fade=1.0, mu_scale=mu, **GRID)
    if kind == "bump":
        return T.bump(float(rng.uniform(*dist.bump_height)), float(rng.uniform(*dist.bump_width)),
                      x + 0.5, mu_scale=mu, **GRID)
    if kind == "step":
        return T.step(float(rng.uniform(*dist.step_height)), x, mu_scale=mu, **GRID)
    return T.flat(mu_scale=mu, **GRID)


def terrain_batch(dist: TerrainDistribution, seed: int, indices: Sequence[int] | int,
                  dtype=jnp.float32) -> T.Terrain:
    """A batched Terrain of the samples `indices` (or range(indices)) of stream `seed`."""
    indices = range(indices) if isinstance(indices, int) else indices
    batch = T.stack_terrains([sample_terrain(dist, seed, i) for i in indices])
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), batch)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Desired motion from rest: X moves by move_X [m] and z_ee by move_z [m] (quintics over
    [t0, t0 + move_time]); theta_d = 0 (pitch is not controllable through the tractions on
    level ground, docs/controller.md), so the pitch error is the pitch the motion and the
    ground cause. duration [s] at control period dt [s]; records every record_every periods
    (lift-off, effort and the Monte Carlo bands are read from them)."""

    name: str = "short"
    rover: RoverModel = PLANAR
    duration: float = 2.0
    dt: float = 1e-3
    move_X: float = 0.3
    move_z: float = 0.05
    t0: float = 0.2
    move_time: float = 1.5
    record_every: int = 20
    terrain: TerrainDistribution = TerrainDistribution()

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))

    def trajectory(self, params: Params, dtype=jnp.float32) -> TR.Trajectory:
        """The desired task trajectory, starting at the rest task of `params` on flat ground."""
        ref = static_equilibrium(params)
        s = initial_state(params)
        flat = T.flat(**GRID)
        kin = C.controller_model(params, ref, flat, s.q, s.qd)[0]
        x0 = C.task(kin, s.q, s.qd)[0]
        delta = jnp.asarray([self.move_X, 0.0, self.move_z], dtype)
        return TR.combine(TR.constant(jnp.asarray(x0, dtype), dtype),
                          TR.polynomial_move(jnp.zeros(3, dtype), delta,
                                             jnp.asarray(self.t0, dtype),
                                             jnp.asarray(self.move_time, dtype), dtype))


@dataclasses.dataclass(frozen=True)
class FourWheelScenario:
    """The four-wheel rover (docs/model.md 9) from rest at the origin: quintic moves of X by
    move_X and Y by move_Y [m] over [t0, t0 + move_time] with yaw held at 0 (path "crab", the
    paper's Figs 14-15 manoeuvre scaled), or along `rover_jax.four_wheel.controller.quarter_turn`
    (path "turn": straight, 90-degree left turn of minimum radius turn_radius, straight; yaw
    follows the path). The ground is flat (the model moves in the plane); the terrain
    distribution varies its friction scale. substeps: integrator steps per 1 ms control
    period (1: measured on the short crab move, three friction samples and K_F 200 and 400,
    1 and 8 substeps give the same peak torques and rms task errors within 0.2%)."""

    name: str = "short"
    rover: RoverModel = FOUR_WHEEL
    path: str = "crab"
    duration: float = 2.0
    dt: float = 1e-3
    substeps: int = 1
    move_X: float = 0.6
    move_Y: float = 0.4
    turn_radius: float = 2.0
    t0: float = 0.2
    move_time: float = 1.5
    record_every: int = 20
    terrain: TerrainDistribution = TerrainDistribution(iso=0.0, bump=0.0, step=0.0, flat=1.0,
                                                       mu_scale=(0.6, 1.0))

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.dt))

    def trajectory(self, params, dtype=jnp.float32) -> TR.Trajectory:
        from rover_jax.four_wheel import controller as FC

        if self.path == "crab":
            return FC.crab_manoeuvre(self.move_X, self.move_Y, self.t0, self.move_time, dtype)
        if self.path == "turn":
            return FC.quarter_turn(self.turn_radius, 1.5, self.t0, self.move_time,
                                   t_end=self.duration + 1.0, dtype=dtype)
        raise ValueError(f"unknown four-wheel path '{self.path}' (known: crab, turn)")


FOUR_WHEEL_SCENARIOS = {
    # the tests' size: 2 s, a 0.6 m x 0.4 m crab move
    "short": FourWheelScenario(),
    # the paper's Figs 14-15 manoeuvre: X by 3 m and Y by 2 m over 6 s, 8 s in all
    "paper": FourWheelScenario(name="paper", duration=8.0, move_X=3.0, move_Y=2.0, t0=0.5,
                               move_time=6.0, record_every=50),
    # a curved path that needs steering: the quarter turn of `rover-jax reproduce`
    "turn": FourWheelScenario(name="turn", path="turn", duration=12.0, t0=0.5,
                              move_time=10.0, record_every=50),
}

SCENARIOS = {
    # the tests' and notebooks' size: 2 s, a 0.3 m move and a 5 cm arm rise
    "short": Scenario(),
    # the paper's motion scale: 10 s, X by 3 m over 6 s, z_ee by 15 cm
    "paper": Scenario(name="paper", duration=10.0, move_X=3.0, move_z=0.15, t0=0.5,
                      move_time=6.0, record_every=50),
}


# The named scenarios of each rover model.
_TABLES = {PLANAR.name: SCENARIOS, FOUR_WHEEL.name: FOUR_WHEEL_SCENARIOS}


def get_scenario(name: str, rover: "str | RoverModel" = "planar", **overrides):
    """The scenario `name` of a rover (a model or its name), with `overrides` of its fields."""
    model = rovers.get(rover)
    table = _TABLES[model.name]
    if name not in table:
        raise KeyError(f"unknown {model.name} scenario '{name}' (known: {', '.join(table)})")
    changes = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(table[name], **changes)
