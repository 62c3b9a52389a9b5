"""A plain NumPy port of the planar model and its IMEX step, one rover at a time.

The benchmark's baseline (docs/interfaces.md, Benchmark) and an independent check of the JAX code:
`tests/test_numpy_ref.py` holds the two trajectories together to ~1e-9 in float64. It mirrors
model.py, tyre.py, terrain.py and integrators.py line by line, with the open-loop actuator law
only (command = (T_F, T_R, tau_arm)).

Derivatives. The JAX kinematics differentiate one position function of q_b = (X, Z, theta,
psi) by forward mode: its Jacobian (4 directions) and the velocity-product term kappa (the
second derivative along q_b'). Here the same function runs on truncated Taylor polynomials
x(e) = x0 + x1 e + x2 e^2 along five directions at once (the four unit vectors and q_b'), so
the strut fixed-point iterations are differentiated exactly as JAX does, iteration by
iteration: J[:, j] = x1[j], kappa = 2 x2[4]. The wheel spin Newton solve uses the analytic
derivative of the Dugoff traction with respect to the spin rate.
"""

from __future__ import annotations

import math

import numpy as np

_GAMMA = 1.0 - 2.0**-0.5
_DELTA = 1.0 - 1.0 / (2.0 * _GAMMA)
NEWTON_ITERATIONS = 12
_COUPLING_SWEEPS = 2
_SWEEP_ITERATIONS = 4
_CONTACT_READS = 3
_LIFTOFF_EPS = 1.0
_FORCE_FLOOR = 1e-6
_STATIC_ITERATIONS = 12


# ---------------------------------------------------------------------------------------------
# Truncated Taylor arithmetic (order 2), vectorised over directions


class _T:
    """x(e) = c0 + c1 e + c2 e^2, each coefficient an array over directions."""

    __slots__ = ("c0", "c1", "c2")

    def __init__(self, c0, c1, c2):
        self.c0, self.c1, self.c2 = c0, c1, c2

    @staticmethod
    def lift(v):
        return v if isinstance(v, _T) else _T(v, 0.0, 0.0)

    def __add__(self, o):
        o = _T.lift(o)
        return _T(self.c0 + o.c0, self.c1 + o.c1, self.c2 + o.c2)

    __radd__ = __add__

    def __sub__(self, o):
        o = _T.lift(o)
        return _T(self.c0 - o.c0, self.c1 - o.c1, self.c2 - o.c2)

    def __rsub__(self, o):
        return _T.lift(o) - self

    def __neg__(self):
        return _T(-self.c0, -self.c1, -self.c2)

    def __mul__(self, o):
        if not isinstance(o, _T):
            return _T(self.c0 * o, self.c1 * o, self.c2 * o)
        return _T(self.c0 * o.c0, self.c0 * o.c1 + self.c1 * o.c0,
                  self.c0 * o.c2 + self.c1 * o.c1 + self.c2 * o.c0)

    __rmul__ = __mul__

    def __truediv__(self, o):
        if not isinstance(o, _T):
            return _T(self.c0 / o, self.c1 / o, self.c2 / o)
        q0 = self.c0 / o.c0
        q1 = (self.c1 - q0 * o.c1) / o.c0
        q2 = (self.c2 - q0 * o.c2 - q1 * o.c1) / o.c0
        return _T(q0, q1, q2)


def _sin(x: _T) -> _T:
    s, c = math.sin(x.c0), math.cos(x.c0)
    return _T(s, c * x.c1, c * x.c2 - 0.5 * s * x.c1 * x.c1)


def _cos(x: _T) -> _T:
    s, c = math.sin(x.c0), math.cos(x.c0)
    return _T(c, -s * x.c1, -s * x.c2 - 0.5 * c * x.c1 * x.c1)


def _sqrt(x):
    if not isinstance(x, _T):
        return math.sqrt(x)
    s = math.sqrt(x.c0)
    d1 = x.c1 / (2.0 * s)
    return _T(s, d1, (x.c2 - d1 * d1) / (2.0 * s))


def _value(x) -> float:
    return float(x.c0) if isinstance(x, _T) else float(x)


# ---------------------------------------------------------------------------------------------
# Parameters, terrain, statics


def params_dict(params) -> dict[str, float]:
    """Plain floats from a rover_jax Params (or a mapping of the same names)."""
    if isinstance(params, dict):
        return {k: float(v) for k, v in params.items()}
    from rover_jax.planar.params import to_dict

    return to_dict(params)


