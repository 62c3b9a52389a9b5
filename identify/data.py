"""Logs prepared for a fit: multiple-shooting segments as stacked arrays.

Every log is cut into segments of `segment_samples` sample intervals. A segment starts from
its own estimated state (the rover's `identification.state_size` numbers: for the planar
rover q_b, q_b', wheel spin rates), replays the log's inputs with zero-order hold over each
sample interval (`substeps` integrator steps per interval, so samples are compared at their
own times, uniform or not) and is compared with the measurements at every sample it
reaches that has samples (a channel may miss samples: sensors at their own rates, dropouts;
those cells are masked). All segments of all logs share one length (the last segment of a log is padded with
masked samples), so one `vmap` runs them all at once.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from rover_jax import rovers
from rover_jax import terrain as terrain_mod
from rover_jax.logs import Log, LogError, current_of
from rover_jax.parameters import ParameterError
from rover_jax.planar import PLANAR
from rover_jax.rovers import RoverModel


@dataclasses.dataclass
class Segments:
    """Stacked segments (S of them, L sample intervals each, C measured channels, N states,
    M inputs)."""

    t: np.ndarray  # (S, L) interval start times [s]
    dt: np.ndarray  # (S, L) interval lengths [s]
    u: np.ndarray  # (S, L, M) held inputs (the rover's input columns)
    u_sample: np.ndarray  # (S, L + 1, M) the input row of each compared sample
    y: np.ndarray  # (S, L + 1, C) measurements at the segment start and each interval end
    mask: np.ndarray  # (S, L + 1, C) which of them count
    terrain_index: np.ndarray  # (S,) index into `terrains`
    log_index: np.ndarray  # (S,)
    next_segment: np.ndarray  # (S,) index of the following segment of the same log, or -1
    state_guess: np.ndarray  # (S, N) first guess of every segment's initial state
    # (K, S, N) candidate guesses (the first is state_guess), see identify/segment_states.py
    state_candidates: np.ndarray
    channels: tuple[str, ...]
    terrains: list
    n_samples: int  # real (unpadded) measurement samples counted, all channels
    rover: RoverModel = PLANAR
    # (S, M) True where the segment's input column is a motor current (torque = k_t times
    # it), not a torque; None: every input is what the model takes.
    current: np.ndarray | None = None
    # (S, N) True at the state components that are positions the segment's log does not
    # measure (the rover's `unmeasured_positions`); None: none.
    unmeasured: np.ndarray | None = None


def _by_current(log: Log, rover: RoverModel) -> list[bool]:
    """Per input of the rover, whether the log gives it as a motor current (no torque column,
    its current column present)."""
    return [c not in log.columns and current_of(c) in log.columns for c in rover.inputs]


def records_currents(log: Log, rover: RoverModel) -> bool:
    """Whether the log gives a wheel motor's current in place of its torque."""
    return any(_by_current(log, rover))


def check_logs(logs: list[Log], rover: RoverModel) -> None:
    """LogError (one line: file, column) unless every log has the rover's required inputs
    and at least one column the rover's model predicts."""
    for lg in logs:
        for c in rover.identification.required_inputs(lg.meta):
            if c not in lg.columns and current_of(c) not in lg.columns:
                raise LogError(lg.path, f"required input column of the {rover.name} rover is "
                                        "missing", column=c)
        if not any(c in lg.columns for c in rover.outputs):
            raise LogError(lg.path, f"no measured column the {rover.name} model predicts; need "
                                    "at least one of " + ", ".join(rover.outputs))


