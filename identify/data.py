"""Logs prepared for a fit: multiple-shooting segments as stacked arrays.

Every log is cut into segments of `segment_samples` sample intervals. A segment starts from
its own estimated state (10 numbers: q_b, q_b', wheel spin rates), replays the log's inputs
with zero-order hold over each sample interval (`substeps` integrator steps per interval, so
samples are compared at their own times, uniform or not) and is compared with the
measurements at every sample it reaches. All segments of all logs share one length (the last
segment of a log is padded with masked samples), so one `vmap` runs them all at once.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from rover_jax import terrain as terrain_mod
from rover_jax.logs import PLANAR_OUTPUTS, Log

# The ten states a segment starts from (wheel spin angles do not enter the dynamics).
STATE_COLUMNS = ("x", "z", "pitch", "arm", "vx", "vz", "pitch_rate", "arm_rate",
                 "omega_f", "omega_r")
# Scale of a continuity mismatch between segments, per state [SI]: the size of a
# discrepancy that counts as one standard deviation of the penalty.
# Segment starts slower than this [m/s] are guessed at rest (see _guess_states).
_REST_SPEED = 0.05
CONTINUITY_SCALE = np.array([1e-3, 1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3, 1e-3, 1e-2, 1e-2])


@dataclasses.dataclass
class Segments:
    """Stacked segments (S of them, L sample intervals each, C measured channels)."""

    t: np.ndarray  # (S, L) interval start times [s]
    dt: np.ndarray  # (S, L) interval lengths [s]
    u: np.ndarray  # (S, L, 3) held inputs (torque_f, torque_r, torque_arm)
    y: np.ndarray  # (S, L + 1, C) measurements at the segment start and each interval end
    mask: np.ndarray  # (S, L + 1, C) which of them count
    terrain_index: np.ndarray  # (S,) index into `terrains`
    log_index: np.ndarray  # (S,)
    next_segment: np.ndarray  # (S,) index of the following segment of the same log, or -1
    state_guess: np.ndarray  # (S, 10) first guess of every segment's initial state
    channels: tuple[str, ...]
    terrains: list
    n_samples: int  # real (unpadded) measurement samples counted, all channels


def _guess_states(log: Log, starts: np.ndarray, R: tuple[float, float], psi0: float) -> np.ndarray:
    """Initial states from the measurements where they exist, else from neighbours."""
    cols = log.columns
    t = log.t
    n = len(t)
    out = np.zeros((len(starts), 10))

    def deriv(name):
        return np.gradient(cols[name], t) if name in cols else None

    for k, name in enumerate(STATE_COLUMNS):
        if name in ("omega_f", "omega_r"):
            continue
        if name in cols:
            out[:, k] = cols[name][starts]
            continue
        base = {"vx": "x", "vz": "z", "pitch_rate": "pitch", "arm_rate": "arm"}.get(name)
        if base is not None and base in cols:
            out[:, k] = deriv(base)[starts]
        elif name == "arm":
            out[:, k] = psi0
    # Position: the terrain under the wheels depends on X to a fraction of a bump, while a
    # position sensor is often far noisier than a speed sensor (with the simulator's
    # relative noise, 0.1 m against 0.01 m/s on the example log). A segment started a bump
    # away stalls in a wrong minimum, so X is guessed from the integrated speed, offset to
    # match the measured positions in the least-squares sense.
    if "x" in cols and "vx" in cols:
        v = cols["vx"]
        integral = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
        out[:, 0] = (integral + np.mean(cols["x"] - integral))[starts]
    # Wheel spin: rolling without slip at the measured ground speed. A measured spin rate is
    # a worse first guess: at low speed its noise alone means large slip, where the tyre
    # force saturates and its gradient vanishes, and the fit can stall there; from zero slip
    # (the linear tyre range) it moves to the true slip, saturated or not.
    # Below the slip regularisation speed even a small speed error is a large slip (at
    # 1 cm/s, 20% with v_eps = 5 cm/s); a start that slow is taken as rolling from rest.
    if "vx" in cols or "x" in cols:
        speed = np.where(np.abs(out[:, 4]) < _REST_SPEED, 0.0, out[:, 4])
        out[:, 4] = speed
        out[:, 8], out[:, 9] = speed / R[0], speed / R[1]
    else:
        for k, name in ((8, "omega_f"), (9, "omega_r")):
            if name in cols:
                out[:, k] = cols[name][starts]
    return out


def build_segments(logs: list[Log], terrains: list, segment_seconds: float, R, psi0,
                   channels: tuple[str, ...] | None = None) -> Segments:
    """Cut logs into equal-length segments of about `segment_seconds`."""
    present = [c for c in PLANAR_OUTPUTS if any(c in lg.columns for lg in logs)]
    channels = tuple(channels or present)
    # One segment length (in samples) for all logs, from the median sample interval.
    dts = np.concatenate([np.diff(lg.t) for lg in logs])
    L = max(2, int(round(segment_seconds / float(np.median(dts)))))
    typical_dt = float(np.median(dts))
    rows = dict(t=[], dt=[], u=[], y=[], mask=[], ti=[], li=[], nxt=[], guess=[])
    n_samples = 0
    for li, lg in enumerate(logs):
        t = lg.t
        n = len(t)
        K = n - 1
        n_seg = max(1, math.ceil(K / L))
        starts = np.arange(n_seg) * L
        guess = _guess_states(lg, starts, R, psi0)
        u_all = np.stack([lg.columns[c] if c in lg.columns else np.full(n, np.nan)
                          for c in ("torque_f", "torque_r", "torque_arm")], axis=1)
        y_all = np.stack([lg.columns[c] if c in lg.columns else np.zeros(n) for c in channels], 1)
        m_all = np.stack([np.full(n, c in lg.columns) for c in channels], 1)
        base = len(rows["t"])
        for j, s in enumerate(starts):
            idx = s + np.arange(L)  # interval indices
            real = idx < K
            idx_c = np.minimum(idx, K - 1)
            tt = np.where(real, t[idx_c], t[K] + (idx - K + 1) * typical_dt)
            dd = np.where(real, np.diff(t)[idx_c], typical_dt)
            uu = u_all[idx_c]
            samp = s + np.arange(L + 1)
            real_s = samp <= K
            samp_c = np.minimum(samp, K)
            yy = y_all[samp_c]
            mm = m_all[samp_c] & real_s[:, None]
            # Every segment also sees its own first sample (the previous segment's last):
            # it anchors the segment's initial state to the measurements directly, so no
            # segment can drift to another solution (a different wheel-slip regime, say)
            # that only the continuity penalty would argue against. Those S samples count
            # twice, a weight error below 1% on 100-sample segments.
            n_samples += int(mm.sum())
            rows["t"].append(tt)
            rows["dt"].append(dd)
            rows["u"].append(uu)
            rows["y"].append(yy)
            rows["mask"].append(mm)
            rows["ti"].append(li)
            rows["li"].append(li)
            rows["nxt"].append(base + j + 1 if j + 1 < n_seg else -1)
            rows["guess"].append(guess[j])
    return Segments(
        t=np.array(rows["t"]), dt=np.array(rows["dt"]), u=np.array(rows["u"]),
        y=np.array(rows["y"]), mask=np.array(rows["mask"]), terrain_index=np.array(rows["ti"]),
        log_index=np.array(rows["li"]), next_segment=np.array(rows["nxt"]),
        state_guess=np.array(rows["guess"]), channels=channels, terrains=terrains,
        n_samples=n_samples)


def terrain_for_log(log: Log, default_spec: str = "flat"):
    """The terrain a log was recorded on: its metadata's spec, else `default_spec`."""
    spec = log.meta.get("terrain") or default_spec
    if isinstance(spec, dict):
        spec = spec.get("spec", default_spec)
    return terrain_mod.parse_terrain_spec(str(spec))