class NpTerrain:
    """The grid of a rover_jax Terrain as NumPy float64 (quintic Hermite as terrain.py)."""

    def __init__(self, terrain):
        self.x0 = float(np.asarray(terrain.x0))
        self.dx = float(np.asarray(terrain.dx))
        self.h = np.asarray(terrain.heights, dtype=np.float64)
        self.mu_scale = np.asarray(terrain.mu_scale, dtype=np.float64)
        self.n = self.h.shape[-1]
        self.x_end = self.x0 + (self.n - 1) * self.dx

    def _cell(self, x):
        u = (min(max(x, self.x0), self.x_end) - self.x0) / self.dx
        i = int(min(max(math.floor(u), 0), self.n - 2))
        return i, u - i

    def _coeffs(self, x):
        i, t = self._cell(x)
        h, n = self.h, self.n
        hm, h0, h1, hp = h[max(i - 1, 0)], h[i], h[i + 1], h[min(i + 2, n - 1)]
        left, right = i > 0, i + 1 < n - 1
        m0 = 0.5 * (h1 - hm) if left else 0.0
        c0 = (h1 - 2.0 * h0 + hm) if left else 0.0
        m1 = 0.5 * (hp - h0) if right else 0.0
        c1 = (hp - 2.0 * h1 + h0) if right else 0.0
        return t, h0, m0, c0, h1, m1, c1

    @staticmethod
    def _quintic(t, h0, m0, c0, h1, m1, c1):
        t2, t3, t4, t5 = t * t, t**3, t**4, t**5
        value = ((1 - 10 * t3 + 15 * t4 - 6 * t5) * h0 + (t - 6 * t3 + 8 * t4 - 3 * t5) * m0
                 + (0.5 * t2 - 1.5 * t3 + 1.5 * t4 - 0.5 * t5) * c0
                 + (10 * t3 - 15 * t4 + 6 * t5) * h1 + (-4 * t3 + 7 * t4 - 3 * t5) * m1
                 + (0.5 * t3 - t4 + 0.5 * t5) * c1)
        d1 = ((-30 * t2 + 60 * t3 - 30 * t4) * h0 + (1 - 18 * t2 + 32 * t3 - 15 * t4) * m0
              + (t - 4.5 * t2 + 6 * t3 - 2.5 * t4) * c0 + (30 * t2 - 60 * t3 + 30 * t4) * h1
              + (-12 * t2 + 28 * t3 - 15 * t4) * m1 + (1.5 * t2 - 4 * t3 + 2.5 * t4) * c1)
        d2 = ((-60 * t + 180 * t2 - 120 * t3) * h0 + (-36 * t + 96 * t2 - 60 * t3) * m0
              + (1 - 9 * t + 18 * t2 - 10 * t3) * c0 + (60 * t - 180 * t2 + 120 * t3) * h1
              + (-24 * t + 84 * t2 - 60 * t3) * m1 + (3 * t - 12 * t2 + 10 * t3) * c1)
        return value, d1, d2

    def height(self, x):
        return self._quintic(*self._coeffs(x))[0]

    def taylor(self, x):
        value, d1, d2 = self._quintic(*self._coeffs(x))
        inside = self.x0 <= x <= self.x_end
        return value, (d1 / self.dx if inside else 0.0), (d2 / self.dx**2 if inside else 0.0)

    def friction_scale(self, x):
        i, t = self._cell(x)
        return (1 - t) * self.mu_scale[i] + t * self.mu_scale[i + 1]


def static_equilibrium(p: dict) -> tuple[float, float, float]:
    """(z_s, theta0, tau_hold) by Newton on the analytic gradient and Hessian of V(z_c, a)."""
    z, a = 0.5 * (p["R_F"] + p["l_nF"] + p["R_R"] + p["l_nR"]), 0.0
    H = 0.5 * p["L0"]
    for _ in range(_STATIC_ITERATIONS):
        b = a + p["psi0"]
        grad = np.array([p["g"] * (p["m0"] + p["m_arm"]),
                         p["g"] * p["m_arm"] * 0.5 * p["L"] * math.cos(b)])
        hess = np.array([[0.0, 0.0], [0.0, -p["g"] * p["m_arm"] * 0.5 * p["L"] * math.sin(b)]])
        ca, sa, ta = math.cos(a), math.sin(a), math.tan(a)
        for s, K, R, l_n in ((1.0, p["K_F"], p["R_F"], p["l_nF"]),
                             (-1.0, p["K_R"], p["R_R"], p["l_nR"])):
            l = (z + s * H * sa - R) / ca
            dl = np.array([1.0 / ca, s * H + l * ta])
            d2l = np.array([[0.0, ta / ca], [ta / ca, dl[1] * ta + l / ca**2]])
            grad -= K * (l_n - l) * dl
            hess += K * (np.outer(dl, dl) - (l_n - l) * d2l)
        z, a = np.array([z, a]) - np.linalg.solve(hess, grad)
    tau_hold = p["m_arm"] * p["g"] * 0.5 * p["L"] * math.cos(a + p["psi0"])
    return float(z), float(a), float(tau_hold)


