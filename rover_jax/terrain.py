"""Terrain as data: a height profile on a uniform grid, interpolated C^2 (docs/model.md section 5).

A `Terrain` is a pytree of arrays, so a batch of terrains (same grid length N, a leading
batch axis on every leaf) goes through `jax.vmap` like any other argument, and `jax.grad`
can differentiate through the heights as well as through x.

Generators build the grid in NumPy float64 and hand back `jnp` arrays. They all share the
keywords `length=200.0, dx=0.05, x_start=-20.0`, so by default every generator returns the
same N = 4001 points and their results can be stacked.
"""

from __future__ import annotations

import dataclasses
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError

__all__ = [
    "Terrain",
    "TerrainTable",
    "prepare",
    "TerrainSpecError",
    "TERRAIN_KINDS",
    "ISO8608_CLASSES",
    "stack_terrains",
    "height",
    "slope",
    "friction_scale",
    "flat",
    "ramp",
    "step",
    "bump",
    "sine",
    "iso8608",
    "from_profile",
    "read_profile_csv",
    "parse_terrain_spec",
]


@dataclasses.dataclass(frozen=True)
class Terrain:
    """Height profile h(x) on a uniform grid, with a friction multiplier per grid point.

    x0: () x of the first grid point [m]
    dx: () grid spacing [m]
    heights: (N,) ground height at x0 + i dx [m]
    mu_scale: (N,) multiplier on the rover's own mu [1] (1.0 = nominal)
    A batch has a leading axis on every leaf.
    """

    x0: jax.Array
    dx: jax.Array
    heights: jax.Array
    mu_scale: jax.Array


jax.tree_util.register_dataclass(
    Terrain, data_fields=["x0", "dx", "heights", "mu_scale"], meta_fields=[]
)


@dataclasses.dataclass(frozen=True)
class TerrainTable:
    """A `Terrain` made ready for many reads (`prepare`): the interpolant's polynomial
    coefficients per grid cell, so one read gathers six numbers and runs Horner's rule.

    x0, dx, mu_scale: as in `Terrain`; coeffs: (6, N - 1) coefficients a_k of each cell's
    quintic in s = t - 1/2 (`_cell_coefficients`); a batch has leading axes. Every evaluation
    function takes either form and gives the same values to rounding; a rollout prepares its
    terrain once.
    """

    x0: jax.Array
    dx: jax.Array
    coeffs: jax.Array
    mu_scale: jax.Array


jax.tree_util.register_dataclass(
    TerrainTable, data_fields=["x0", "dx", "coeffs", "mu_scale"], meta_fields=[]
)


class TerrainSpecError(InputError):
    """A terrain spec string (or the profile file it names) is malformed; message is one line."""


# G_d(n0) of the ISO 8608 road classes [m^3], n0 = 0.1 cycles/m.
ISO8608_CLASSES = {
    "A": 16e-6,
    "B": 64e-6,
    "C": 256e-6,
    "D": 1024e-6,
    "E": 4096e-6,
    "F": 16384e-6,
    "G": 65536e-6,
    "H": 262144e-6,
}
ISO8608_N0 = 0.1

TERRAIN_KINDS = (
    "flat | sine:AMPLITUDE,WAVELENGTH | iso8608:CLASS,SEED (CLASS in A..H) | file:PATH "
    "(CSV of x,h) | ramp:SLOPE | step:HEIGHT,X | bump:HEIGHT,WIDTH,X  (SI units: m)"
)


def stack_terrains(terrains: list[Terrain]) -> Terrain:
    """Stack terrains of equal grid length into one batched Terrain (leading batch axis)."""
    if not terrains:
        raise ValueError("stack_terrains needs at least one terrain")
    sizes = {int(np.shape(t.heights)[-1]) for t in terrains}
    if len(sizes) != 1:
        raise ValueError(f"terrains have different grid lengths {sorted(sizes)}; cannot stack")
    return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *terrains)


