"""The identification problem in JAX: weighted residuals of all segments and their Jacobian.

Unknowns: theta = log(p / p_ref) for every fitted physical parameter (positivity by
construction; the model never sees a negative stiffness), value / scale for a sensor's
offset or delay (identify/sensors.py) and the N initial states of every segment (N =
the rover's `identification.state_size`; 10 for both rovers).
Residuals: (model - measurement) / sigma for every counted sample and channel, and the
continuity mismatch (next segment's start - this segment's end) / continuity scale.

The Jacobian comes from forward-mode autodiff in one vmapped `jvp`: one tangent per fitted
parameter, and N for the segment states. Segments are independent rollouts, so a tangent
that moves state component i of *every* segment at once yields the columns of all S
segments for that component (a colouring of the block-diagonal structure): P + N tangent
rollouts give the whole (P + N S)-column Jacobian.
"""

from __future__ import annotations

import concurrent.futures
import functools

import jax
import jax.numpy as jnp
import numpy as np

from rover_jax import terrain as terrain_mod
from rover_jax.devices import per_device
from rover_jax.rollout import Inputs, rollout
from rover_jax.rovers import RoverModel

from . import sensors
from .data import Segments
from .jacobian import SegmentJacobian


def _params(base, names, ref_values, theta):
    return base.replace(**{n: ref_values[i] * jnp.exp(theta[i]) for i, n in enumerate(names)
                           if sensors.is_rover_parameter(n)})


def _keep_state(params, ref, terrain, law, command, state):
    return state


def segment_outputs(theta, states, ref_values, base, terrains, inputs, u_sample, current, k_t,
                     names, channels, substeps, scheme, rover, reuse_solved=True):
    """Model outputs (S, L + 1, C) of every segment and its end state (S, N). current (S, M):
    1 where an input column is a motor current, which k_t (fitted, else the fixed `k_t`)
    turns into the torque; None where every input is a torque. reuse_solved: the rollouts'
    (False where reverse mode differentiates these outputs' tangents: `rover_jax.rollout`)."""
    params = _params(base, names, ref_values, theta)
    if current is not None:
        kt = sensors.motor_constant(names, ref_values, theta, k_t)
        scale = (1.0 + current * (kt - 1.0))[:, None, :]
        inputs = Inputs(t=inputs.t, dt=inputs.dt, u=inputs.u * scale)
        u_sample = u_sample * scale
    model, ident = rover.fit_rollout(), rover.identification
    ref = model.reference(params)
    law = model.default_law()

    def one(params, ref, terrain, inp, u_s, x0):
        # The state at every sample is kept and measured afterwards, the first one with the
        # others: the measurements are traced once (recorded inside the rollout as well, they
        # were 30% of the Jacobian's program). Each sample is measured under its own log
        # row's command (the one held from that sample on), as the simulator writes a row:
        # the four-wheel tyre forces depend on the steering angle at that instant.
        start = ident.state_from_vector(x0)
        end, _, ends = rollout(params, terrain, start, inp, law=law, substeps=substeps,
                               scheme=scheme, record=_keep_state, ref=ref, rover=model,
                               reuse_solved=reuse_solved)
        states = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]),
                                        start, ends)
        rec = jax.vmap(lambda s, u: model.measurements(params, ref, terrain, law, u, s))(
            states, u_s)
        pred = jnp.stack([rec[c] for c in channels], -1)
        return pred, ident.vector_from_state(end)

    # Each device rolls out its own segments (rover_jax.devices.per_device).
    segments = per_device(jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0)),
                          (False, False, True, True, True, True))
    pred, end = segments(params, ref, terrains, inputs, u_sample, states)
    return sensors.apply(names, channels, ref_values, theta, pred, inputs.dt), end


