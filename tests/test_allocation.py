"""Force allocation of the four-wheel rover (rover_jax.four_wheel.allocation): exact when feasible,
friction circles respected and the best achievable residual when not, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize, root

from rover_jax.four_wheel import allocation as AL

# Paper-preset geometry (L_F = L_B = 1 m, W_L = W_R = 0.6 m), wheel order fl, fr, rl, rr, and
# friction limits a little uneven so that the weights matter.
POS = np.array([[1.0, 0.6], [1.0, -0.6], [-1.0, 0.6], [-1.0, -0.6]])
LIM = np.array([500.0, 520.0, 480.0, 510.0])
allocate = jax.jit(AL.allocate)
allocate_batch = jax.jit(jax.vmap(AL.allocate, in_axes=(0, None, None)))


def _metric(pos):
    ell = np.sqrt(np.mean(np.sum(pos**2, axis=1)))
    return np.array([1.0, 1.0, 1.0 / ell])


def _reference_residual(w, pos, lim, starts=12):
    """Smallest |S(w - A u)| over the friction circles, by BFGS on an unconstrained
    parametrisation that stays inside them exactly, f_i = c_i sin^2(s_i) (cos t_i, sin t_i),
    from several starts (SLSQP on the constrained form breaks the circles by up to 0.1 N on
    these cases, which is larger than the differences to resolve)."""
    A, S = np.asarray(AL.wrench_matrix(jnp.asarray(pos))), _metric(pos)

    def forces(x):
        rho, th = np.sin(x[:4]) ** 2, x[4:]
        return (lim[:, None] * rho[:, None] * np.stack([np.cos(th), np.sin(th)], 1)).reshape(-1)

    obj = lambda x: 0.5 * np.sum((S * (A @ forces(x) - w)) ** 2)
    rng = np.random.default_rng(0)
    best = min((minimize(obj, np.concatenate([rng.uniform(0.3, 1.5, 4), rng.uniform(-np.pi, np.pi, 4)]),
                         method="BFGS", options=dict(gtol=1e-10)) for _ in range(starts)),
               key=lambda r: r.fun)
    return np.sqrt(2.0 * best.fun)


def _reference_qp(w, pos, lim):
    """Problem P by SLSQP: min sum |f_i|^2 / c_i, A u = w, |f_i| <= c_i."""
    A = np.asarray(AL.wrench_matrix(jnp.asarray(pos)))
    cons = [{"type": "eq", "fun": lambda u: A @ u - w}]
    cons += [{"type": "ineq", "fun": (lambda u, i=i: 1.0 - (u[2 * i] ** 2 + u[2 * i + 1] ** 2)
                                      / lim[i] ** 2)} for i in range(4)]
    obj = lambda u: 0.5 * np.sum(u.reshape(4, 2) ** 2 / lim[:, None])
    r = minimize(obj, np.zeros(8), constraints=cons, method="SLSQP",
                 options=dict(ftol=1e-15, maxiter=2000))
    return r.x.reshape(4, 2), r.fun


def _kkt_point(w, pos, lim, f_start):
    """The optimum of P from its KKT conditions, solved by scipy's hybrid Powell root finder.

    Stationarity of 1/2 |f_i|^2 / c_i - y.(A u - w) + mu_i (|f_i|^2 - c_i^2) / 2 with mu_i >= 0
    gives f_i = c_i z_i / max(1, |z_i|), z_i = A_i^T y; feasibility leaves A u(y) = w, three
    equations in y. P is convex, so a point meeting them is its unique optimum. The root
    finder starts from the y that best explains f_start (SLSQP's answer), f_i / c_i = A_i^T y.
    """
    A = np.asarray(AL.wrench_matrix(jnp.asarray(pos)))
    Ai = A.reshape(3, 4, 2).transpose(1, 0, 2)  # (4, 3, 2)

    def forces(y):
        z = np.einsum("ikj,k->ij", Ai, y)
        return lim[:, None] * z / np.maximum(1.0, np.linalg.norm(z, axis=1))[:, None]

    y0 = np.linalg.lstsq(np.concatenate([a.T for a in Ai]), (f_start / lim[:, None]).ravel(),
                         rcond=None)[0]
    sol = root(lambda y: A @ forces(y).ravel() - w, y0, method="hybr", options=dict(xtol=1e-15))
    f = forces(sol.x)
    return f, np.max(np.abs(A @ f.ravel() - w))


def _objective(f, lim):
    return 0.5 * np.sum(np.asarray(f) ** 2 / lim[:, None])


def _feasible_wrenches(n, seed=1, max_use=0.97):
    """Wrenches that some allocation inside the circles meets: w = A u with every wheel at
    0.97 c_i in a random direction (near the edge of what is achievable, so the weighted
    minimum norm often breaks a circle and the QP has to redistribute)."""
    rng = np.random.default_rng(seed)
    ang = rng.uniform(-np.pi, np.pi, (n, 4))
    rad = max_use * LIM * np.ones((n, 4))
    u = np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1).reshape(n, 8)
    return u @ np.asarray(AL.wrench_matrix(jnp.asarray(POS))).T


def test_unsaturated_demand_is_the_weighted_minimum_norm():
    w = jnp.array([300.0, 100.0, 50.0])
    a = allocate(w, POS, LIM)
    f0 = AL.weighted_min_norm(w, POS, LIM)
    assert np.all(np.asarray(a.utilisation) < 1.0)
    np.testing.assert_allclose(a.force, f0, rtol=0, atol=1e-10)
    np.testing.assert_allclose(AL.body_wrench(a.force, POS), w, rtol=0, atol=1e-10)
    assert bool(a.feasible)
    # weights 1/c_i: a pure force demand on a symmetric rover uses every wheel's friction
    # equally
    a = allocate(jnp.array([800.0, 0.0, 0.0]), POS, np.full(4, 500.0))
    np.testing.assert_allclose(a.utilisation, 0.4, rtol=1e-12)


def test_feasible_wrenches_are_met_exactly_inside_the_friction_circles():
    W = _feasible_wrenches(400)
    a = allocate_batch(jnp.asarray(W), POS, LIM)
    res = np.abs(np.asarray(a.residual))
    assert res.max() < 1e-8, res.max()  # [N], [N m]; demands up to ~2 kN
    assert np.asarray(a.utilisation).max() <= 1.0 + 1e-12
    assert np.all(np.asarray(a.feasible))
    # many of these need the QP: the weighted minimum norm alone breaks a friction circle
    f0 = jax.vmap(AL.weighted_min_norm, in_axes=(0, None, None))(jnp.asarray(W), POS, LIM)
    needs_qp = (np.linalg.norm(np.asarray(f0), axis=-1) / LIM > 1.0).any(1)
    assert needs_qp.sum() > 40, needs_qp.sum()


def test_feasible_qp_matches_slsqp_optimum():
    """Where the minimum norm saturates, the allocation is the QP's optimum: its objective is
    no worse than SLSQP's (a feasible point of P) and within 1e-9 relative of it, and its
    forces equal the point that meets P's KKT conditions to 1e-6 N. SLSQP's own forces are not
    the reference: scipy 1.17's SLSQP stops short of the optimum, forces up to 1.3e-3 N off
    with an objective 2-4e-9 above it (measured on these six wrenches)."""
    W = _feasible_wrenches(60, seed=3)
    f0 = np.asarray(jax.vmap(AL.weighted_min_norm, in_axes=(0, None, None))(jnp.asarray(W), POS, LIM))
    needs_qp = (np.linalg.norm(f0, axis=-1) / LIM > 1.0).any(1)
    picked = W[needs_qp][:6]
    assert len(picked) == 6
    for w in picked:
        a = allocate(jnp.asarray(w), POS, LIM)
        f_slsqp, obj_slsqp = _reference_qp(w, POS, LIM)
        f_kkt, kkt_residual = _kkt_point(w, POS, LIM, f_slsqp)
        assert kkt_residual < 1e-9, kkt_residual  # [N], [N m]: the KKT point is feasible
        assert np.max(np.asarray(a.utilisation)) > 1.0 - 1e-9  # a wheel is at its limit
        obj = _objective(a.force, LIM)
        assert obj <= obj_slsqp * (1 + 1e-13), (obj, obj_slsqp)
        assert obj_slsqp - obj <= 1e-9 * obj_slsqp, (obj, obj_slsqp)
        np.testing.assert_allclose(a.force, f_kkt, rtol=0, atol=1e-6)  # [N]


@pytest.mark.parametrize("w", [[0.0, 0.0, 3000.0], [2100.0, 0.0, 0.0], [1e4, 1e4, 0.0],
                               [1500.0, -1500.0, 800.0], [-400.0, 1900.0, -2500.0],
                               # the best allocation leaves the rear-left wheel below its
                               # limit (a flat face of the achievable set)
                               [1100.0, 1100.0, 1100.0], [1200.0, 1200.0, 1200.0]])
def test_infeasible_wrench_best_residual_within_limits(w):
    w = np.asarray(w)
    a = allocate(jnp.asarray(w), POS, LIM)
    S = _metric(POS)
    ours = np.linalg.norm(S * np.asarray(a.residual))
    ref = _reference_residual(w, POS, LIM)
    assert not bool(a.feasible)
    assert np.asarray(a.utilisation).max() <= 1.0 + 1e-12
    # ours is an allocation inside the circles, so it cannot beat the optimum; it must reach it
    # to the stated tolerance: 1e-7 N (eps sum c_i = 2e-6 N bounds the flat-face cases)
    assert ours - ref <= 1e-7, (ours, ref)
    assert ref - ours <= 1e-9 * ref, (ours, ref)
    np.testing.assert_allclose(np.asarray(a.residual),
                               w - np.asarray(AL.body_wrench(a.force, POS)), atol=1e-9)


def test_lifted_wheel_and_asymmetric_geometry():
    pos = np.array([[1.2, 0.5], [0.9, -0.7], [-1.1, 0.6], [-0.8, -0.55]])
    lim = np.array([0.0, 600.0, 450.0, 700.0])  # front-left wheel off the ground
    A = np.asarray(AL.wrench_matrix(jnp.asarray(pos)))
    rng = np.random.default_rng(7)
    ang = rng.uniform(-np.pi, np.pi, (50, 3))
    rad = 0.95 * lim[1:] * np.sqrt(rng.uniform(0, 1, (50, 3)))
    u = np.zeros((50, 4, 2))
    u[:, 1:, 0], u[:, 1:, 1] = rad * np.cos(ang), rad * np.sin(ang)
    W = u.reshape(50, 8) @ A.T
    a = allocate_batch(jnp.asarray(W), pos, lim)
    assert np.abs(np.asarray(a.residual)).max() < 1e-8
    assert np.abs(np.asarray(a.force)[:, 0]).max() == 0.0
    assert np.asarray(a.utilisation)[:, 1:].max() <= 1.0 + 1e-12


def _fd(fun, x, h):
    x = np.asarray(x, float)
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[i] = h
        g[i] = (fun(x + e) - fun(x - e)) / (2 * h)
    return g


@pytest.mark.parametrize("w", [[300.0, 100.0, 50.0],       # unsaturated
                               [1000.0, 1000.0, 1000.0],   # one wheel at its limit
                               [2100.0, 300.0, -200.0]])   # infeasible
def test_gradients_match_finite_differences(w):
    weights = jnp.arange(1.0, 9.0).reshape(4, 2)

    @jax.jit
    def loss(w, pos, lim):
        return jnp.sum(weights * AL.allocate(w, pos, lim).force ** 2) * 1e-3

    w = jnp.asarray(w)
    gw, gp, gl = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(w, jnp.asarray(POS), jnp.asarray(LIM))
    f = lambda **kw: float(loss(**{"w": w, "pos": jnp.asarray(POS), "lim": jnp.asarray(LIM), **kw}))
    for g, name, x, h in ((gw, "w", w, 1e-3), (gp, "pos", POS, 1e-6), (gl, "lim", LIM, 1e-3)):
        fd = _fd(lambda v: f(**{name: jnp.asarray(v)}), np.asarray(x), h)
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    # vmap of grad equals grad of a vmapped sum (nearby demands of the same kind: 1.1 w of the
    # one-wheel-at-limit case is infeasible on a flat face, where the derivative's condition
    # number is ~1/eps and batched rounding alone moves it by 1e-7)
    Wb = jnp.stack([w, 0.97 * w, 0.94 * w])
    g1 = jax.jit(jax.vmap(jax.grad(loss), in_axes=(0, None, None)))(Wb, POS, LIM)
    g2 = jax.jit(jax.grad(lambda W: jnp.sum(jax.vmap(loss, in_axes=(0, None, None))(W, POS, LIM))))(Wb)
    np.testing.assert_allclose(g1, g2, rtol=1e-12, atol=1e-12)


def test_float32():
    W = jnp.asarray(_feasible_wrenches(100, seed=9), jnp.float32)
    a = jax.jit(jax.vmap(AL.allocate, in_axes=(0, None, None)))(
        W, jnp.asarray(POS, jnp.float32), jnp.asarray(LIM, jnp.float32))
    assert a.force.dtype == jnp.float32
    # relative to the scale of the demands (sum c_i = 2 kN) at float32 rounding
    assert np.abs(np.asarray(a.residual)).max() < 2e-3, np.abs(np.asarray(a.residual)).max()
    assert np.asarray(a.utilisation).max() <= 1.0 + 1e-6
    w_big = jnp.asarray([[0.0, 0.0, 3000.0]], jnp.float32)
    b = jax.jit(jax.vmap(AL.allocate, in_axes=(0, None, None)))(
        w_big, jnp.asarray(POS, jnp.float32), jnp.asarray(LIM, jnp.float32))
    ref = _reference_residual(np.array([0.0, 0.0, 3000.0]), POS, LIM)
    ours = np.linalg.norm(_metric(POS) * np.asarray(b.residual[0], np.float64))
    assert abs(ours - ref) <= 1e-5 * ref
    g = jax.jit(jax.grad(lambda w: jnp.sum(AL.allocate(w, jnp.asarray(POS, jnp.float32),
                                                       jnp.asarray(LIM, jnp.float32)).force[:, 0])))(W[0])
    assert g.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(g)))
