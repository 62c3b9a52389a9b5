"""Experiment design: a test drive's input schedule chosen to identify given parameters.

What a drive tells about the parameters is the Fisher information of the fit that
`rover-jax identify` runs on its log: the weighted Jacobian of its training segments and
their continuity links (identify/problem.py), with every segment's start state profiled out
(the Schur complement of their block), in the fit's own space (log p), the channels weighted
by their noise levels. Its inverse is the covariance the fit would report on a right model
with white noise, so sqrt(diag) is the predicted standard error (relative, log space).

A design maximises a criterion of that information (D: log det; A: minus the log of the
trace of its inverse; E: the log of its smallest eigenvalue) over the amplitudes of a
multisine on each input (both wheel torques and the arm servo's reference), by gradient
through the simulator: the drive is rolled out, its states start the segments, and
the segments' sensitivities are forward tangents of the same rollouts the fit runs, so the
gradient flows through both: reverse mode over forward tangents, for which the rollouts
re-run their solver loops (`rover_jax.rollout`, reuse_solved). The drive starts rolling by
default (0.5 m/s, the rover driven onto the course). The torques stay within the limit by
construction (torque_max tanh(u / torque_max)), the arm within its angle range likewise;
speed and slip limits are penalties on the simulated run. docs/design/identification.md
has the reasons.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from rover_jax.planar import PLANAR, initial_state
from rover_jax.planar.servo import arm_servo
from rover_jax.rollout import Inputs, rollout
from rover_jax.tyre import slip_ratio

from .fit import split_segments
from .problem import segment_outputs

CRITERIA = ("D", "A", "E")
# Frequencies of the multisine [Hz]: the range of the --excite program's chirps.
FREQUENCIES = tuple(np.geomspace(0.2, 5.0, 8))
# The arm reference's range about psi0 [rad] (the --excite program's arm swings 0.37).
ARM_RANGE = 0.4
# Every input fades in over this long [s] (raised cosine), as the --excite program's arm
# does: no torque step at the start of a drive.
FADE = 0.5
# Weight of the limit penalties (per unit of squared excess, relative): well above the
# criterion's few units of change, so a limit is kept to a few percent.
_PENALTY = 100.0
# Ridge on the equilibrated states' block (unit diagonal) before it is factored: a state
# the drive does not excite (x on flat ground without a position sensor) is then profiled
# out as if known, which takes nothing from the parameters' information.
_RIDGE = 1e-12
# Floor of the criterion's information, relative to its mean diagonal entry (`criterion`).
_FLOOR = 1e-10


@dataclasses.dataclass(frozen=True)
class Drive:
    """The time grid and fixed settings of a test drive."""

    duration: float  # [s]
    rate: float  # log rate [Hz]
    dt: float  # integrator step [s]
    torque_max: float  # [N m], both wheels
    speed_max: float  # [m/s]
    slip_max: float  # |slip| of either wheel
    # Start speed [m/s], rolling without slip. From a roll the A-optimal 10 s drive determines
    # C_x to 0.54% (2.15x --excite's), from rest only to 0.97% (1.78x): the first second
    # goes into starting (docs/design/identification.md).
    v0: float = 0.5

    @property
    def samples(self) -> int:
        return int(round(self.duration * self.rate))

    @property
    def substeps(self) -> int:
        return max(1, int(round(1.0 / (self.rate * self.dt))))

    def times(self) -> np.ndarray:
        return np.arange(self.samples) / self.rate


def design_size() -> int:
    """Length of the design vector: two drive levels, then the amplitudes of each input's
    multisine (front torque, rear torque, arm reference)."""
    return 2 + 3 * len(FREQUENCIES)


def initial_design() -> np.ndarray:
    """A moderate start: drive levels 0.3, every amplitude 0.12 (in units of the limits)."""
    F = len(FREQUENCIES)
    return np.concatenate([[0.3, 0.3], np.full(3 * F, 0.12)])


def schedule(design, drive: Drive):
    """The inputs (K, 3) = (T_F [N m], T_R [N m], psi_ref - psi0 [rad]) of a design vector:
    each a drive level times cos(pi t / D) (forward, then braking, like --excite) plus a
    multisine with Schroeder phases (each input's own, so the three are not collinear),
    through the limit's tanh, faded in over the first FADE seconds."""
    t = jnp.asarray(drive.times())
    f = jnp.asarray(FREQUENCIES)
    F = f.shape[0]
    k = jnp.arange(F)
    D = drive.duration
    level = jnp.cos(jnp.pi * t / D)
    out = []
    for i in range(3):
        phase = jnp.pi * k * (k + 1) / F + 2.0 * jnp.pi * i / 3.0
        sines = jnp.sin(2.0 * jnp.pi * f[None] * t[:, None] + phase[None])
        a = design[2 + i * F:2 + (i + 1) * F]
        drive_level = design[i] * level if i < 2 else 0.0
        out.append(jnp.tanh(drive_level + sines @ a))
    fade = 0.5 - 0.5 * jnp.cos(jnp.pi * jnp.clip(t / FADE, 0.0, 1.0))
    return fade[:, None] * jnp.stack([drive.torque_max * out[0], drive.torque_max * out[1],
                                      ARM_RANGE * out[2]], axis=1)


def _record(params, ref, terrain, law, command, state):
    return command, PLANAR.identification.vector_from_state(state)


def simulate(params, terrain, u, drive: Drive):
    """The drive rolled out from its start speed under inputs u (K, 3), the arm on its servo: the
    commands (K, 3) (the torques and the servo's arm torque, as a log records them) and the
    state vectors (K + 1, N) at the samples."""
    K = u.shape[0]
    h = 1.0 / drive.rate
    inputs = Inputs(t=jnp.arange(K) * h, dt=jnp.full(K, h), u=u)
    start = initial_state(params, drive.v0)
    # The criterion's gradient is reverse mode over the segments' tangents of this run.
    _, _, (commands, states) = rollout(params, terrain, start, inputs, policy=arm_servo,
                                       substeps=drive.substeps, record=_record,
                                       reuse_solved=False)
    x0 = PLANAR.identification.vector_from_state(start)
    return commands, jnp.concatenate([x0[None], states])


@dataclasses.dataclass(frozen=True)
class Layout:
    """The segments identify cuts the drive's log into: S training segments of L samples
    (the held-out part left out, as the fit leaves it out of its covariance), and which of
    them are linked to the next."""

    L: int
    S: int
    linked: tuple[bool, ...]  # (S - 1,) segment k linked to k + 1


def layout(drive: Drive, segment_seconds: float, holdout: float, chain_seconds: float) -> Layout:
    """identify/fit.py's cut of a log of this drive (`identify.fit.split_segments`)."""
    L = max(2, int(round(segment_seconds * drive.rate)))
    n_seg = max(1, int(np.ceil((drive.samples - 1) / L)))
    validation, next_segment = split_segments(
        np.zeros(n_seg, int), np.append(np.arange(1, n_seg), -1), holdout,
        chain_seconds / segment_seconds)
    # A full segment each: a padded last one adds nothing the others do not.
    S = min(int(np.sum(~validation)), (drive.samples - 1) // L)
    return Layout(L, S, tuple(bool(next_segment[k] >= 0) for k in range(S - 1)))


def information(params, terrain, commands, states, names, channels, sigma, lay: Layout,
                drive: Drive):
    """The Fisher information (P, P) about `names` (log space) of a log of the drive with
    these commands and states, measured on `channels` with noise levels `sigma`, the
    segments' start states profiled out."""
    ident = PLANAR.identification
    L, S = lay.L, lay.S
    P, N = len(names), ident.state_size
    h = 1.0 / drive.rate
    starts = states[0:S * L:L]
    padded = jnp.concatenate([commands, commands[-1:]])
    u = commands[:S * L].reshape(S, L, -1)
    u_sample = jnp.stack([padded[s * L:s * L + L + 1] for s in range(S)])
    t = (jnp.arange(S * L) * h).reshape(S, L)
    inputs = Inputs(t=t, dt=jnp.full((S, L), h), u=u)
    terrains = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (S,) + jnp.shape(a)),
                                      terrain)
    ref_values = jnp.asarray([getattr(params, n) for n in names])

    def outputs(theta, x0):
        return segment_outputs(theta, x0, ref_values, params, terrains, inputs, u_sample, None,
                               jnp.asarray(1.0), tuple(names), tuple(channels),
                               drive.substeps, "imex", PLANAR, reuse_solved=False)

    # P + N tangents give every column (identify/problem.py: the states' block is diagonal).
    d_theta = jnp.concatenate([jnp.eye(P), jnp.zeros((N, P))])
    d_states = jnp.concatenate([jnp.zeros((P, S, N)),
                                jnp.broadcast_to(jnp.eye(N)[:, None, :], (N, S, N))])
    _, (dpred, dend) = jax.vmap(lambda a, b: jax.jvp(outputs, (jnp.zeros(P), starts), (a, b)))(
        d_theta, d_states)
    w = 1.0 / jnp.asarray(sigma)
    Jd = (dpred * w).reshape(P + N, S, -1)  # (P + N, S, rows)
    Jt, Js = Jd[:P].transpose(1, 2, 0), Jd[P:].transpose(1, 2, 0)  # (S, R, P), (S, R, N)
    M = P + S * N
    A = jnp.zeros((M, M))
    A = A.at[:P, :P].set(jnp.einsum("srp,srq->pq", Jt, Jt))
    for s in range(S):
        c = slice(P + s * N, P + (s + 1) * N)
        ts = Jt[s].T @ Js[s]
        A = A.at[:P, c].add(ts).at[c, :P].add(ts.T).at[c, c].add(Js[s].T @ Js[s])
    # Continuity rows (next start - this end) / scale, at the fit's final weight 1.
    inv = 1.0 / jnp.asarray(ident.continuity_scale)
    for k, linked in enumerate(lay.linked):
        if not linked:
            continue
        E = -dend[:, k].T * inv[:, None]  # (N, P + N): d(row)/d(theta, this segment's start)
        rows = jnp.concatenate([E[:, :P], jnp.zeros((N, S * N))], axis=1)
        rows = rows.at[:, P + k * N:P + (k + 1) * N].set(E[:, P:])
        rows = rows.at[:, P + (k + 1) * N:P + (k + 2) * N].add(jnp.diag(inv))
        A = A + rows.T @ rows
    # The states' block spans continuity weights of 1e8 and noise-weighted rows of 1e2: it
    # is equilibrated (unit diagonal) before it is factored, and so is the whole matrix, or
    # the round-off of the factorisation swamps the criterion's derivative.
    diag = jnp.diag(A)
    d = 1.0 / jnp.sqrt(jnp.where(diag > 0, diag, 1.0))
    A = A * d[:, None] * d[None, :]
    Ass = A[P:, P:]
    C = jnp.linalg.cholesky(Ass + _RIDGE * jnp.eye(S * N))
    F = A[:P, :P] - A[:P, P:] @ jax.scipy.linalg.cho_solve((C, True), A[P:, :P])
    return F / d[:P, None] / d[None, :P]