# ---------------------------------------------------------------------------------------------
# Evaluation (pure jnp: jit, vmap and grad safe)


def prepare(terrain: Terrain | TerrainTable) -> TerrainTable:
    """The coefficient table of `terrain` (unchanged if it is one already): O(N) work once,
    differentiable in the heights, against four gathers and the Hermite data per read."""
    if isinstance(terrain, TerrainTable):
        return terrain
    n = terrain.heights.shape[-1]
    i = jnp.arange(n - 1)
    coeffs = jnp.stack(_cell_coefficients(*_node_data(terrain.heights, i)), axis=-2)
    return TerrainTable(terrain.x0, terrain.dx, coeffs, terrain.mu_scale)


def _cell(terrain: Terrain | TerrainTable, x):
    """Cell index i (int) and local coordinate t in [0, 1] of x, clamped into the grid."""
    n = terrain.mu_scale.shape[-1]
    # Clamping x (rather than the cell coordinate afterwards) is what gives the constant
    # extension beyond the edges a zero, finite derivative: clip's gradient is 0 outside.
    x_end = terrain.x0 + (n - 1) * terrain.dx
    u = (jnp.clip(x, terrain.x0, x_end) - terrain.x0) / terrain.dx
    # floor carries no gradient; the derivative flows through t only, and C^1 continuity
    # makes the choice of cell at a node irrelevant to the value and first derivative.
    i = jnp.clip(jnp.floor(u), 0, n - 2).astype(jnp.int32)
    t = u - i
    return i, t


def _node_data(heights, i):
    """Quintic Hermite data of cell i: values, slopes and curvatures (in cell units) at its two
    ends, from the four neighbouring heights."""
    n = heights.shape[-1]
    im1 = jnp.clip(i - 1, 0, n - 1)
    ip2 = jnp.clip(i + 2, 0, n - 1)
    hm, h0, h1, hp = (heights[..., j] for j in (im1, i, i + 1, ip2))
    # Central differences; zero slope and curvature at the two edge nodes, so the curve joins
    # the constant extension outside the grid C^2.
    left_inside = i > 0
    right_inside = i + 1 < n - 1
    m0 = jnp.where(left_inside, 0.5 * (h1 - hm), 0.0)
    c0 = jnp.where(left_inside, h1 - 2.0 * h0 + hm, 0.0)
    m1 = jnp.where(right_inside, 0.5 * (hp - h0), 0.0)
    c1 = jnp.where(right_inside, hp - 2.0 * h1 + h0, 0.0)
    return h0, m0, c0, h1, m1, c1


def _cell_coefficients(h0, m0, c0, h1, m1, c1):
    """Coefficients a_0..a_5 of the cell's quintic Hermite interpolant as a polynomial in the
    centred coordinate s = t - 1/2 (|s| <= 1/2), from its end data (`_node_data`).

    Why this form: evaluated by Horner's rule it costs a fifth of the Hermite basis form, whose
    three outputs (value, slope, curvature) share so many terms that XLA's CPU backend emits
    them as one unvectorised loop (12 ns a read against 2.5 ns, measured); centring on the
    cell keeps the float32 rounding that of the Hermite form (the monomial basis in t loses a
    factor 4 on the curvature).
    """
    # The Hermite basis expanded about t = 1/2 (exact binary fractions).
    q, mp, md, cs, cd = h1 - h0, m0 + m1, m0 - m1, c0 + c1, c0 - c1
    a0 = 0.5 * (h0 + h1) + 0.15625 * md + 0.015625 * cs
    a1 = 1.875 * q - 0.4375 * mp - 0.03125 * cd
    a2 = -0.75 * md - 0.125 * cs
    a3 = -5.0 * q + 2.5 * mp + 0.25 * cd
    a4 = 0.5 * md + 0.25 * cs
    a5 = 6.0 * q - 3.0 * mp - 0.5 * cd
    return a0, a1, a2, a3, a4, a5


