"""Sensor parameters a fit estimates beside the rover's physical ones.

- `offset:CHANNEL`: a constant bias of a measured channel (a gyro's zero-rate offset, a
  potentiometer's mounting angle); the model's prediction of that channel plus the offset is
  compared with the samples. Its scale is the channel's noise level.
- `delay:CHANNEL` [s]: the channel's latency; a sample stamped t holds what the model
  predicts at t - delay, read by linear interpolation between the segment's samples. It is
  searched within [0, MAX_DELAY_SAMPLES] sample intervals, and the channel's first
  MAX_DELAY_SAMPLES samples of every segment are not compared (`delay_mask`): for them t -
  delay may fall before the segment's start, where the segment has no prediction (an
  extrapolation there misfits a fast signal: a gyro's at a wheel burst read 1.8x its noise).
  Its scale is the sample interval.

Unlike a physical parameter either may have either sign and be zero, so both are fitted on a
linear scale (value = scale * theta) rather than in log space; the interval is
value +- 1.96 std, and a sensor parameter counts as determined by the data when its std is
below its scale.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from rover_jax.logs import current_of
from rover_jax.parameters import ParameterError

OFFSET = "offset:"
DELAY = "delay:"
# The wheel motors' torque constant [N m/A], for logs that record currents instead of
# torques; positive, so fitted in log space like a physical parameter.
K_T = "k_t"
# The delay search's upper bound [sample intervals].
MAX_DELAY_SAMPLES = 10


def is_offset(name: str) -> bool:
    return name.startswith(OFFSET)


def is_delay(name: str) -> bool:
    return name.startswith(DELAY)


def is_sensor(name: str) -> bool:
    return is_offset(name) or is_delay(name)


def is_rover_parameter(name: str) -> bool:
    """Whether `name` is a field of the rover's parameters (not an instrument's: an offset,
    a delay, k_t)."""
    return not (is_sensor(name) or name == K_T)


def channel_of(name: str) -> str:
    """The measured channel a sensor parameter belongs to."""
    return name.split(":", 1)[1]


def motor_constant(names, ref_values, theta, fixed):
    """k_t: from theta where it is fitted (log space about its start), else `fixed`."""
    if K_T in names:
        i = list(names).index(K_T)
        return ref_values[i] * jnp.exp(theta[i])
    return fixed


def check_names(names, rover) -> None:
    """ParameterError (one line) unless every name is a parameter of the rover, k_t (planar),
    or the offset or delay of a channel its model predicts, each named once."""
    known = rover.parameters.names
    kind = rover.parameters.kind
    for n in names:
        if is_sensor(n):
            if channel_of(n) not in rover.outputs:
                raise ParameterError(f"'{n}' in --fit: {channel_of(n)!r} is not a channel the "
                                     f"{rover.name} model predicts ({', '.join(rover.outputs)})")
        elif n == K_T:
            if not any(current_of(c) for c in rover.inputs):
                raise ParameterError(f"k_t in --fit: the {rover.name} rover's logs give torques")
        elif n not in known:
            raise ParameterError(f"unknown {kind}parameter '{n}' in --fit (known: "
                                 f"{', '.join(known)}, k_t, offset:CHANNEL, delay:CHANNEL)")
    if len(set(names)) != len(names):
        raise ParameterError("--fit lists a parameter twice")


def split_assignments(parameters, items) -> tuple[dict, dict]:
    """NAME=VALUE items (--set, --init; each may hold several, comma-separated) as (physical
    parameters, sensor parameters and k_t) dicts."""
    sensor, physical = {}, []
    for item in items or ():
        for part in str(item).split(","):
            name = part.split("=", 1)[0].strip()
            if is_rover_parameter(name):
                physical.append(part)
                continue
            try:
                sensor[name] = float(part.split("=", 1)[1])
            except (IndexError, ValueError):
                raise ParameterError(f"bad assignment '{part.strip()}' (expected NAME=VALUE)") from None
            if name == K_T and not sensor[name] > 0:
                raise ParameterError(f"k_t must be positive, got {sensor[name]:g}")
    return parameters.parse_assignments(physical), sensor


def apply(names, channels, scales, theta, pred, dt):
    """The model's predictions (S, L + 1, C) as the sensors report them: each delayed channel
    read at t - delay, then each offset added. dt (S, L): the segments' sample intervals.
    JAX-traceable (names and channels are static)."""
    for i, n in enumerate(names):
        if is_delay(n):
            c = channels.index(channel_of(n))
            pred = pred.at[..., c].set(_delayed(pred[..., c], scales[i] * theta[i], dt))
    for i, n in enumerate(names):
        if is_offset(n):
            c = channels.index(channel_of(n))
            pred = pred.at[..., c].add(scales[i] * theta[i])
    return pred


def delay_mask(names, channels, mask):
    """The segments' mask (S, L + 1, C) without the first MAX_DELAY_SAMPLES samples of each
    delayed channel (see the module docstring)."""
    mask = mask.copy()
    for n in names:
        if is_delay(n):
            mask[:, :MAX_DELAY_SAMPLES, list(channels).index(channel_of(n))] = False
    return mask


def _delayed(y, delay, dt):
    """y (S, L + 1) at its sample times t_j read at t_j - delay: linear interpolation at the
    fractional sample j - delay / h (h each segment's mean interval); samples whose
    fractional index falls before 0 are masked (`delay_mask`), their value extrapolated."""
    n = y.shape[-1]
    f = jnp.arange(n, dtype=y.dtype)[None, :] - delay / jnp.mean(dt, axis=-1, keepdims=True)
    k = jnp.clip(jnp.floor(f), 0, n - 2).astype(jnp.int32)
    w = f - k
    y0 = jnp.take_along_axis(y, k, axis=-1)
    y1 = jnp.take_along_axis(y, k + 1, axis=-1)
    return y0 + w * (y1 - y0)


def scale(name: str, channels, sigma, sample_interval: float) -> float:
    """A sensor parameter's scale: its channel's noise level (offset) or the sample interval
    (delay)."""
    if is_offset(name):
        return float(sigma[list(channels).index(channel_of(name))])
    return float(sample_interval)


def linear_mask(names) -> np.ndarray:
    """(P,) True for the parameters fitted on a linear scale (the sensor parameters)."""
    return np.array([is_sensor(n) for n in names], dtype=bool)