_STATIC = ("names", "channels", "substeps", "scheme", "rover")
# States-only Jacobians of up to this many primal calls' worth of slots are taken by
# forward differences (identify/segment_states.py); a primal call costs about 1/14 of one of
# the tangent program.
_FD_SLOT_CALLS = 4
# Compiled through `_programs` below, which keeps them for every Problem of the same shapes.
_outputs_jit = jax.jit(segment_outputs, static_argnames=_STATIC)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _tangents_jit(theta, states, ref_values, base, terrains, inputs, u_sample, current, k_t,
                  names, channels, substeps, scheme, rover):
    P, S, N = theta.shape[0], states.shape[0], states.shape[1]
    d_theta = jnp.concatenate([jnp.eye(P), jnp.zeros((N, P))])
    d_states = jnp.concatenate([jnp.zeros((P, S, N)),
                                jnp.broadcast_to(jnp.eye(N)[:, None, :], (N, S, N))])
    f = lambda th, st: segment_outputs(th, st, ref_values, base, terrains, inputs, u_sample,
                                        current, k_t, names, channels, substeps, scheme, rover)
    primal, tangents = jax.vmap(lambda a, b: jax.jvp(f, (theta, states), (a, b)))(d_theta, d_states)
    return jax.tree_util.tree_map(lambda a: a[0], primal), tangents


_COMPILED: dict = {}