def build_segments(logs: list[Log], terrains: list, segment_seconds: float, params,
                   channels: tuple[str, ...] | None = None,
                   rover: RoverModel = PLANAR) -> Segments:
    """Cut logs into equal-length segments of about `segment_seconds`; `params` (the first
    guess) serves the initial-state guesses."""
    present = [c for c in rover.outputs if any(c in lg.columns for lg in logs)]
    channels = tuple(channels or present)
    # One segment length (in samples) for all logs, from the median sample interval.
    dts = np.concatenate([np.diff(lg.t) for lg in logs])
    L = max(2, int(round(segment_seconds / float(np.median(dts)))))
    typical_dt = float(np.median(dts))
    rows = dict(t=[], dt=[], u=[], us=[], y=[], mask=[], ti=[], li=[], nxt=[], guess=[],
                current=[], unmeasured=[])
    N = rover.identification.state_size
    n_samples = 0
    for li, lg in enumerate(logs):
        t = lg.t
        n = len(t)
        K = n - 1
        n_seg = max(1, math.ceil(K / L))
        starts = np.arange(n_seg) * L
        guess = np.array(rover.identification.guess_states(lg, starts, params, terrains[li]))
        # Without a position channel the log starts at 0 of its terrain's frame: the only
        # place the data can be tied to where no bump is in reach of the struts.
        unmeasured = np.zeros(N, bool)
        unmeasured[list(rover.identification.unmeasured_positions(lg))] = True
        guess[:, 0, unmeasured] = 0.0
        # A torque the log does not have may be given by its motor current (k_t applied in
        # the model, identify/problem.py).
        by_current = _by_current(lg, rover)
        u_all = np.stack([lg.columns[current_of(c)] if cur else
                          lg.columns[c] if c in lg.columns else np.full(n, np.nan)
                          for c, cur in zip(rover.inputs, by_current)], axis=1)
        # A sample not taken (NaN, docs/interfaces.md) is masked like a column the log lacks.
        y_all = np.stack([lg.columns[c] if c in lg.columns else np.full(n, np.nan)
                          for c in channels], 1)
        m_all = np.isfinite(y_all)
        y_all = np.where(m_all, y_all, 0.0)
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
            rows["us"].append(u_all[samp_c])
            rows["y"].append(yy)
            rows["mask"].append(mm)
            rows["ti"].append(li)
            rows["li"].append(li)
            rows["nxt"].append(base + j + 1 if j + 1 < n_seg else -1)
            rows["guess"].append(guess[:, j])
            rows["current"].append(by_current)
            rows["unmeasured"].append(unmeasured)
    # Logs may bring different numbers of candidates: pad with each segment's first.
    K = max(g.shape[0] for g in rows["guess"])
    candidates = np.stack([np.concatenate([g, np.repeat(g[:1], K - g.shape[0], 0)])
                           for g in rows["guess"]], axis=1)  # (K, S, N)
    return Segments(
        t=np.array(rows["t"]), dt=np.array(rows["dt"]), u=np.array(rows["u"]),
        u_sample=np.array(rows["us"]), y=np.array(rows["y"]), mask=np.array(rows["mask"]),
        terrain_index=np.array(rows["ti"]),
        log_index=np.array(rows["li"]), next_segment=np.array(rows["nxt"]),
        state_guess=candidates[0], state_candidates=candidates, channels=channels,
        terrains=terrains,
        n_samples=n_samples, rover=rover,
        current=np.array(rows["current"], bool) if np.any(rows["current"]) else None,
        unmeasured=np.array(rows["unmeasured"]) if np.any(rows["unmeasured"]) else None)


def terrain_for_log(log: Log, default_spec: str = "flat"):
    """The terrain a log was recorded on: its metadata's spec, else `default_spec`."""
    spec = log.meta.get("terrain") or default_spec
    if isinstance(spec, dict):
        spec = spec.get("spec", default_spec)
    return terrain_mod.parse_terrain_spec(str(spec))


def for_logs(logs) -> RoverModel:
    """The rover that made the logs, from their metadata ("rover", as `rover-jax simulate`
    writes it), else from the kind they were read as; planar when nothing says. Raises
    ParameterError if the logs disagree."""
    kinds = {str(lg.meta.get("rover") or getattr(lg, "rover", "planar")) for lg in logs}
    models = {rovers.for_log_kind(k) for k in kinds} if kinds else {PLANAR}
    if len(models) > 1:
        names = ", ".join(sorted(m.name for m in models))
        raise ParameterError(f"the logs come from different rovers ({names}); "
                             "fit them separately or name one with --rover")
    return models.pop()