def _read(terrain: Terrain | TerrainTable, x):
    """Centred coordinate s and the six coefficients of the cell of x."""
    i, t = _cell(terrain, x)
    if isinstance(terrain, TerrainTable):
        a = tuple(terrain.coeffs[k][i] for k in range(6))
    else:
        a = _cell_coefficients(*_node_data(terrain.heights, i))
    return t - 0.5, a


def _horner(s, a0, a1, a2, a3, a4, a5):
    return a0 + s * (a1 + s * (a2 + s * (a3 + s * (a4 + s * a5))))


def height(terrain: Terrain | TerrainTable, x) -> jax.Array:
    """Ground height h(x) [m] at scalar x [m]: quintic Hermite interpolation on the grid.

    Node slopes and curvatures are central differences (zero at the two edge nodes, where
    the curve joins the constant extension outside the grid), so h is C^2 everywhere: the
    wheels' accelerations, which contain h'', are continuous, and integrators keep their
    order and gradients their accuracy on sampled terrain. Only the four neighbouring
    heights (or one cell's coefficients) are gathered, so cost does not grow with N.
    """
    s, a = _read(terrain, x)
    return _horner(s, *a)


def height_taylor(terrain: Terrain | TerrainTable, x):
    """(h, h', h'') of `height` at scalar x, from one cell's data: what the rover kinematics
    needs to place a wheel and differentiate its position twice without re-reading the grid."""
    n = terrain.mu_scale.shape[-1]
    s, (a0, a1, a2, a3, a4, a5) = _read(terrain, x)
    value = _horner(s, a0, a1, a2, a3, a4, a5)
    d1 = a1 + s * (2.0 * a2 + s * (3.0 * a3 + s * (4.0 * a4 + s * (5.0 * a5))))
    d2 = 2.0 * a2 + s * (6.0 * a3 + s * (12.0 * a4 + s * (20.0 * a5)))
    # Outside the grid the profile is the constant edge height.
    x_end = terrain.x0 + (n - 1) * terrain.dx
    inside = (x >= terrain.x0) & (x <= x_end)
    return (value, jnp.where(inside, d1 / terrain.dx, 0.0),
            jnp.where(inside, d2 / terrain.dx**2, 0.0))


def slope(terrain: Terrain | TerrainTable, x) -> jax.Array:
    """dh/dx [1] at scalar x, by autodiff of `height`."""
    return jax.grad(height, argnums=1)(terrain, x)


def friction_scale(terrain: Terrain | TerrainTable, x) -> jax.Array:
    """Friction multiplier [1] at scalar x: piecewise-linear in mu_scale, clamped at the edges."""
    i, t = _cell(terrain, x)
    s = terrain.mu_scale
    return (1 - t) * s[i] + t * s[i + 1]


# ---------------------------------------------------------------------------------------------
# Generators (NumPy float64, then jnp)


def _grid(length: float, dx: float, x_start: float) -> np.ndarray:
    if not (dx > 0 and length > 0):
        raise ValueError(f"grid needs length > 0 and dx > 0, got length={length}, dx={dx}")
    n = int(round(length / dx)) + 1
    return x_start + dx * np.arange(n, dtype=np.float64)


def _make(x: np.ndarray, h: np.ndarray, mu_scale) -> Terrain:
    mu = np.broadcast_to(np.asarray(mu_scale, dtype=np.float64), x.shape)
    return Terrain(
        x0=jnp.asarray(x[0]),
        dx=jnp.asarray(x[1] - x[0]),
        heights=jnp.asarray(h),
        mu_scale=jnp.asarray(np.array(mu)),
    )