# ---------------------------------------------------------------------------------------------
# Kinematics (model.py)

_DIRS = 5  # four unit directions for the Jacobian, then q_b'


class Kin:
    __slots__ = ("pos", "vel", "jac", "kappa", "strut_force", "compression", "normal_load",
                 "tread_speed", "mu", "local", "qb")


def _points(p, ref, local, qb: list[_T]):
    z_s, theta0 = ref[0], ref[1]
    X, Z, theta, psi = qb
    a = theta + theta0
    z_c = Z + z_s
    b = a + psi
    ca, sa = _cos(a), _sin(a)
    half = 0.5 * p["L0"]
    half_arm = 0.5 * p["L"]
    out_w = []
    for i, (s, R) in enumerate(((1.0, p["R_F"]), (-1.0, p["R_R"]))):
        x_c, h0, h1, h2 = local[0][i], local[1][i], local[2][i], local[3][i]
        A_x = X + (s * half) * ca
        A_z = z_c + (s * half) * sa

        l = _strut_length(A_x, A_z, ca, sa, R, (x_c, h0, h1, h2))
        out_w.append((A_x + l * sa, A_z - l * ca, l))
    return [X, z_c, X + half_arm * _cos(b), z_c + half_arm * _sin(b),
            out_w[0][0], out_w[0][1], out_w[1][0], out_w[1][1], out_w[0][2], out_w[1][2]]


def _strut_length(A_x, A_z, ca, sa, R, local):
    """model._strut_length: the strut length on a local quadratic terrain, in closed form."""
    x_c, h0, h1, h2 = local
    u = A_x - x_c
    alpha = (0.5 * h2) * sa * sa
    beta = ca + sa * (h1 + h2 * u)
    gamma = h0 + h1 * u + (0.5 * h2) * u * u + R - A_z
    disc = beta * beta - 4.0 * alpha * gamma
    floor = 0.25 * beta * beta
    if _value(disc) < _value(floor):
        disc = floor
    return -2.0 * gamma / (beta + _sqrt(disc))


def _local_terrain(p, ref, terrain: NpTerrain, qb):
    z_s, theta0 = ref[0], ref[1]
    a = theta0 + qb[2]
    z_c = z_s + qb[1]
    half = 0.5 * p["L0"]
    ca, sa = math.cos(a), math.sin(a)
    xs, hs, h1s, h2s = [], [], [], []
    for s, R in ((1.0, p["R_F"]), (-1.0, p["R_R"])):
        A_x = qb[0] + s * half * ca
        A_z = z_c + s * half * sa
        x_c = A_x
        for _ in range(_CONTACT_READS - 1):
            x_c = A_x + _strut_length(A_x, A_z, ca, sa, R, (x_c,) + terrain.taylor(x_c)) * sa
        h, h1, h2 = terrain.taylor(x_c)
        xs.append(x_c), hs.append(h), h1s.append(h1), h2s.append(h2)
    return xs, hs, h1s, h2s


def _jets(p, ref, local, qb, qbd):
    seeds = np.zeros((4, _DIRS))
    seeds[:, :4] = np.eye(4)
    seeds[:, 4] = qbd
    args = [_T(float(qb[j]), seeds[j], np.zeros(_DIRS)) for j in range(4)]
    return _points(p, ref, local, args)


def kinematics(p, ref, terrain: NpTerrain, q, qd) -> Kin:
    qb, qbd = q[:4], qd[:4]
    local = _local_terrain(p, ref, terrain, qb)
    pts = _jets(p, ref, local, qb, qbd)
    kin = Kin()
    kin.local, kin.qb = local, np.array(qb[:4], dtype=float)
    kin.pos = np.array([float(v.c0) for v in pts])
    kin.jac = np.array([np.broadcast_to(v.c1, (_DIRS,))[:4] for v in pts])
    kin.kappa = np.array([2.0 * np.broadcast_to(v.c2, (_DIRS,))[4] for v in pts])
    kin.mu = p["mu"] * np.array([terrain.friction_scale(kin.pos[4]),
                                 terrain.friction_scale(kin.pos[6])])
    return with_rates(p, ref, kin, q, qbd)