def _programs(args, static):
    """The compiled (outputs, tangents) programs for arguments of these shapes, kept for every
    later Problem of the same shapes (a refit, a bootstrap, a test).

    Each is compiled in a thread as soon as it is lowered, the Jacobian's (the longer) first:
    XLA's CPU compiler keeps about 1.5 of this machine's 2 cores busy on one program, and the
    two together finish 1.3x sooner than one after the other (26 s against 34 s for the
    example log's), the second one's tracing overlapping the first one's compilation."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    key = (tuple(static.items()), tree,
           tuple((np.shape(a), a.dtype if hasattr(a, "dtype") else np.asarray(a).dtype)
                 for a in leaves),
           bool(jax.config.jax_enable_x64), jax.device_count())
    if key not in _COMPILED:
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            tangents = pool.submit(_tangents_jit.lower(*args, **static).compile)
            outputs = pool.submit(_outputs_jit.lower(*args, **static).compile)
            _COMPILED[key] = (outputs.result(), tangents.result())
    return _COMPILED[key]


class Problem:
    """Residuals and Jacobian of a multiple-shooting fit over stacked segments."""

    def __init__(self, segments: Segments, base, fit_names: tuple[str, ...],
                 sigma: np.ndarray, substeps: int, scheme: str = "imex",
                 continuity_weight: float = 1.0, k_t: float | None = None,
                 link_components: np.ndarray | None = None, held: np.ndarray | None = None):
        """k_t: the motor constant [N m/A] of logs that record currents: its start value
        when `k_t` is fitted, else its fixed value. link_components (S, N): which components
        of a segment's link to the next one count (default all; a link across a chain cut
        ties the unmeasured positions alone); held (S, N): which start-state components
        stay at their start values (default none; the fit holds a log's start in an
        unmeasured position)."""
        self.seg = segments
        self.rover: RoverModel = segments.rover
        self.N = self.rover.identification.state_size
        self.continuity_scale = np.asarray(self.rover.identification.continuity_scale, dtype=float)
        self.base = base
        self.names = tuple(fit_names)
        # Physical parameters are fitted in log space about their start values, offsets on
        # the scale of their channel's noise level (identify/sensors.py).
        self.linear = sensors.linear_mask(self.names)
        h = float(np.median(segments.dt))
        self.ref_values = np.array([
            sensors.scale(n, segments.channels, sigma, h) if sensors.is_sensor(n)
            else float(k_t) if n == sensors.K_T else float(getattr(base, n)) for n in self.names])
        self._current = (None if segments.current is None
                         else jnp.asarray(segments.current, dtype=float))
        self._k_t = jnp.asarray(1.0 if k_t is None else float(k_t))
        self.substeps = int(substeps)
        self.scheme = scheme
        self.sigma = np.asarray(sigma, dtype=float)
        self.continuity_weight = continuity_weight
        S = segments.t.shape[0]
        self.S = S
        self.P = len(self.names)
        self.valid_next = np.nonzero(segments.next_segment >= 0)[0]
        self.next_index = segments.next_segment[self.valid_next]
        self.link_components = (np.ones((S, self.N), bool) if link_components is None
                                else np.asarray(link_components, bool))
        self.held = np.zeros((S, self.N), bool) if held is None else np.asarray(held, bool)
        terrains = terrain_mod.stack_terrains(segments.terrains)
        self._terrains = jax.tree_util.tree_map(lambda a: a[segments.terrain_index], terrains)
        self._inputs = Inputs(t=jnp.asarray(segments.t), dt=jnp.asarray(segments.dt),
                              u=jnp.asarray(segments.u))
        self._u_sample = jnp.asarray(segments.u_sample)
        self._static = dict(names=self.names, channels=tuple(segments.channels),
                            substeps=self.substeps, scheme=self.scheme, rover=self.rover)
        self._last_jvps = None

    def _args(self, theta, states, slots=None):
        """Arguments of the compiled programs. slots: the segment each of the S rollout slots
        runs from its row of `states` (None: segment k in slot k)."""
        terrains, inputs, u_sample = self._terrains, self._inputs, self._u_sample
        current = self._current
        if slots is not None:
            terrains, inputs = (jax.tree_util.tree_map(lambda a: a[slots], tree)
                                for tree in (terrains, inputs))
            u_sample = u_sample[slots]
            current = None if current is None else current[slots]
        return (jnp.asarray(theta), jnp.asarray(states), jnp.asarray(self.ref_values),
                self.base, terrains, inputs, u_sample, current, self._k_t)

    def lower_outputs(self, theta, states):
        """The forward model's program (every segment's outputs and end state) lowered at this
        point, not compiled, and the arguments its compiled form takes: `lowered.compile()`
        measures its compilation afresh, `lowered.compile()(*args)` runs it."""
        args = self._args(theta, states)
        return _outputs_jit.lower(*args, **self._static), args

    def _outputs(self, theta, states):
        args = self._args(theta, states)
        return _programs(args, self._static)[0](*args)

    @staticmethod
    def _point(theta, states):
        return (np.asarray(theta, dtype=float).tobytes(), np.asarray(states, dtype=float).tobytes())

    def _jvps(self, theta, states):
        # The last point's outputs and tangents are kept: a solve starts where the previous
        # one stopped (a continuation stage, a restart check, the validation refit), and
        # only the assembly depends on the weights that change between them.
        key = self._point(theta, states)
        if self._last_jvps is None or self._last_jvps[0] != key:
            args = self._args(theta, states)
            out = _programs(args, self._static)[1](*args)
            self._last_jvps = (key, jax.tree_util.tree_map(np.asarray, out))
        return self._last_jvps[1]

    # -- parameters ------------------------------------------------------------------------
    def params(self, theta):
        return _params(self.base, self.names, jnp.asarray(self.ref_values), theta)

    def values(self, theta) -> np.ndarray:
        theta = np.asarray(theta, dtype=float)
        return self.ref_values * np.where(self.linear, theta, np.exp(np.where(self.linear, 0.0, theta)))

    def theta_of(self, values) -> np.ndarray:
        v = np.asarray(values, dtype=float) / self.ref_values
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(self.linear, v, np.log(np.where(self.linear, 1.0, v)))

    # -- residuals -------------------------------------------------------------------------
    def _weights(self):
        return self.seg.mask / self.sigma[None, None, :]

    def residual(self, theta, states) -> np.ndarray:
        """The residual alone: one primal rollout of every segment (about 1/14 of the cost of
        the Jacobian with its 16 tangents), for trial points that may be rejected."""
        pred, end = self.predictions(theta, states)
        return self._assemble_residual(pred, end, np.asarray(states))

    def _assemble_residual(self, pred, end, states):
        data = ((pred - self.seg.y) * self._weights()).ravel()
        return np.concatenate([data, self._continuity(states, end)])

    def _continuity(self, states, end, links=slice(None)):
        """Continuity rows of links `links`: (next segment's start - this one's end) / scale,
        NumPy or JAX arrays alike."""
        j, nxt = self.valid_next[links], self.next_index[links]
        return ((states[nxt] - end[j]) / self.continuity_scale * self.continuity_weight
                * self.link_components[j]).ravel()

    def residual_and_blocks(self, theta, states):
        """Residual vector r and the Jacobian dr/d(theta, states) (states flattened S x N) in
        block form (identify/jacobian.py)."""
        states = np.asarray(states)
        (pred, end), (dpred, dend) = self._jvps(jnp.asarray(theta), jnp.asarray(states))
        pred, end, dpred, dend = map(np.asarray, (pred, end, dpred, dend))
        r = self._assemble_residual(pred, end, states)
        P, S, N = self.P, self.S, self.N
        Jd = (dpred * self._weights()[None]).reshape(P + N, S, -1)  # (P + N, S, rows)
        # Continuity rows: (states[next] - end[j]) / scale.
        scale = self.continuity_scale / self.continuity_weight
        counted = self.link_components[self.valid_next]  # (K, N)
        de = (-dend[:, self.valid_next, :].transpose(1, 2, 0) / scale[None, :, None]
              * counted[..., None])  # (K, N, P + N)
        J = SegmentJacobian(np.ascontiguousarray(Jd[:P].transpose(1, 2, 0)),
                            np.ascontiguousarray(Jd[P:].transpose(1, 2, 0)),
                            np.ascontiguousarray(de[..., :P]), np.ascontiguousarray(de[..., P:]),
                            counted / scale, self.valid_next, self.next_index)
        return r, J

    def segment_residuals(self, theta, states) -> np.ndarray:
        """(S, R) weighted data residuals of every segment (no continuity rows)."""
        pred, _ = self.predictions(theta, states)
        return ((pred - self.seg.y) * self._weights()).reshape(self.S, -1)

    def slot_residuals(self, theta, starts, slots, jacobian: bool = False):
        """Weighted data residuals (M, R) of segments `slots` (M,) rolled out from `starts`
        (M, N), and with `jacobian` their derivatives (M, R, N) with respect to those start
        states: the compiled programs' S rollout slots filled with any segments, any number
        of times (several start candidates of one segment side by side), S per call."""
        S = self.S
        slots = np.asarray(slots, int)
        starts = np.asarray(starts, float)
        M, N = starts.shape
        if jacobian and M * (N + 1) <= _FD_SLOT_CALLS * S:
            return self._slot_differences(theta, starts, slots)
        w = self._weights()
        rs, Js = [], []
        for k in range(0, len(slots), S):
            idx = slots[k:k + S]
            n = len(idx)
            fill = np.concatenate([idx, np.full(S - n, idx[0])])
            st = np.concatenate([starts[k:k + S], np.repeat(starts[k:k + 1], S - n, 0)])
            args = self._args(theta, st, fill)
            outputs, tangents = _programs(args, self._static)
            if jacobian:
                (pred, _), (dpred, _) = tangents(*args)
                dpred = np.asarray(dpred)[self.P:, :n] * w[idx][None]  # (N, n, L + 1, C)
                Js.append(dpred.reshape(self.N, n, -1).transpose(1, 2, 0))
            else:
                pred, _ = outputs(*args)
            rs.append(((np.asarray(pred)[:n] - self.seg.y[idx]) * w[idx]).reshape(n, -1))
        r = np.concatenate(rs)
        return (r, np.ascontiguousarray(np.concatenate(Js))) if jacobian else r

    def _slot_differences(self, theta, starts, slots):
        """slot_residuals with forward differences in the start states: M (N + 1) primal
        slot rollouts, cheaper than the tangent program (P + N tangents of all S slots)
        while they fill a few of its calls. They only steer a states-only solve."""
        M, N = starts.shape
        # Steps of 1e-7 of each component, or of 100 continuity scales near zero (smaller ones
        # drown in the rollouts' round-off: a 2e-12 m step in z gave 1e-4 relative errors).
        h = 1e-7 * np.maximum(np.abs(starts), 100.0 * self.continuity_scale)
        shifted = [starts] + [starts + h[:, i:i + 1] * np.eye(N)[i] for i in range(N)]
        r = self.slot_residuals(theta, np.concatenate(shifted), np.tile(slots, N + 1))
        r = r.reshape(N + 1, M, -1)
        J = (r[1:] - r[0][None]) / h.T[:, :, None]  # (N, M, R)
        return r[0], np.ascontiguousarray(J.transpose(1, 2, 0))

    def residual_and_jacobian(self, theta, states):
        """Residual vector r and dense Jacobian dr/d(theta, states) (states flattened S x N)."""
        r, J = self.residual_and_blocks(theta, states)
        return r, J.dense()

    def predictions(self, theta, states):
        """Model outputs (S, L + 1, C) and segment end states: from the kept Jacobian
        evaluation when it is at this point, else one primal rollout."""
        if self._last_jvps is not None and self._last_jvps[0] == self._point(theta, states):
            return self._last_jvps[1][0]
        pred, end = self._outputs(jnp.asarray(theta), jnp.asarray(states))
        return np.asarray(pred), np.asarray(end)

    def data_rows(self) -> int:
        return self.S * self.seg.mask[0].size