def _smooth_window(s: np.ndarray, width: float) -> np.ndarray:
    """0 for s <= 0, 1 for s >= width, a half-cosine (C^1) in between."""
    if width <= 0:
        return (s >= 0).astype(np.float64)
    u = np.clip(s / width, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def flat(*, mu_scale=1.0, length: float = 200.0, dx: float = 0.05, x_start: float = -20.0):
    """Level ground at h = 0."""
    x = _grid(length, dx, x_start)
    return _make(x, np.zeros_like(x), mu_scale)


def ramp(slope: float, x_begin: float = 2.0, *, mu_scale=1.0, length: float = 200.0,
         dx: float = 0.05, x_start: float = -20.0):
    """Level until x_begin, then a constant grade `slope` [m/m]; the corner is rounded C^1
    over +-0.25 m so the tyre does not see a kink."""
    x = _grid(length, dx, x_start)
    w = 0.25
    s = x - x_begin
    h = np.where(s >= w, s, np.where(s <= -w, 0.0, (s + w) ** 2 / (4 * w)))
    return _make(x, slope * h, mu_scale)


def step(height: float, x_step: float, smoothing: float = 0.05, *, mu_scale=1.0,
         length: float = 200.0, dx: float = 0.05, x_start: float = -20.0):
    """A step of `height` [m] at x_step, smoothed as a tanh over `smoothing` [m]."""
    x = _grid(length, dx, x_start)
    if smoothing > 0:
        h = 0.5 * height * (1.0 + np.tanh((x - x_step) / smoothing))
    else:
        h = np.where(x >= x_step, height, 0.0)
    return _make(x, h, mu_scale)


def bump(height: float, width: float, x_center: float, *, mu_scale=1.0, length: float = 200.0,
         dx: float = 0.05, x_start: float = -20.0):
    """A raised-cosine bump of `height` [m] and base `width` [m] centred at x_center."""
    x = _grid(length, dx, x_start)
    s = (x - x_center) / width
    h = np.where(np.abs(s) < 0.5, 0.5 * height * (1.0 + np.cos(2 * np.pi * s)), 0.0)
    return _make(x, h, mu_scale)


def sine(amplitude: float, wavelength: float, x_begin: float = 0.0, *, mu_scale=1.0,
         length: float = 200.0, dx: float = 0.05, x_start: float = -20.0):
    """Zero until x_begin, then amplitude sin(2 pi (x - x_begin) / wavelength), with the
    amplitude faded in over the first wavelength so the start is smooth."""
    x = _grid(length, dx, x_start)
    s = x - x_begin
    h = amplitude * _smooth_window(s, wavelength) * np.sin(2 * np.pi * s / wavelength)
    return _make(x, np.where(s > 0, h, 0.0), mu_scale)


def iso8608(road_class: str, seed: int, x_begin: float = 2.0, *, fade: float = 3.0,
            n_min: float = 0.01, n_max: float = 10.0, mu_scale=1.0, length: float = 200.0,
            dx: float = 0.05, x_start: float = -20.0):
    """Random rough ground with the ISO 8608 displacement PSD G_d(n) = G_d(n0) (n/n0)^-2.

    Sum of cosines h(x) = sum_k sqrt(2 G_d(n_k) dn) cos(2 pi n_k x + phi_k) with phases
    phi_k ~ U(0, 2 pi) from `np.random.default_rng(seed)`, and n_k = k / length (so dn =
    1 / length and the profile does not repeat inside the grid) for n_min <= n_k <=
    min(n_max, Nyquist). The variance is the integral of G_d over that band,
    G_d(n0) n0^2 (1/n_min - 1/n_max). The phases depend only on the seed and the grid, so the
    same seed gives the same shape for every class, scaled by sqrt(G_d(n0)).
    Zero before x_begin, faded in (half-cosine) over `fade` [m].
    """
    cls = str(road_class).upper()
    if cls not in ISO8608_CLASSES:
        raise ValueError(f"ISO 8608 class must be one of A..H, got {road_class!r}")
    x = _grid(length, dx, x_start)
    span = x[-1] - x[0]
    dn = 1.0 / span
    n_top = min(n_max, 0.5 / dx)
    k = np.arange(max(1, math.ceil(n_min / dn - 1e-9)), math.floor(n_top / dn + 1e-9) + 1)
    n = k * dn
    amp = np.sqrt(2.0 * ISO8608_CLASSES[cls] * (n / ISO8608_N0) ** -2 * dn)
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0.0, 2 * np.pi, size=n.shape)
    # With n_k = k / length on a grid of M = N - 1 cells over that length, the cosine sum is
    # exactly an inverse real DFT of size M (then periodic: h[N-1] = h[0]).
    m = x.size - 1
    coef = np.zeros(m // 2 + 1, dtype=np.complex128)
    coef[k] = 0.5 * m * amp * np.exp(1j * phase)
    if m % 2 == 0 and k.size and k[-1] == m // 2:  # the Nyquist term is real in a DFT
        coef[m // 2] = m * amp[-1] * np.cos(phase[-1])
    h = np.fft.irfft(coef, n=m)
    h = np.append(h, h[0])
    h *= _smooth_window(x - x_begin, fade)
    return _make(x, h, mu_scale)


def from_profile(x, h, *, dx: float = 0.05, mu_scale=1.0) -> Terrain:
    """Resample an arbitrary profile (x strictly increasing, finite) onto a uniform grid of
    spacing dx spanning [x[0], x[-1]] by linear interpolation."""
    x = np.asarray(x, dtype=np.float64).ravel()
    h = np.asarray(h, dtype=np.float64).ravel()
    if x.shape != h.shape or x.size < 2:
        raise ValueError("profile needs x and h of the same length, at least 2 points")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(h))):
        raise ValueError("profile has a non-finite value")
    if np.any(np.diff(x) <= 0):
        raise ValueError("profile x is not strictly increasing")
    n = max(2, int(math.ceil((x[-1] - x[0]) / dx - 1e-9)) + 1)
    grid = x[0] + dx * np.arange(n, dtype=np.float64)
    return _make(grid, np.interp(grid, x, h), mu_scale)


