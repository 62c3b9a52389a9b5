"""Does the fitted model explain the data? The `adequate` flag and the warnings of a fit.

A least-squares optimum always exists; whether it means anything is a separate question,
answered here from the residuals, not from the optimiser:

- level: each channel's residual RMS against its noise level, the one the log states or,
  when it states none, the level read off the samples alone (rover_jax/signals.py), never
  the residual RMS itself (a misfit would then be called noise);
- structure: the lag-1 autocorrelation of each channel's residuals (white noise: about 0);
- agreement: segments whose residuals stand out, held-out segments that the parameters
  fitted on the rest do not explain, and the parameters that the two halves of the training
  data ask for, each on its own (identify/uncertainty.py `halves_agreement`);
- the optimiser: stopped at its tolerance, inside the parameter bounds.

Each failed check is one sentence saying what and where. `adequate` is false when the
residuals are well above the noise (where the fit cannot tell model error from noise it was
not told about, it says so), when segments or the held-out part disagree, or when the
optimiser stopped where it cannot stand. Correlated residuals alone are a warning: they
widen the intervals (identify/uncertainty.py) but are common with real sensors.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Residual RMS over the noise level above which a channel is not explained: with a stated
# level the ratio of a right model is 1 within a few percent on any log of a few hundred
# samples; against the level read off the samples (an estimate with its own spread and a
# bias upwards where the signal curves on the sample scale) the margin is wider.
LEVEL_STATED = 1.25
LEVEL_ESTIMATED = 1.5
# Beyond this ratio the optimum is not one to stand behind: `converged` is false too.
FAR_ABOVE_NOISE = 3.0
# Lag-1 autocorrelation of residuals above which a channel is called structured in time.
STRUCTURED_LAG1 = 0.5
# A segment whose data RMS [noise std] exceeds this is called out; if more than
# BAD_SEGMENT_FRACTION of them do, the fit is not adequate.
BAD_SEGMENT_RMS = 3.0
BAD_SEGMENT_FRACTION = 0.05
# Held-out RMS over training RMS above which the parameters do not carry over.
HOLDOUT_RATIO = 1.5
# The two halves' estimates disagree when their chi-square exceeds this quantile of its
# distribution for a right model: one false alarm in a thousand right fits.
HALVES_LEVEL = 0.999
_HALVES_Z = 3.090  # the standard normal quantile of HALVES_LEVEL


def chi2_quantile(dof: int, z: float = _HALVES_Z) -> float:
    """The chi-square quantile with `dof` degrees of freedom at the normal quantile z
    (Wilson and Hilferty's cube-root approximation; at the 0.999 level 3% above the exact
    value at one degree of freedom, 1% at six)."""
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + z * np.sqrt(a)) ** 3


def residual_tests(channels, rms: dict, noise_level: dict, noise_known: bool,
                   lag1: dict) -> tuple[dict, list[str], list[str]]:
    """The level and whiteness tests of the residuals: each channel's RMS over its noise
    level, the channels above the level limit, and those whose lag-1 autocorrelation says
    structured in time."""
    limit = LEVEL_STATED if noise_known else LEVEL_ESTIMATED
    ratio = {c: float(rms[c] / noise_level[c]) for c in channels
             if c in rms and noise_level.get(c, 0) > 0}
    above = [c for c in ratio if ratio[c] > limit]
    structured = [c for c in channels if c in lag1 and lag1[c] > STRUCTURED_LAG1]
    return ratio, above, structured


@dataclasses.dataclass
class Verdict:
    adequate: bool
    converged: bool
    warnings: list[str]
    level_ratio: dict  # channel -> residual RMS / noise level
    lag1: dict  # channel -> lag-1 autocorrelation of the residuals
    halves: tuple = (0.0, 0)  # the two halves' chi-square and its degrees of freedom


def judge(*, channels, rms: dict, noise_level: dict, noise_known: bool, lag1: dict,
          tau: dict, segment_rms: np.ndarray, segment_times: np.ndarray,
          training: np.ndarray, validation_rms: dict, optimiser_converged: bool,
          optimiser_message: str, at_bound: list[str],
          halves: tuple[float, int] | None = None) -> Verdict:
    """segment_rms: (S,) data RMS [noise std] per segment; segment_times (S, 2) [s];
    training: (S,) bool; at_bound: names of fitted parameters that ended on a bound;
    halves: the two halves' chi-square and its degrees of freedom."""
    warnings: list[str] = []
    adequate = True
    far = False
    source = "the stated noise level" if noise_known else "the noise level of the samples"
    ratio, above, structured = residual_tests(channels, rms, noise_level, noise_known, lag1)
    for c in above:
        adequate = False
        far |= ratio[c] > FAR_ABOVE_NOISE
        hint = "" if noise_known else (" (or its noise is correlated over many samples; "
                                       "state noise_std in the log's metadata to tell)")
        warnings.append(f"{c}: residual RMS {rms[c]:.3g} is {ratio[c]:.2f}x {source} "
                        f"{noise_level[c]:.3g}: the model does not explain it{hint}")
    for c in structured:
        warnings.append(f"{c}: residuals are correlated in time (lag-1 autocorrelation "
                        f"{lag1[c]:.2f}): unmodelled dynamics or coloured noise; its "
                        f"intervals are widened for it (x{np.sqrt(tau.get(c, 1.0)):.2g} "
                        "in std)")
    bad = np.nonzero(training & (segment_rms > BAD_SEGMENT_RMS))[0]
    if bad.size:
        worst = bad[np.argsort(-segment_rms[bad])][:3]
        where = ", ".join(f"{segment_times[s, 0]:.2f}-{segment_times[s, 1]:.2f} s "
                          f"({segment_rms[s]:.1f})" for s in worst)
        warnings.append(f"{bad.size} of {int(training.sum())} segments fit far worse than the "
                        f"rest (data RMS in noise std above {BAD_SEGMENT_RMS:g}; worst: {where})")
        if bad.size > BAD_SEGMENT_FRACTION * max(int(training.sum()), 1):
            adequate = False
    for c, v in validation_rms.items():
        if c in rms and rms[c] > 0 and v / rms[c] > HOLDOUT_RATIO:
            adequate = False
            warnings.append(f"{c}: held-out RMS {v:.3g} is {v / rms[c]:.2f}x the training RMS: "
                            "the fitted parameters do not carry over to the held-out part")
    if halves is not None and halves[1] > 0 and halves[0] > chi2_quantile(halves[1]):
        adequate = False
        warnings.append(f"the two halves of the training data, each fitted on its own, ask for "
                        f"different parameters (chi-square {halves[0]:.3g} on {halves[1]} "
                        f"degrees of freedom, above {chi2_quantile(halves[1]):.3g}): the model "
                        "explains them with other values, and the intervals do not cover that")
    converged = bool(optimiser_converged)
    if not optimiser_converged:
        warnings.append(f"the optimiser did not meet its tolerance ({optimiser_message})")
    if at_bound:
        converged = False
        warnings.append(f"{', '.join(at_bound)} ended on the bound of the search (a factor "
                        "from the start value): the data push it beyond a physical range")
    if far:
        converged = False
    if not converged:
        adequate = False
    return Verdict(adequate=adequate, converged=converged, warnings=warnings,
                   level_ratio=ratio, lag1=dict(lag1),
                   halves=(0.0, 0) if halves is None else (float(halves[0]), int(halves[1])))
