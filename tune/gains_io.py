"""The gains file that `tune` writes and `sweep`, `montecarlo` (and anything else) read.

JSON, one object:
    {"format": "rover_jax.gains/1",
     "M_des": [[..3..], [..3..], [..3..]], "K_d": 3x3, "K_p": 3x3, "K_F": [front, rear],
     "meta": {...free-form: how they were made...}}
Units: task units of (X [m], theta [rad], z_ee [m]) for M_des, K_d, K_p; K_F [m] (N m of
wheel torque per N of traction error). A file may give a diagonal as a list of 3 numbers.
The four-wheel rover's file has the same keys: task (X [m], Y [m], yaw [rad]), K_F of its
four wheels (fl, fr, rl, rr), and meta.rover = "four-wheel".
"""

from __future__ import annotations

import json
import os

import jax.numpy as jnp
import numpy as np

from rover_jax.closed_loop import Gains
from rover_jax.errors import UsageError
from rover_jax.files import read_json

FORMAT = "rover_jax.gains/1"


def gains_to_dict(gains: Gains, meta: dict | None = None) -> dict:
    d = {"format": FORMAT}
    for name in ("M_des", "K_d", "K_p", "K_F"):
        d[name] = np.asarray(getattr(gains, name), np.float64).tolist()
    d["meta"] = dict(meta or {})
    return d


def save_gains(path: str, gains: Gains, meta: dict | None = None) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as fh:
        json.dump(gains_to_dict(gains, meta), fh, indent=2)
        fh.write("\n")
    os.replace(tmp, path)


def gains_from_dict(d: dict, dtype=None, where: str = "gains", wheels: int = 2) -> Gains:
    """wheels: the length of K_F (2 planar, 4 four-wheel)."""
    dtype = dtype or jnp.result_type(float)
    if d.get("format", FORMAT) != FORMAT:
        raise UsageError(f"{where}: format {d.get('format')!r} is not {FORMAT}")
    out = {}
    for name, shape in (("M_des", (3, 3)), ("K_d", (3, 3)), ("K_p", (3, 3)), ("K_F", (wheels,))):
        if name not in d:
            raise UsageError(f"{where}: missing {name}")
        try:
            a = np.asarray(d[name], np.float64)
        except (TypeError, ValueError):
            raise UsageError(f"{where}: {name} is not numeric") from None
        if name != "K_F" and a.shape == (3,):
            a = np.diag(a)
        if a.shape != shape or not np.all(np.isfinite(a)):
            raise UsageError(f"{where}: {name} must be finite with shape {shape}, got {a.shape}")
        out[name] = jnp.asarray(a, dtype)
    return Gains(**out)


def load_gains(path: str | None, dtype=None, rover=None) -> Gains:
    """Gains from a gains file; the paper's gains when path is None or "paper". rover: whose
    gains (a `rover_jax.rovers.RoverModel` or its name; default planar): the length of K_F
    and the paper gains."""
    from rover_jax import rovers

    rover = rovers.get(rover).tuning
    if path is None or path == "paper":
        return rover.paper_gains(dtype)
    if not os.path.isfile(path):
        raise UsageError(f"gains file {path!r}: no such file")
    d = read_json(path, f"gains file {path!r}")
    if not isinstance(d, dict):
        raise UsageError(f"gains file {path!r}: expected a JSON object")
    return gains_from_dict(d, dtype, where=f"gains file {path!r}", wheels=len(rover.wheels))
