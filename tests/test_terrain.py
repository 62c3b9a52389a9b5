import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rover_jax import terrain as T


def _grid_x(ter):
    return np.asarray(ter.x0) + np.asarray(ter.dx) * np.arange(ter.heights.shape[-1])


def test_default_grid_is_shared():
    for ter in [T.flat(), T.ramp(0.1), T.step(0.1, 5.0), T.bump(0.1, 1.0, 5.0),
                T.sine(0.05, 2.0), T.iso8608("C", 0)]:
        assert ter.heights.shape == (4001,)
        assert float(ter.x0) == -20.0 and float(ter.dx) == pytest.approx(0.05)
        assert ter.heights.dtype == jnp.float64


def test_reproduces_nodes_and_smooth_function():
    ter = T.iso8608("D", 3)
    xg = _grid_x(ter)
    idx = np.arange(5, 4000, 37)
    h = jax.vmap(lambda x: T.height(ter, x))(jnp.asarray(xg[idx]))
    np.testing.assert_allclose(h, np.asarray(ter.heights)[idx], rtol=0, atol=1e-13)

    # A 2 m sine sampled at 5 cm: Catmull-Rom error is O(dx^3 h''') ~ A (2 pi dx / lam)^3 / 8.
    amp, lam = 0.1, 2.0
    ter = T.sine(amp, lam, x_begin=-100.0)  # fully faded in over the grid
    xq = jnp.linspace(0.013, 50.0, 2001)
    hq = jax.vmap(lambda x: T.height(ter, x))(xq)
    exact = amp * np.sin(2 * np.pi * (np.asarray(xq) + 100.0) / lam)
    err = np.max(np.abs(hq - exact))
    assert err < 1e-3 * amp, err
    dh = jax.vmap(lambda x: T.slope(ter, x))(xq)
    dexact = amp * 2 * np.pi / lam * np.cos(2 * np.pi * (np.asarray(xq) + 100.0) / lam)
    # slope error ~ h''' dx^2 / 6 (central-difference node slopes): 0.4 % of A k here
    assert np.max(np.abs(dh - dexact)) < 1e-2 * amp * 2 * np.pi / lam


def test_c1_at_nodes_and_finite_second_derivative():
    ter = T.iso8608("E", 1)
    xg = _grid_x(ter)
    f = lambda x: T.height(ter, x)
    eps = 1e-7
    for i in [0, 1, 2, 400, 1000, 2500, 3999, 4000]:
        xn = xg[i]
        left = jax.grad(f)(jnp.asarray(xn - eps))
        right = jax.grad(f)(jnp.asarray(xn + eps))
        at = jax.grad(f)(jnp.asarray(xn))
        scale = 1.0 + abs(float(at))
        assert abs(float(left - right)) < 1e-4 * scale
        assert abs(float(left - at)) < 1e-4 * scale
    d2 = jax.vmap(jax.grad(jax.grad(f)))
    xs = jnp.concatenate([jnp.asarray(xg[::50]), jnp.array([-1e3, -20.0, 180.0, 1e3, 33.3])])
    assert np.all(np.isfinite(d2(xs)))
    assert np.all(np.isfinite(jax.vmap(jax.grad(f))(xs)))


def test_constant_extension_outside_grid():
    ter = T.ramp(0.1, x_begin=0.0)
    h_end = float(ter.heights[-1])
    for x in [180.0, 181.0, 1e4]:
        assert float(T.height(ter, x)) == pytest.approx(h_end, abs=1e-12)
        assert float(T.slope(ter, x)) == pytest.approx(0.0, abs=1e-9)  # edge slope is zero
    assert float(T.height(ter, -50.0)) == 0.0 and float(T.slope(ter, -50.0)) == 0.0
    assert float(T.slope(ter, 50.0)) == pytest.approx(0.1, abs=1e-12)


def test_slope_matches_central_difference_and_grad_wrt_heights():
    ter = T.bump(0.2, 3.0, 10.0)
    for x in [9.0, 9.71, 10.4, 11.2]:
        fd = (T.height(ter, x + 1e-6) - T.height(ter, x - 1e-6)) / 2e-6
        assert float(T.slope(ter, x)) == pytest.approx(float(fd), rel=1e-6, abs=1e-9)
    g = jax.grad(lambda t: T.height(t, 10.0))(ter)
    assert float(g.heights.sum()) == pytest.approx(1.0, abs=1e-12)  # partition of unity


def test_vmap_over_stacked_batch_equals_loop():
    ters = [T.sine(0.05, 2.0), T.iso8608("C", 7), T.step(0.1, 3.0, mu_scale=0.5), T.flat()]
    batch = T.stack_terrains(ters)
    assert batch.heights.shape == (4, 4001)
    xs = jnp.array([-30.0, 0.3, 3.01, 7.77])
    hb = jax.vmap(T.height)(batch, xs)
    sb = jax.vmap(T.slope)(batch, xs)
    fb = jax.vmap(T.friction_scale)(batch, xs)
    for k, ter in enumerate(ters):
        assert float(hb[k]) == float(T.height(ter, xs[k]))
        assert float(sb[k]) == float(T.slope(ter, xs[k]))
        assert float(fb[k]) == float(T.friction_scale(ter, xs[k]))
    # Compiled against compiled: XLA may contract a multiply-add into one FMA where eager
    # dispatch rounds twice, so eager and jitted values can differ in the last bit.
    jitted = jax.jit(jax.vmap(T.height, in_axes=(0, None)))
    single = jax.jit(T.height)
    np.testing.assert_array_equal(jitted(batch, 5.0), [single(t, 5.0) for t in ters])


