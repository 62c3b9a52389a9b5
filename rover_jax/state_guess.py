"""What both rovers' first guesses of segment start states share: the smoothing windows
and the helpers that read a state off the measured columns of a log (each rover's
`identification.py` builds its candidates from them; docs/design/identification.md).
"""

from __future__ import annotations

import numpy as np

from .signals import filled, local_quadratic

# Segment starts slower than this [m/s] are guessed at rest (see the planar guess).
REST_SPEED = 0.05
# Half-widths [s] of the local quadratic fits of the guesses: positions' values, their
# slopes (the speed guess; noise on it falls as the window's length to the -1.5), spin rates
# (a wheel breaking loose changes its spin within a few tens of milliseconds).
VALUE_WINDOW = 0.06
SLOPE_WINDOW = 0.15
SPIN_WINDOW = 0.03


def integrated_position(log, pos: str, rate: str) -> np.ndarray | None:
    """A position channel rebuilt from its (usually much less noisy) rate, offset to match the
    measured positions in the least-squares sense; None unless both are logged."""
    cols, t = log.columns, log.t
    if pos not in cols or rate not in cols:
        return None
    v = filled(t, cols[rate])
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    return integral + np.nanmean(cols[pos] - integral)


def smoothed(log, name, at, half_width):
    """Local-quadratic value and slope of a measured column at sample indices `at`."""
    return local_quadratic(log.t, log.columns[name], at, half_width)