def with_rates(p, ref, kin: Kin, q, qbd) -> Kin:
    """Rate-dependent parts at the same configuration, velocity-product terms included."""
    new = Kin()
    new.pos, new.jac, new.mu, new.local, new.qb = kin.pos, kin.jac, kin.mu, kin.local, kin.qb
    pts = _jets(p, ref, kin.local, kin.qb, qbd)
    new.kappa = np.array([2.0 * np.broadcast_to(v.c2, (_DIRS,))[4] for v in pts])
    new.vel = kin.jac @ qbd
    l, ld = kin.pos[8:10], new.vel[8:10]
    K = np.array([p["K_F"], p["K_R"]])
    C = np.array([p["C_F"], p["C_R"]])
    d = np.array([p["l_nF"], p["l_nR"]]) - l
    f = K * d - C * ld
    a = ref[1] + q[2]
    x = f * math.cos(a) + p["m_w"] * p["g"]
    new.strut_force, new.compression = f, d
    new.normal_load = 0.5 * (x + np.sqrt(x * x + _LIFTOFF_EPS**2))
    new.tread_speed = np.array([new.vel[4], new.vel[6]])
    return new


def _masses(p):
    return np.array([p["m0"], p["m_arm"], p["m_w"], p["m_w"]])


def mass_matrix(p, kin: Kin):
    Jp = kin.jac[:8].reshape(4, 2, 4)
    M = np.einsum("k,kia,kib->ab", _masses(p), Jp, Jp)
    M[2, 2] += p["J0"] + p["J_arm"]
    M[2, 3] += p["J_arm"]
    M[3, 2] += p["J_arm"]
    M[3, 3] += p["J_arm"]
    return M


def bias_forces(p, kin: Kin):
    Jp = kin.jac[:8].reshape(4, 2, 4)
    acc = kin.kappa[:8].reshape(4, 2) + np.array([0.0, p["g"]])
    return np.einsum("k,kia,ki->a", _masses(p), Jp, acc)


# ---------------------------------------------------------------------------------------------
# Tyre (tyre.py, paper form) with the derivative in the rim speed


def traction(p, V, R_omega, F_z, mu):
    """F_x and dF_x/d(R omega) per wheel (arrays (2,))."""
    e = p["v_eps"]
    dV = np.sqrt(V**2 + e**2)
    dW = np.sqrt(R_omega**2 + e**2)
    second = dW > dV
    denom = np.maximum(dV, dW)
    # jnp.maximum splits the derivative evenly at a tie (both sqrt(e^2) at standstill).
    ddenom = np.where(second, 1.0, np.where(dW == dV, 0.5, 0.0)) * R_omega / dW
    s = (V - R_omega) / denom
    ds = (-denom - (V - R_omega) * ddenom) / denom**2
    kx = p["C_x"] * s
    F_R = np.sqrt(kx**2 + _FORCE_FLOOR**2)
    lam = mu * F_z / (2.0 * F_R)
    sat = lam >= 1.0
    f = np.where(sat, 1.0, (2.0 - lam) * lam)
    dlam = -lam / F_R * (kx / F_R)  # d lam / d kx
    df = np.where(sat, 0.0, (2.0 - 2.0 * lam) * dlam)
    F = -f * kx
    dF = -(f + kx * df) * p["C_x"] * ds
    return F, dF


def tyre_traction(p, kin: Kin, omega):
    R = np.array([p["R_F"], p["R_R"]])
    return traction(p, kin.tread_speed, R * omega, kin.normal_load, kin.mu)[0]


# ---------------------------------------------------------------------------------------------
# IMEX step (integrators.py), open-loop law


def solve_spin(p, kin: Kin, command, base, h, guess, iterations=NEWTON_ITERATIONS):
    R = np.array([p["R_F"], p["R_R"]])
    J_w = np.array([p["J_wF"], p["J_wR"]])
    T = np.asarray(command[:2], dtype=np.float64)
    V, F_z, mu = kin.tread_speed, kin.normal_load, kin.mu

    def residual(w):
        F, dF = traction(p, V, R * w, F_z, mu)
        g = (T - R * F) / J_w
        dg = (-R * dF * R) / J_w
        return w - base - h * g, 1.0 - h * dg

    F_lim = F_z * mu
    lo = base + h * ((T - R * F_lim) / J_w)
    hi = base + h * ((T + R * F_lim) / J_w)
    w = np.minimum(np.maximum(guess, lo), hi)
    for _ in range(iterations):
        r, dr = residual(w)
        lo = np.where(r < 0, w, lo)
        hi = np.where(r > 0, w, hi)
        w_new = w - r / dr
        inside = (w_new >= lo) & (w_new <= hi)
        w = np.where(inside, w_new, 0.5 * (lo + hi))
    r, dr = residual(w)
    return w - r / dr