def test_friction_scale_linear_and_clamped():
    ter = T.flat()
    mu = np.where(_grid_x(ter) < 10.0, 1.0, 0.5)
    ter = T.Terrain(ter.x0, ter.dx, ter.heights, jnp.asarray(mu))
    assert float(T.friction_scale(ter, 5.0)) == 1.0
    assert float(T.friction_scale(ter, 9.975)) == pytest.approx(0.75)
    assert float(T.friction_scale(ter, 1e3)) == 0.5
    assert float(T.friction_scale(ter, -1e3)) == 1.0


def test_generators_shapes_of_profile():
    x = _grid_x(T.flat())
    st = np.asarray(T.step(0.2, 5.0).heights)
    assert st[x < 4.5].max() < 1e-6 and st[x > 5.5].min() > 0.2 - 1e-6
    bp = np.asarray(T.bump(0.3, 2.0, 8.0).heights)
    assert bp.max() == pytest.approx(0.3) and np.all(bp[np.abs(x - 8.0) > 1.0] == 0)
    sn = np.asarray(T.sine(0.1, 4.0, x_begin=1.0).heights)
    assert np.all(sn[x <= 1.0] == 0) and np.abs(sn[x > 5.0]).max() == pytest.approx(0.1, abs=1e-4)
    rp = np.asarray(T.ramp(0.2, x_begin=2.0).heights)
    assert np.all(rp[x < 1.7] == 0)
    np.testing.assert_allclose(rp[x > 3.0], 0.2 * (x[x > 3.0] - 2.0), atol=1e-12)


# ---------------------------------------------------------------------------------------------
# ISO 8608


def test_iso8608_seeded_and_class_scaling():
    a = np.asarray(T.iso8608("C", 11).heights)
    b = np.asarray(T.iso8608("C", 11).heights)
    c = np.asarray(T.iso8608("C", 12).heights)
    d = np.asarray(T.iso8608("D", 11).heights)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 1e-3
    assert np.var(d) / np.var(a) == pytest.approx(4.0, rel=1e-12)
    x = _grid_x(T.flat())
    assert np.all(a[x <= 2.0] == 0.0)


@pytest.mark.parametrize("cls", ["A", "C", "E", "H"])
def test_iso8608_variance_matches_class(cls):
    # Variance = integral of G_d over [n_min, n_max] = G_d(n0) n0^2 (1/n_min - 1/n_max).
    # Averaged over seeds on the part of the profile after the fade-in.
    g0 = T.ISO8608_CLASSES[cls]
    n_min, n_max = 0.05, 10.0
    expected = g0 * 0.1**2 * (1 / n_min - 1 / n_max)
    x = _grid_x(T.flat())
    var = np.mean([
        np.var(np.asarray(T.iso8608(cls, s, n_min=n_min).heights)[x > 6.0]) for s in range(8)
    ])
    assert var == pytest.approx(expected, rel=0.25)


def test_iso8608_empirical_psd_matches_gd():
    # Profile over the whole grid (no fade), periodogram averaged over octave bands.
    ter = T.iso8608("D", 5, x_begin=-1e3, length=400.0)
    h = np.asarray(ter.heights)[:-1]  # one period of the k / length frequencies
    dx = float(ter.dx)
    n_pts = h.size
    spec = np.fft.rfft(h)
    n = np.fft.rfftfreq(n_pts, dx)
    psd = 2.0 * np.abs(spec) ** 2 * dx / n_pts  # one-sided, [m^3]
    n, psd = n[1:], psd[1:]
    gd = T.ISO8608_CLASSES["D"] * (n / 0.1) ** -2.0
    for lo in [0.05, 0.2, 1.0, 4.0]:
        band = (n >= lo) & (n < 2 * lo)
        assert psd[band].mean() == pytest.approx(gd[band].mean(), rel=0.25)
    assert psd[n > 10.0 + 1e-9].sum() == pytest.approx(0.0, abs=1e-12)


# ---------------------------------------------------------------------------------------------
# Specs