def criterion(info, kind: str):
    """The design criterion to maximise (module doc). A floor of 1e-10 of the mean diagonal
    entry keeps it finite where the drive tells nothing about a parameter (mu while every
    tyre stays in its linear range), so that its gradient still points to drives that do."""
    P = info.shape[0]
    info = info + _FLOOR * jnp.trace(info) / P * jnp.eye(P)
    if kind == "D":
        return jnp.linalg.slogdet(info)[1]
    if kind == "A":
        return -jnp.log(jnp.trace(jnp.linalg.inv(info)))
    if kind == "E":
        return jnp.log(jnp.linalg.eigvalsh(info)[0])
    raise ValueError(f"unknown criterion {kind!r} (known: {', '.join(CRITERIA)})")


def excess(params, commands, states, drive: Drive):
    """The run's excess over its speed and slip limits: the mean over samples of the squared
    relative excess (0 within the limits)."""
    vx, wf, wr = states[:, 4], states[:, 8], states[:, 9]
    over_v = jax.nn.relu(jnp.abs(vx) / drive.speed_max - 1.0)
    out = jnp.mean(over_v**2)
    for omega, R in ((wf, params.R_F), (wr, params.R_R)):
        s = slip_ratio(vx, R * omega, params.v_eps)
        out = out + jnp.mean(jax.nn.relu(jnp.abs(s) / drive.slip_max - 1.0) ** 2)
    return out