def _spin_dependent_forces(p, kin: Kin, F, spin_acc):
    R = np.array([p["R_F"], p["R_R"]])
    J_w = np.array([p["J_wF"], p["J_wR"]])
    Q = F @ kin.jac[[4, 6]]
    Q[2] += np.sum(R * F) + np.sum(J_w * spin_acc)
    return Q


def _implicit_stage(p, ref, terrain, command, q, qbd_explicit, base, h, guess, react_guess):
    qbd = qbd_explicit + h * react_guess
    kin = kinematics(p, ref, terrain, q, np.concatenate([qbd, guess]))
    Lc = np.linalg.cholesky(mass_matrix(p, kin))
    omega, react = guess, react_guess
    spin_acc = None
    for sweep in range(_COUPLING_SWEEPS):
        iterations = NEWTON_ITERATIONS if sweep == 0 else _SWEEP_ITERATIONS
        omega = solve_spin(p, kin, command, base, h, omega, iterations)
        spin_acc = (omega - base) / h
        F = tyre_traction(p, kin, omega)
        react = _cho_solve(Lc, _spin_dependent_forces(p, kin, F, spin_acc))
        qbd = qbd_explicit + h * react
        kin = with_rates(p, ref, kin, q, qbd)
    return omega, spin_acc, qbd, kin, Lc, react


def _cho_solve(Lc, b):
    y = np.linalg.solve(Lc, b)
    return np.linalg.solve(Lc.T, y)


def _slow_acceleration(p, kin: Kin, Lc, tau_arm):
    Q = kin.strut_force @ kin.jac[8:10]
    Q[3] += tau_arm
    return _cho_solve(Lc, Q - bias_forces(p, kin))


def imex_step(p: dict, ref, terrain: NpTerrain, command, q, qd, dt):
    """One ARS(2,2,2) step; q, qd (6,) float64 arrays; returns the new (q, qd)."""
    qbd_n, w_n = qd[:4], qd[4:]
    h = _GAMMA * dt
    tau_arm = float(command[2])
    kin1 = kinematics(p, ref, terrain, q, qd)
    Lc1 = np.linalg.cholesky(mass_matrix(p, kin1))
    a1 = _slow_acceleration(p, kin1, Lc1, tau_arm)
    # stage 2's first guess of its reaction acceleration
    r1 = _cho_solve(Lc1, _spin_dependent_forces(p, kin1, tyre_traction(p, kin1, w_n), np.zeros(2)))
    dq1 = qd
    q2 = q + h * dq1
    w2, g2, qbd2, kin2, Lc2, r2 = _implicit_stage(p, ref, terrain, command, q2, qbd_n + h * a1,
                                                  w_n, h, w_n, r1)
    a2 = _slow_acceleration(p, kin2, Lc2, tau_arm)
    dq2 = np.concatenate([qbd2, w2])
    q3 = q + dt * (_DELTA * dq1 + (1.0 - _DELTA) * dq2)
    qbd3_explicit = qbd_n + dt * (_DELTA * a1 + (1.0 - _DELTA) * a2 + (1.0 - _GAMMA) * r2)
    base3 = w_n + (1.0 - _GAMMA) * dt * g2
    w3, _, qbd3, _, _, _ = _implicit_stage(p, ref, terrain, command, q3, qbd3_explicit, base3,
                                           h, w2, r2)
    return q3, np.concatenate([qbd3, w3])


def initial_state(p: dict, v0: float = 0.0):
    q = np.array([0.0, 0.0, 0.0, p["psi0"], 0.0, 0.0])
    qd = np.array([v0, 0.0, 0.0, 0.0, v0 / p["R_F"], v0 / p["R_R"]])
    return q, qd


def rollout(params, terrain, q0, qd0, u, dt: float, record: bool = True):
    """Integrate one rover open-loop over the rows of u (K, 3), one step of dt per row.

    params: rover_jax Params or a dict; terrain: rover_jax Terrain or NpTerrain.
    Returns the final (q, qd) and, if record, the states after each step, (K, 6) each.
    """
    p = params_dict(params)
    ter = terrain if isinstance(terrain, NpTerrain) else NpTerrain(terrain)
    ref = static_equilibrium(p)
    q, qd = np.array(q0, dtype=np.float64), np.array(qd0, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    qs, qds = [], []
    for k in range(u.shape[0]):
        q, qd = imex_step(p, ref, ter, u[k], q, qd, dt)
        if record:
            qs.append(q)
            qds.append(qd)
    if record:
        return (q, qd), (np.array(qs), np.array(qds))
    return (q, qd), None