def test_parse_good_specs(tmp_path):
    np.testing.assert_array_equal(T.parse_terrain_spec("flat").heights, T.flat().heights)
    np.testing.assert_array_equal(
        T.parse_terrain_spec("sine:0.05,2").heights, T.sine(0.05, 2.0).heights)
    np.testing.assert_array_equal(
        T.parse_terrain_spec("iso8608:c,3").heights, T.iso8608("C", 3).heights)
    np.testing.assert_array_equal(T.parse_terrain_spec("ramp:0.1").heights, T.ramp(0.1).heights)
    np.testing.assert_array_equal(
        T.parse_terrain_spec("step:0.1,4").heights, T.step(0.1, 4.0).heights)
    np.testing.assert_array_equal(
        T.parse_terrain_spec("bump:0.1,2,4").heights, T.bump(0.1, 2.0, 4.0).heights)

    p = tmp_path / "prof.csv"
    p.write_text("# a profile\nx,h\n0,0\n1,0.1\n3,0.3\n")
    ter = T.parse_terrain_spec(f"file:{p}")
    assert float(ter.x0) == 0.0 and ter.heights.shape == (61,)
    assert float(T.height(ter, 2.0)) == pytest.approx(0.2, abs=1e-12)
    q = tmp_path / "nohdr.csv"
    q.write_text("0,1\n2,3\n")
    assert float(T.height(T.parse_terrain_spec(f"file:{q}"), 1.0)) == pytest.approx(2.0)


@pytest.mark.parametrize("spec, fragment", [
    ("moon", "unknown kind"),
    ("sine:0.1", "expected 2"),
    ("sine:0.1,2,3", "expected 2"),
    ("sine:a,2", "not a number"),
    ("sine:0.1,-2", "WAVELENGTH"),
    ("sine:-0.1,2", "AMPLITUDE"),
    ("sine:nan,2", "not finite"),
    ("iso8608:Z,1", "A..H"),
    ("iso8608:C", "CLASS,SEED"),
    ("iso8608:C,x", "SEED"),
    ("ramp:", "expected 1"),
    ("step:0.1", "expected 2"),
    ("bump:0.1,0,3", "WIDTH"),
    ("flat:3", "no numbers"),
    ("file:", "PATH"),
    ("file:/nonexistent/prof.csv", "no such file"),
])
def test_bad_specs(spec, fragment):
    with pytest.raises(T.TerrainSpecError) as e:
        T.parse_terrain_spec(spec)
    msg = str(e.value)
    assert "\n" not in msg and fragment in msg
    assert repr(spec) in msg or "terrain file" in msg


@pytest.mark.parametrize("body, fragment", [
    ("x,h\n0,0\n1,nan\n", "NaN"),
    ("x,h\n0,0\n1,1\n1,2\n", "strictly increasing"),
    ("x,h\n0,0\n1,abc\n", "not a number"),
    ("a,b\n0,0\n1,1\n", "needs columns x and h"),
    ("# only\n", "empty"),
])
def test_bad_profile_files(tmp_path, body, fragment):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    with pytest.raises(T.TerrainSpecError) as e:
        T.parse_terrain_spec(f"file:{p}")
    assert fragment in str(e.value) and "bad.csv" in str(e.value) and "\n" not in str(e.value)


def test_coefficient_table_equals_reads_from_heights_and_hermite_form():
    """`prepare`'s per-cell table (what rollouts read) gives the interpolant of the heights:
    the same values as reading the heights directly, and the Hermite-basis form of the NumPy
    reference (an independent derivation of the same quintic), also across the grid edges;
    batched, and for gradients with respect to the heights."""
    from bench.numpy_ref import NpTerrain

    ters = [T.iso8608("D", 3), T.bump(0.1, 0.3, 2.0, length=8.0, dx=0.02, x_start=-1.0),
            T.sine(0.05, 2.0)]
    taylor = jax.jit(jax.vmap(lambda ter, x: jnp.stack(T.height_taylor(ter, x)), (None, 0)))
    for ter in ters:
        x_end = float(ter.x0 + (ter.heights.shape[0] - 1) * ter.dx)
        xs = np.concatenate([np.random.default_rng(1).uniform(float(ter.x0) - 1.0, x_end + 1.0,
                                                              400), _grid_x(ter)[:3]])
        direct, table = taylor(ter, xs), taylor(T.prepare(ter), xs)
        reference = np.array([NpTerrain(ter).taylor(x) for x in xs])
        # Rounding only: the curvature, h'' = (cell-unit value) / dx^2, is a difference of
        # terms some 40x larger than itself on these grids, so it carries a few 1e-14.
        scale = np.max(np.abs(reference), axis=0)
        assert np.all(np.max(np.abs(table - direct), axis=0) <= 1e-13 * scale)
        assert np.all(np.max(np.abs(table - reference), axis=0) <= 1e-12 * scale)
    batch = T.prepare(T.stack_terrains([ters[0], ters[2]]))
    for k in (0, 1):
        one = jax.tree_util.tree_map(lambda a: a[k], batch)
        np.testing.assert_array_equal(one.coeffs, T.prepare(ters[2 * k]).coeffs)
    x = jnp.asarray(3.3)
    g_direct = jax.grad(lambda h: T.height_taylor(dataclasses.replace(ters[0], heights=h), x)[2])
    g_table = jax.grad(lambda h: T.height_taylor(
        T.prepare(dataclasses.replace(ters[0], heights=h)), x)[2])
    gd, gt = g_direct(ters[0].heights), g_table(ters[0].heights)
    assert np.count_nonzero(gd) == 4  # the curvature depends on the four heights around x
    np.testing.assert_allclose(gt, gd, rtol=0, atol=1e-12 * np.max(np.abs(gd)))