@dataclasses.dataclass
class DesignProblem:
    """A design problem: the rover (params), the ground, the drive, what is fitted and what
    the log will measure (channels, noise levels), and what is known already (prior
    information in log space, e.g. an earlier fit's inverse covariance; zero if nothing)."""

    params: object
    terrain: object
    drive: Drive
    names: tuple[str, ...]
    channels: tuple[str, ...]
    sigma: np.ndarray
    prior: np.ndarray
    kind: str = "D"
    segment_seconds: float = 0.5
    holdout: float = 0.2
    chain_seconds: float = 4.0

    def __post_init__(self):
        self.layout = layout(self.drive, self.segment_seconds, self.holdout, self.chain_seconds)
        self._objective = jax.jit(jax.value_and_grad(self._penalised, has_aux=True))
        self._info = jax.jit(self._information_of)

    def _information_of(self, u):
        commands, states = simulate(self.params, self.terrain, u, self.drive)
        info = information(self.params, self.terrain, commands, states, self.names,
                           self.channels, self.sigma, self.layout, self.drive)
        return info, excess(self.params, commands, states, self.drive), states

    def _penalised(self, design):
        info, over, _ = self._information_of(schedule(design, self.drive))
        value = criterion(info + jnp.asarray(self.prior), self.kind)
        return value - _PENALTY * over, (value, over)

    def value_and_grad(self, design):
        """(penalised criterion, its gradient, (criterion, excess)) at a design vector."""
        (v, aux), g = self._objective(jnp.asarray(design, float))
        return float(v), np.asarray(g), tuple(float(a) for a in aux)

    def assess(self, u) -> dict:
        """What a drive with inputs u (K, 3) predicts: the information of the new drive
        alone, the predicted standard errors (log space, that is relative) of the new drive
        and of it together with the prior, and the run's peaks."""
        info, over, states = self._info(jnp.asarray(u, float))
        info = np.asarray(info)
        states = np.asarray(states)

        def std(m):
            try:
                return np.sqrt(np.clip(np.diag(np.linalg.inv(m)), 0.0, None))
            except np.linalg.LinAlgError:
                return np.full(len(self.names), np.inf)

        return {"information": info, "std": std(info), "std_with_prior": std(info + self.prior),
                "criterion": float(criterion(jnp.asarray(info + self.prior), self.kind)),
                "excess": float(over), "max_speed": float(np.max(np.abs(states[:, 4])))}


def optimise(problem: DesignProblem, design=None, iterations: int = 30, step: float = 0.05,
             progress=None):
    """Gradient ascent on the penalised criterion with an adaptive step: a step (in design
    units, the limits') along the normalised gradient is kept where it raises the penalised
    criterion and grown by 1.5, else halved and tried again. Returns (best design, history of
    (criterion, excess), seconds)."""
    t0 = time.perf_counter()
    x = initial_design() if design is None else np.asarray(design, float)
    if iterations == 0:
        return x, [], time.perf_counter() - t0
    value, grad, aux = problem.value_and_grad(x)
    history = [aux]
    for it in range(iterations):
        norm = float(np.linalg.norm(grad))
        if not np.isfinite(norm) or norm == 0.0:
            break
        trial = x + step * grad / norm
        v, g, a = problem.value_and_grad(trial)
        if np.isfinite(v) and v > value:
            x, value, grad, aux = trial, v, g, a
            step *= 1.5
        else:
            step *= 0.5
        history.append(aux)
        if progress is not None:
            progress(f"iteration {it + 1}: criterion {aux[0]:.4g}, limit excess {aux[1]:.2g}, "
                     f"step {step:.3g}")
        if step < 1e-4:
            break
    return x, history, time.perf_counter() - t0
