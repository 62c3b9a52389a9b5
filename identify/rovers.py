"""What identification needs to know about each rover: one small description per model.

The fit (data.py, problem.py, fit.py, cli.py, report.py) is written once against
`RoverID`; a rover brings

- `rover`: its `rover_jax.rollout.Rover` (step, static reference, measurements, actuator law);
- `params`: its parameter module (PARAM_NAMES, preset, validate, from_dict, to_dict,
  parse_assignments), so `--fit`, `--set` and `--init` take its docs/model.md symbols;
- the segment state vector: `state_size` numbers a multiple-shooting segment starts from (the
  states that enter the dynamics), `state_from_vector` / `vector_from_state` to and from the
  model's state, and `continuity_scale` per component;
- `guess_states(log, starts, params, terrain)`: candidate first guesses (K, S, N) of segment
  start states from the measured columns and the terrain they were recorded on (the fit
  keeps per segment the candidate that explains it best);
- `inputs` (the log columns replayed as the held command, in command order), `outputs` (the
  log columns the model predicts; a fit compares those a log has), `default_fit`, and `log_kind`
  (what `rover_jax.logs.read_log` and the simulator's metadata "rover" call it).

`PLANAR` (docs/model.md 1-8) and `FOUR_WHEEL` (docs/model.md 9, planar-motion model without load
transfer) are the two; `get(name)` accepts "planar", "four-wheel" or "four_wheel".
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax.numpy as jnp
import numpy as np

from rover_jax import four_wheel as fw_mod
from rover_jax import params as planar_params
from rover_jax.four_wheel import params as fw_params
from rover_jax.four_wheel.model import FourWheelState
from rover_jax.logs import PLANAR_INPUTS, PLANAR_OUTPUTS, PLANAR_SENSORS
from rover_jax.model import State
from rover_jax.params import ParameterError
# Stages 2-3 of the IMEX step as a loop: the Jacobian compiles and runs faster so.
from rover_jax.rollout import PLANAR_ROLLED as PLANAR_ROVER
from rover_jax.rollout import Rover

from .registration import register
from .signals import filled, local_quadratic


# eq=False: hashed by identity, so a description is a static argument of the jitted
# residual functions (its continuity scale is an array) and each rover compiles once.
@dataclasses.dataclass(frozen=True, eq=False)
class RoverID:
    """A rover as the identification sees it (see the module docstring)."""

    name: str  # command-line name: "planar", "four-wheel"
    log_kind: str  # rover_jax.logs kind and simulate's metadata "rover": "planar", "four_wheel"
    rover: Rover
    params: object  # module: PARAM_NAMES, preset, validate, from_dict, to_dict, parse_assignments
    state_size: int
    state_from_vector: Callable  # (state_size,) -> the model's state
    vector_from_state: Callable  # the model's state -> (state_size,)
    state_names: tuple[str, ...]  # one per vector component (for messages and reports)
    continuity_scale: np.ndarray  # (state_size,) [SI]
    guess_states: Callable  # (log, starts, params, terrain) -> (K, len(starts), state_size)
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    default_fit: tuple[str, ...]
    required_inputs: Callable  # log meta -> the input columns a log must have


# Segment starts slower than this [m/s] are guessed at rest (see the guesses below).
_REST_SPEED = 0.05
# Half-widths [s] of the local quadratic fits of the guesses: positions' values, their
# slopes (the speed guess; noise on it falls as the window's length to the -1.5), spin rates
# (a wheel breaking loose changes its spin within a few tens of milliseconds).
_VALUE_WINDOW = 0.06
_SLOPE_WINDOW = 0.15
_SPIN_WINDOW = 0.03
# X candidates without a position channel: _X_OFFSETS spread evenly over +-(floor + rate *
# distance travelled) [m] around the integrated wheel speed.
_X_OFFSETS = 9
_X_DRIFT_FLOOR = 0.05
_X_DRIFT_RATE = 0.05


def _integrated_position(log, pos: str, rate: str) -> np.ndarray | None:
    """A position channel rebuilt from its (usually much less noisy) rate, offset to match the
    measured positions in the least-squares sense; None unless both are logged."""
    cols, t = log.columns, log.t
    if pos not in cols or rate not in cols:
        return None
    v = filled(t, cols[rate])
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    return integral + np.nanmean(cols[pos] - integral)


# ---------------------------------------------------------------------------------------------
# Planar rover (docs/model.md 1-8)

_PLANAR_STATES = ("x", "z", "pitch", "arm", "vx", "vz", "pitch_rate", "arm_rate",
                  "omega_f", "omega_r")


def _planar_from_vector(v) -> State:
    # The ten states that enter the dynamics; wheel spin angles do not.
    zero = jnp.zeros_like(v[0])
    q = jnp.stack([v[0], v[1], v[2], v[3], zero, zero])
    return State(q=q, qd=v[4:10])


def _planar_to_vector(s: State):
    return jnp.concatenate([s.q[:4], s.qd])


def _smoothed(log, name, at, half_width):
    """Local-quadratic value and slope of a measured column at sample indices `at`."""
    return local_quadratic(log.t, log.columns[name], at, half_width)


def _planar_guess(log, starts: np.ndarray, params, terrain) -> np.ndarray:
    """Candidate start states (K, len(starts), 10) read off the measurements.

    Values and rates are local quadratic fits (identify/signals.py), never differences of
    neighbouring samples: a position's noise differentiates to speeds far off. Without a
    measured rate the slope of its position serves, without either the rate is zero (z,
    pitch: the suspension's fast modes settle within a segment anyway). The forward speed
    without x or vx comes from a wheel assumed rolling, and X from that speed integrated from
    0 at the log's start, with offsets over its drift; one more X candidate is matched to the
    terrain under the struts (identify/registration.py), which holds after a spin-out. A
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
            base[:, k] = _smoothed(log, pos, starts, _VALUE_WINDOW)[0]
            base[:, 4 + k] = _smoothed(log, pos, starts, _SLOPE_WINDOW)[1]
        elif pos == "arm":
            base[:, k] = float(params.psi0)
        if rate in cols:
            base[:, 4 + k] = _smoothed(log, rate, starts, _VALUE_WINDOW)[0]
    # Position: the terrain under the wheels depends on X to a fraction of a bump, while a
    # position sensor is often far noisier than a speed sensor; with both, X is the
    # integrated speed offset to match the measured positions in the least-squares sense.
    x = _integrated_position(log, "x", "vx")
    if x is not None:
        base[:, 0] = x[starts]
    spins = {w: _smoothed(log, f"omega_{w}", starts, _SPIN_WINDOW)[0]
             for w in ("f", "r") if f"omega_{w}" in cols}
    speeds = [base[:, 4]]
    if "x" not in cols and "vx" not in cols and spins:
        # Each measured wheel taken as rolling; X from the slower of the two integrated
        # (a spinning wheel overstates the speed, and a driven log spins more than it locks).
        every = np.arange(len(t))
        rolling = [R[i] * _smoothed(log, f"omega_{w}", every, _SPIN_WINDOW)[0]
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
        # terrain under the struts (identify/registration.py) is one more candidate, with
        # its own speed.
        matched = register(log, params, terrain)
    pairs = [(x0, sp) for x0 in positions for sp in speeds]
    if matched is not None:
        pairs.append((matched[starts], local_quadratic(t, matched, starts, _SLOPE_WINDOW)[1]))
    out = []
    for x0, speed in pairs:
        # Below the slip regularisation speed even a small speed error is a large slip (at
        # 1 cm/s, 20% with v_eps = 5 cm/s); a start that slow is taken as rolling from rest.
        speed = np.where(np.abs(speed) < _REST_SPEED, 0.0, speed)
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


def _planar_required(meta) -> tuple[str, ...]:
    return tuple(c for c in PLANAR_INPUTS if not (c == "torque_arm" and meta.get("arm_locked")))


PLANAR = RoverID(
    name="planar", log_kind="planar", rover=PLANAR_ROVER, params=planar_params,
    state_size=10, state_from_vector=_planar_from_vector, vector_from_state=_planar_to_vector,
    state_names=_PLANAR_STATES,
    # Scale of a continuity mismatch between segments, per state [SI]: the size of a
    # discrepancy that counts as one standard deviation of the penalty.
    continuity_scale=np.array([1e-3, 1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3, 1e-3, 1e-2, 1e-2]),
    guess_states=_planar_guess, inputs=PLANAR_INPUTS, outputs=PLANAR_OUTPUTS + PLANAR_SENSORS,
    default_fit=("K_F", "K_R", "C_F", "C_R", "C_x", "mu"), required_inputs=_planar_required,
)


# ---------------------------------------------------------------------------------------------
# Four-wheel rover (docs/model.md 9): body in the horizontal plane

_WHEELS = fw_mod.WHEELS
_FW_STATES = ("x", "y", "yaw", "vx", "vy", "yaw_rate") + tuple(f"omega_{w}" for w in _WHEELS)


def _fw_from_vector(v) -> FourWheelState:
    # X, Y, yaw, their world-frame rates and the four spin rates; the spin angles do not
    # enter the dynamics, and the lagged acceleration is zero without load transfer (the
    # only four-wheel model identified here).
    zero = jnp.zeros_like(v[0])
    q = jnp.stack([v[0], v[1], v[2], zero, zero, zero, zero])
    return FourWheelState(q=q, qd=v[3:10], acc=jnp.stack([zero, zero]))


def _fw_to_vector(s: FourWheelState):
    return jnp.concatenate([s.q[:3], s.qd])


def _fw_guess(log, starts: np.ndarray, params, terrain) -> np.ndarray:
    """Pose from the rates integrated (as the planar X), rates as measured (else the
    derivative of the pose), spins rolling without slip at each wheel's own forward speed
    over ground (body twist and steering angle at the start, eq 38), for the reason the
    planar guess gives, and as a second candidate the smoothed measured spin rates; measured
    spin rates alone where the log has no body velocity."""
    cols, t = log.columns, log.t
    out = np.zeros((len(starts), 10))
    for k, (pos, rate) in enumerate((("x", "vx"), ("y", "vy"), ("yaw", "yaw_rate"))):
        integrated = _integrated_position(log, pos, rate)
        if integrated is not None:
            out[:, k] = integrated[starts]
        elif pos in cols:
            out[:, k] = filled(t, cols[pos])[starts]
        if rate in cols:
            out[:, 3 + k] = filled(t, cols[rate])[starts]
        elif pos in cols:
            out[:, 3 + k] = np.gradient(filled(t, cols[pos]), t)[starts]
    if any(c in cols for c in ("x", "y", "vx", "vy")):
        rest = np.hypot(out[:, 3], out[:, 4]) < _REST_SPEED
        out[rest, 3:6] = 0.0
        delta = np.stack([cols[f"steer_{w}"][starts] for w in _WHEELS], axis=1)
        V, _ = fw_mod.model.wheel_velocities(params, out[:, 2:3], out[:, 3:6].T[..., None],
                                             delta)
        out[:, 6:10] = np.asarray(V) / np.asarray(fw_mod.model.radii(params))
    else:
        for i, w in enumerate(_WHEELS):
            if f"omega_{w}" in cols:
                out[:, 6 + i] = filled(t, cols[f"omega_{w}"])[starts]
        return out[None]
    measured = out.copy()
    for i, w in enumerate(_WHEELS):
        if f"omega_{w}" in cols:
            measured[:, 6 + i] = local_quadratic(t, cols[f"omega_{w}"], starts, _SPIN_WINDOW)[0]
    return np.stack([out, measured])


FOUR_WHEEL = RoverID(
    name="four-wheel", log_kind="four_wheel", rover=fw_mod.FOUR_WHEEL, params=fw_params,
    state_size=10, state_from_vector=_fw_from_vector, vector_from_state=_fw_to_vector,
    state_names=_FW_STATES,
    # As the planar scales: 1 mm of position, 1e-4 rad of heading, 1 mm/s, 1e-3 rad/s of yaw
    # rate and 1e-2 rad/s of wheel spin count as one standard deviation of the penalty.
    continuity_scale=np.array([1e-3, 1e-3, 1e-4, 1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2, 1e-2]),
    guess_states=_fw_guess, inputs=fw_mod.INPUTS, outputs=fw_mod.OUTPUTS,
    default_fit=("C_x", "C_y", "mu"), required_inputs=lambda meta: fw_mod.INPUTS,
)

ROVERS = {"planar": PLANAR, "four-wheel": FOUR_WHEEL, "four_wheel": FOUR_WHEEL}


def get(rover: "str | RoverID | None") -> RoverID:
    """The description for a name ("planar", "four-wheel", "four_wheel"); None: planar."""
    if rover is None:
        return PLANAR
    if isinstance(rover, RoverID):
        return rover
    if rover not in ROVERS:
        raise ParameterError(f"unknown rover '{rover}' (known: planar, four-wheel)")
    return ROVERS[rover]


def for_logs(logs) -> RoverID:
    """The rover that made the logs, from their metadata ("rover", as `rover-jax simulate`
    writes it), else from the kind they were read as; planar when nothing says. Raises
    ParameterError if the logs disagree."""
    kinds = {str(lg.meta.get("rover") or getattr(lg, "rover", "planar")) for lg in logs}
    kinds = {get(k).name for k in kinds} if kinds else {"planar"}
    if len(kinds) > 1:
        raise ParameterError(f"the logs come from different rovers ({', '.join(sorted(kinds))}); "
                             "fit them separately or name one with --rover")
    return get(kinds.pop())
