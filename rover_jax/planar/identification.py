"""What identification needs of the planar rover (docs/model.md 1-8): the segment state
vector and the first guesses of segment start states from a log's measured columns."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import state_guess as SG
from ..logs import PLANAR_INPUTS
from ..rovers import Identification
from ..signals import local_quadratic
from .model import State
from .registration import register

# X candidates without a position channel: _X_OFFSETS spread evenly over +-(floor + rate *
# distance travelled) [m] around the integrated wheel speed.
_X_OFFSETS = 9
_X_DRIFT_FLOOR = 0.05
_X_DRIFT_RATE = 0.05

STATE_NAMES = ("x", "z", "pitch", "arm", "vx", "vz", "pitch_rate", "arm_rate", "omega_f",
               "omega_r")


def state_from_vector(v) -> State:
    # The ten states that enter the dynamics; wheel spin angles do not.
    zero = jnp.zeros_like(v[0])
    q = jnp.stack([v[0], v[1], v[2], v[3], zero, zero])
    return State(q=q, qd=v[4:10])


def vector_from_state(s: State):
    return jnp.concatenate([s.q[:4], s.qd])


def guess_states(log, starts: np.ndarray, params, terrain) -> np.ndarray:
    """Candidate start states (K, len(starts), 10) read off the measurements.

    Values and rates are local quadratic fits (rover_jax/signals.py), never differences of
    neighbouring samples: a position's noise differentiates to speeds far off. Without a
    measured rate the slope of its position serves, without either the rate is zero (z,
    pitch: the suspension's fast modes settle within a segment anyway). The forward speed
    without x or vx comes from a wheel assumed rolling, and X from that speed integrated from
    0 at the log's start, with offsets over its drift; one more X candidate is matched to the
    terrain under the struts (registration.py), which holds after a spin-out. A
    wheel's spin rate is either rolling without slip at that speed (a good start in the
    linear tyre range, where a spin rate's noise alone can mean a saturated slip at low
    speed) or its smoothed measurement (a wheel spinning out); every
    combination is a candidate, and the states-only fit keeps per segment the one that
    explains the segment best (identify/segment_states.py).
    """
    R = (float(params.R_F), float(params.R_R))
    cols, t = log.columns, log.t
    base = np.zeros((len(starts), 10))
    for k, (pos, rate) in enumerate((("x", "vx"), ("z", "vz"), ("pitch", "pitch_rate"),
                                     ("arm", "arm_rate"))):
        if pos in cols:
            base[:, k] = SG.smoothed(log, pos, starts, SG.VALUE_WINDOW)[0]
            base[:, 4 + k] = SG.smoothed(log, pos, starts, SG.SLOPE_WINDOW)[1]
        elif pos == "arm":
            base[:, k] = float(params.psi0)
        if rate in cols:
            base[:, 4 + k] = SG.smoothed(log, rate, starts, SG.VALUE_WINDOW)[0]
    # Position: the terrain under the wheels depends on X to a fraction of a bump, while a
    # position sensor is often far noisier than a speed sensor; with both, X is the
    # integrated speed offset to match the measured positions in the least-squares sense.
    x = SG.integrated_position(log, "x", "vx")
    if x is not None:
        base[:, 0] = x[starts]
    spins = {w: SG.smoothed(log, f"omega_{w}", starts, SG.SPIN_WINDOW)[0]
             for w in ("f", "r") if f"omega_{w}" in cols}
    speeds = [base[:, 4]]
    if "x" not in cols and "vx" not in cols and spins:
        # Each measured wheel taken as rolling; X from the slower of the two integrated
        # (a spinning wheel overstates the speed, and a driven log spins more than it locks).
        every = np.arange(len(t))
        rolling = [R[i] * SG.smoothed(log, f"omega_{w}", every, SG.SPIN_WINDOW)[0]
                   for i, w in enumerate(("f", "r")) if w in spins]
        v = rolling[0] if len(rolling) == 1 else np.where(
            np.abs(rolling[0]) < np.abs(rolling[1]), rolling[0], rolling[1])
        x_run = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
        base[:, 0] = x_run[starts]
        speeds = [r[starts] for r in rolling]
    positions = [base[:, 0]]
    matched = None
    if "x" not in cols:
        # Without a position the integrated speed drifts (a few percent of slip), and a
        # segment placed a bump away fits its struts in a wrong minimum: X candidates spread
        # over the drift the integration may have gathered since the log's start.
        span = _X_DRIFT_FLOOR + _X_DRIFT_RATE * np.abs(base[:, 0])
        positions = [base[:, 0] + f * span for f in np.linspace(-1.0, 1.0, _X_OFFSETS)]
        # Once the wheels spin out the integrated speed runs metres ahead: X matched to the
        # terrain under the struts (rover_jax/planar/registration.py) is one more candidate, with
        # its own speed.
        matched = register(log, params, terrain)
    pairs = [(x0, sp) for x0 in positions for sp in speeds]
    if matched is not None:
        pairs.append((matched[starts], local_quadratic(t, matched, starts, SG.SLOPE_WINDOW)[1]))
    out = []
    for x0, speed in pairs:
        # Below the slip regularisation speed even a small speed error is a large slip (at
        # 1 cm/s, 20% with v_eps = 5 cm/s); a start that slow is taken as rolling from rest.
        speed = np.where(np.abs(speed) < SG.REST_SPEED, 0.0, speed)
        options = []
        for i, w in enumerate(("f", "r")):
            choice = [speed / R[i]]
            if w in spins:
                choice.append(spins[w])
            options.append(choice)
        for wf in options[0]:
            for wr in options[1]:
                c = base.copy()
                c[:, 0], c[:, 4], c[:, 8], c[:, 9] = x0, speed, wf, wr
                out.append(c)
    return np.array(out)


def required_inputs(meta) -> tuple[str, ...]:
    return tuple(c for c in PLANAR_INPUTS if not (c == "torque_arm" and meta.get("arm_locked")))


def unmeasured_positions(log) -> tuple[int, ...]:
    # X alone: the chassis height and pitch move about their static sag, not along a path.
    return () if "x" in log.columns else (0,)


def unseen_states(log) -> tuple[int, ...]:
    # The struts pin the chassis's height and pitch to the terrain under the wheels, but
    # neither where along it the rover is nor the arm's angle; the wheel speeds give the
    # forward speed, not the arm's rate.
    unseen = (("x", "vx"), ("x",)), (("arm", "arm_rate"), ("arm", "arm_rate"))
    return tuple(STATE_NAMES.index(c) for (q, rate), states in unseen
                 if q not in log.columns and rate not in log.columns for c in states)


def identification(rollout) -> Identification:
    """The planar rover's identification; rollout: the variant the fit rolls out."""
    return Identification(
        state_size=10, state_from_vector=state_from_vector, vector_from_state=vector_from_state,
        state_names=STATE_NAMES,
        # Scale of a continuity mismatch between segments, per state [SI]: the size of a
        # discrepancy that counts as one standard deviation of the penalty.
        continuity_scale=np.array([1e-3, 1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3, 1e-3, 1e-2, 1e-2]),
        guess_states=guess_states, default_fit=("K_F", "K_R", "C_F", "C_R", "C_x", "mu"),
        required_inputs=required_inputs, rollout=rollout,
        unmeasured_positions=unmeasured_positions, unseen_states=unseen_states)
