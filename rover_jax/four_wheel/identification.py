"""What identification needs of the four-wheel rover (docs/model.md 9, planar-motion model
without load transfer): the segment state vector and the first guesses of segment start
states from a log's measured columns."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import state_guess as SG
from ..logs import FOUR_WHEEL_INPUTS as INPUTS
from ..rovers import Identification
from ..signals import filled, local_quadratic
from . import model
from .model import WHEELS, FourWheelState

STATE_NAMES = ("x", "y", "yaw", "vx", "vy", "yaw_rate") + tuple(f"omega_{w}" for w in WHEELS)


def state_from_vector(v) -> FourWheelState:
    # X, Y, yaw, their world-frame rates and the four spin rates; the spin angles do not
    # enter the dynamics, and the lagged acceleration is zero without load transfer (the
    # only four-wheel model identified here).
    zero = jnp.zeros_like(v[0])
    q = jnp.stack([v[0], v[1], v[2], zero, zero, zero, zero])
    return FourWheelState(q=q, qd=v[3:10], acc=jnp.stack([zero, zero]))


def vector_from_state(s: FourWheelState):
    return jnp.concatenate([s.q[:3], s.qd])


def guess_states(log, starts: np.ndarray, params, terrain) -> np.ndarray:
    """Pose from the rates integrated (as the planar X), rates as measured (else the
    derivative of the pose), spins rolling without slip at each wheel's own forward speed
    over ground (body twist and steering angle at the start, eq 38), for the reason the
    planar guess gives, and as a second candidate the smoothed measured spin rates; measured
    spin rates alone where the log has no body velocity."""
    cols, t = log.columns, log.t
    out = np.zeros((len(starts), 10))
    for k, (pos, rate) in enumerate((("x", "vx"), ("y", "vy"), ("yaw", "yaw_rate"))):
        integrated = SG.integrated_position(log, pos, rate)
        if integrated is not None:
            out[:, k] = integrated[starts]
        elif pos in cols:
            out[:, k] = filled(t, cols[pos])[starts]
        if rate in cols:
            out[:, 3 + k] = filled(t, cols[rate])[starts]
        elif pos in cols:
            out[:, 3 + k] = np.gradient(filled(t, cols[pos]), t)[starts]
    if any(c in cols for c in ("x", "y", "vx", "vy")):
        rest = np.hypot(out[:, 3], out[:, 4]) < SG.REST_SPEED
        out[rest, 3:6] = 0.0
        delta = np.stack([cols[f"steer_{w}"][starts] for w in WHEELS], axis=1)
        V, _ = model.wheel_velocities(params, out[:, 2:3], out[:, 3:6].T[..., None],
                                             delta)
        out[:, 6:10] = np.asarray(V) / np.asarray(model.radii(params))
    else:
        for i, w in enumerate(WHEELS):
            if f"omega_{w}" in cols:
                out[:, 6 + i] = filled(t, cols[f"omega_{w}"])[starts]
        return out[None]
    measured = out.copy()
    for i, w in enumerate(WHEELS):
        if f"omega_{w}" in cols:
            measured[:, 6 + i] = local_quadratic(t, cols[f"omega_{w}"], starts, SG.SPIN_WINDOW)[0]
    return np.stack([out, measured])


IDENTIFICATION = Identification(
    state_size=10, state_from_vector=state_from_vector, vector_from_state=vector_from_state,
    state_names=STATE_NAMES,
    # As the planar scales: 1 mm of position, 1e-4 rad of heading, 1 mm/s, 1e-3 rad/s of yaw
    # rate and 1e-2 rad/s of wheel spin count as one standard deviation of the penalty.
    continuity_scale=np.array([1e-3, 1e-3, 1e-4, 1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2, 1e-2]),
    guess_states=guess_states, default_fit=("C_x", "C_y", "mu"),
    required_inputs=lambda meta: INPUTS)
