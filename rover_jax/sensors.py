"""Field sensors for simulated logs: each measured channel at its own rate, with its own noise,
constant offset and latency (docs/interfaces.md, Sensor channels; `simulate --sensors`).

A sensor set is a JSON object {CHANNEL: {"rate": HZ, "noise": STD, "offset": BIAS, "delay": S}}
(every key optional: rate defaults to the log's rate, the others to 0; noise and offset in the
channel's SI unit), and optionally "k_t": K [N m/A]: the wheel motors then log their currents
(`current_f`, `current_r` = torque / K) instead of their torques. `FIELD` is what a field rover of this kind records: wheel encoders, a
chassis IMU (gyro with a bias, accelerometer), strut potentiometers, the arm joint encoder and
a position from visual odometry at 10 Hz; no z, pitch, speeds or tyre forces.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import UsageError
from .files import read_json

FIELD = {
    "omega_f": {"noise": 0.05},
    "omega_r": {"noise": 0.05},
    "pitch_rate": {"noise": 0.002, "offset": 0.01},
    "acc_x": {"noise": 0.02},
    "acc_z": {"noise": 0.02},
    "susp_f": {"rate": 50.0, "noise": 2e-4},
    "susp_r": {"rate": 50.0, "noise": 2e-4},
    "arm": {"noise": 1e-3},
    "x": {"rate": 10.0, "noise": 0.01},
}
_KEYS = ("rate", "noise", "offset", "delay")


def load_sensors(spec: str, channels) -> dict:
    """The sensor set named by `spec` ("field" or a JSON file), checked against the channels
    the model records; UsageError (one line) on anything wrong."""
    if spec == "field":
        raw = FIELD
    else:
        raw = read_json(spec, f"--sensors {spec}")
    if not isinstance(raw, dict) or not raw:
        raise UsageError(f"--sensors {spec}: expected a JSON object of channels")
    out = {}
    for c, s in raw.items():
        if c == "k_t":
            if not isinstance(s, (int, float)) or not (math.isfinite(s) and s > 0):
                raise UsageError(f"--sensors {spec}: k_t must be a positive number, got {s!r}")
            out[c] = float(s)
            continue
        if c not in channels:
            raise UsageError(f"--sensors {spec}: unknown channel '{c}' (known: {', '.join(channels)})")
        if not isinstance(s, dict) or any(k not in _KEYS for k in s):
            raise UsageError(f"--sensors {spec}: channel '{c}' takes an object with keys "
                             f"{', '.join(_KEYS)}")
        vals = {}
        for k in _KEYS:
            v = s.get(k, None)
            if v is None:
                continue
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise UsageError(f"--sensors {spec}: {c}.{k} must be a number, got {v!r}")
            if k in ("rate", "noise", "delay") and (v < 0 or (k == "rate" and v == 0)):
                raise UsageError(f"--sensors {spec}: {c}.{k} must be "
                                 f"{'positive' if k == 'rate' else 'non-negative'}, got {v}")
            vals[k] = float(v)
        out[c] = vals
    return out


def sensor_columns(t: np.ndarray, rows: dict, sensors: dict, log_rate: float, seed: int):
    """(columns, noise_std, truth) of the measured channels: each clean record delayed by its
    latency (read at t - delay, held before the first sample), offset, noisy, and kept at its
    own rate (every round(log_rate / rate)-th sample, the others NaN: not sampled). truth
    holds the offsets and delays as `offset:CHANNEL`, `delay:CHANNEL`."""
    rng = np.random.default_rng([int(seed), 3])
    columns, noise_std, truth = {}, {}, {}
    for c, s in sensors.items():
        if c == "k_t":
            continue
        clean = np.asarray(rows[c], dtype=float)
        delay = s.get("delay", 0.0)
        if delay > 0:
            clean = np.interp(t - delay, t, clean)
        every = max(1, int(round(log_rate / s.get("rate", log_rate))))
        if abs(log_rate / every - s.get("rate", log_rate)) > 1e-6 * log_rate:
            raise UsageError(f"--sensors: {c} at {s['rate']:g} Hz does not divide the log's "
                             f"{log_rate:g} Hz")
        value = clean + s.get("offset", 0.0) + rng.normal(0.0, 1.0, clean.shape) * s.get("noise", 0.0)
        taken = np.arange(t.size) % every == 0
        columns[c] = np.where(taken, value, np.nan)
        noise_std[c] = s.get("noise", 0.0)
        if "offset" in s:
            truth[f"offset:{c}"] = s["offset"]
        if "delay" in s:
            truth[f"delay:{c}"] = s["delay"]
    return columns, noise_std, truth


def motor_columns(rows: dict, inputs, sensors: dict) -> tuple[dict, dict]:
    """(columns, truth) of the inputs: the torques as recorded, or with "k_t" in the set the
    wheel motors' currents (torque / k_t; the arm's torque stays) and truth's k_t."""
    k_t = sensors.get("k_t")
    if k_t is None:
        return {c: rows[c] for c in inputs}, {}
    currents = {"torque_f": "current_f", "torque_r": "current_r"}
    return ({currents.get(c, c): rows[c] / k_t if c in currents else rows[c] for c in inputs},
            {"k_t": k_t})