def read_profile_csv(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Read (x, h) from a CSV: header `x,h` (any order, extra columns ignored) or two
    columns without header; `#` lines are comments. Raises TerrainSpecError."""
    where = f"terrain file {path!r}"
    if not os.path.isfile(path):
        raise TerrainSpecError(f"{where}: no such file")
    with open(path, encoding="utf-8-sig") as fh:
        lines = [ln.strip() for ln in fh]
    rows = [(no, ln) for no, ln in enumerate(lines, 1) if ln and not ln.startswith("#")]
    if not rows:
        raise TerrainSpecError(f"{where}: empty file")
    cols = (0, 1)
    first = [c.strip().strip('"').lower() for c in rows[0][1].split(",")]
    try:
        [float(c) for c in first]
    except ValueError:
        if "x" not in first or "h" not in first:
            raise TerrainSpecError(f"{where}: header {rows[0][1]!r} needs columns x and h")
        cols = (first.index("x"), first.index("h"))
        rows = rows[1:]
    xs, hs = [], []
    for no, ln in rows:
        cells = ln.split(",")
        if len(cells) <= max(cols):
            raise TerrainSpecError(f"{where}: line {no}: expected x,h, got {ln!r}")
        try:
            xs.append(float(cells[cols[0]]))
            hs.append(float(cells[cols[1]]))
        except ValueError:
            raise TerrainSpecError(f"{where}: line {no}: not a number in {ln!r}") from None
    x, h = np.array(xs), np.array(hs)
    if x.size < 2:
        raise TerrainSpecError(f"{where}: needs at least 2 points, has {x.size}")
    bad = np.flatnonzero(~(np.isfinite(x) & np.isfinite(h)))
    if bad.size:
        raise TerrainSpecError(f"{where}: data row {bad[0] + 1}: NaN or infinite value")
    dec = np.flatnonzero(np.diff(x) <= 0)
    if dec.size:
        raise TerrainSpecError(
            f"{where}: data row {dec[0] + 2}: x = {float(x[dec[0] + 1])!r} is not greater than "
            f"the previous {float(x[dec[0]])!r} (x must be strictly increasing)"
        )
    return x, h


# ---------------------------------------------------------------------------------------------
# Spec strings (the command line's --terrain)


def _numbers(spec: str, args: str, names: tuple[str, ...]) -> list[float]:
    parts = [p.strip() for p in args.split(",")] if args.strip() else []
    if len(parts) != len(names):
        raise TerrainSpecError(
            f"terrain spec {spec!r}: expected {len(names)} number(s) {','.join(names)}, "
            f"got {len(parts)}"
        )
    values = []
    for name, p in zip(names, parts):
        try:
            v = float(p)
        except ValueError:
            raise TerrainSpecError(f"terrain spec {spec!r}: {name} {p!r} is not a number") from None
        if not math.isfinite(v):
            raise TerrainSpecError(f"terrain spec {spec!r}: {name} {p!r} is not finite")
        values.append(v)
    return values


def parse_terrain_spec(spec: str, **grid) -> Terrain:
    """Build a Terrain from a spec string (see TERRAIN_KINDS); `grid` passes length, dx,
    x_start (and mu_scale) on to the generator. Raises TerrainSpecError on a bad spec."""
    text = str(spec).strip()
    kind, _, args = text.partition(":")
    kind = kind.strip().lower()
    if kind == "flat":
        if args.strip():
            raise TerrainSpecError(f"terrain spec {spec!r}: flat takes no numbers")
        return flat(**grid)
    if kind == "sine":
        amplitude, wavelength = _numbers(spec, args, ("AMPLITUDE", "WAVELENGTH"))
        if amplitude < 0:
            raise TerrainSpecError(f"terrain spec {spec!r}: AMPLITUDE must be >= 0")
        if wavelength <= 0:
            raise TerrainSpecError(f"terrain spec {spec!r}: WAVELENGTH must be > 0")
        return sine(amplitude, wavelength, **grid)
    if kind == "iso8608":
        parts = [p.strip() for p in args.split(",")] if args.strip() else []
        if len(parts) != 2:
            raise TerrainSpecError(
                f"terrain spec {spec!r}: expected CLASS,SEED (e.g. iso8608:C,0), got {len(parts)} value(s)"
            )
        cls, seed = parts[0].upper(), parts[1]
        if cls not in ISO8608_CLASSES:
            raise TerrainSpecError(f"terrain spec {spec!r}: class {parts[0]!r} is not one of A..H")
        try:
            seed_int = int(seed)
        except ValueError:
            raise TerrainSpecError(f"terrain spec {spec!r}: SEED {seed!r} is not an integer") from None
        if seed_int < 0:
            raise TerrainSpecError(f"terrain spec {spec!r}: SEED must be >= 0")
        return iso8608(cls, seed_int, **grid)
    if kind == "file":
        path = args.strip()
        if not path:
            raise TerrainSpecError(f"terrain spec {spec!r}: file: needs a PATH")
        x, h = read_profile_csv(path)
        kw = {k: v for k, v in grid.items() if k in ("dx", "mu_scale")}
        return from_profile(x, h, **kw)
    if kind == "ramp":
        (grade,) = _numbers(spec, args, ("SLOPE",))
        return ramp(grade, **grid)
    if kind == "step":
        h, x = _numbers(spec, args, ("HEIGHT", "X"))
        return step(h, x, **grid)
    if kind == "bump":
        h, w, x = _numbers(spec, args, ("HEIGHT", "WIDTH", "X"))
        if w <= 0:
            raise TerrainSpecError(f"terrain spec {spec!r}: WIDTH must be > 0")
        return bump(h, w, x, **grid)
    raise TerrainSpecError(f"terrain spec {spec!r}: unknown kind {kind!r}; expected {TERRAIN_KINDS}")
