"""Four-wheel rover parameters (docs/model.md section 9), a preset and validation.

The paper (section 5) simulates the general-motion rover "with the specifications of Table 1,
without the arm" but gives none of the four-wheel quantities, so the preset `paper` derives
them from the planar preset (rover_jax/planar/params.py) and says where each comes from:

- m = m0 + 4 m_w = 600 + 40 = 640 kg: chassis and the four wheels (their translational mass
  rides with the body in the horizontal plane; the arm is left off as in the paper).
- L_F = L_B = L0 / 2 = 1 m: the planar strut attach points, CoM midway.
- W_L = W_R = 0.6 m: not in the paper; a 1.2 m track (0.6 of the wheelbase).
- I_z = m0 (L0^2 + (W_L + W_R)^2) / 12 + m_w sum_i (L_i^2 + W_i^2) = 272 + 54.4 = 326.4 kg m^2:
  a uniform 2 m x 1.2 m chassis plate plus point wheels. The paper's J0 = 20 kg m^2 is the
  pitch inertia and is far below any uniform 2 m body's (200), so it is not reused for yaw.
- h_cg = 0.86 m: the planar preset's static CoM height z_s (0.8599 m; used by load transfer).
- R_F, R_R, J_wF = m_w R_F^2 / 2, J_wR = m_w R_R^2 / 2, mu, C_x, C_y, g, v_eps: as planar,
  per wheel (front pair, rear pair).
- tau_lt = 0.05 s: lag of the load transfer behind the body acceleration (section "Normal
  loads" of model.py); a body-roll/pitch time scale, not in the paper.

Every quantity a fit may change is an array leaf named by its docs/model.md symbol, so
`--set C_y=8000` and `identify --fit C_y` use the same names as the planar rover.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import jax

from ..parameters import ParameterError as ParameterError
from ..parameters import ParameterSet


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FourWheelParams:
    """Four-wheel rover parameters (SI). Wheel order everywhere: fl, fr, rl, rr."""

    m: jax.Array  # total mass, body and wheels [kg]
    I_z: jax.Array  # yaw inertia about the CoM, wheels included [kg m^2]
    L_F: jax.Array  # CoM to front axle [m]
    L_B: jax.Array  # CoM to rear axle [m]
    W_L: jax.Array  # CoM to left wheels [m]
    W_R: jax.Array  # CoM to right wheels [m]
    h_cg: jax.Array  # CoM height above ground (load transfer) [m]
    R_F: jax.Array  # front wheel radius [m]
    R_R: jax.Array  # rear wheel radius [m]
    J_wF: jax.Array  # front wheel spin inertia [kg m^2]
    J_wR: jax.Array  # rear wheel spin inertia [kg m^2]
    mu: jax.Array  # tyre-ground friction coefficient
    C_x: jax.Array  # longitudinal tyre stiffness, per wheel [N]
    C_y: jax.Array  # cornering stiffness, per wheel [N/rad]
    g: jax.Array  # gravity [m/s^2]
    v_eps: jax.Array  # slip regularisation speed [m/s]
    tau_lt: jax.Array  # load-transfer lag [s]

    def replace(self, **changes) -> "FourWheelParams":
        return dataclasses.replace(self, **changes)


PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(FourWheelParams))
_NON_NEGATIVE = ("h_cg",)
_POSITIVE = tuple(n for n in PARAM_NAMES if n not in _NON_NEGATIVE)

_M0, _MW, _L0, _W = 600.0, 10.0, 2.0, 0.6
_PAPER = dict(
    m=_M0 + 4 * _MW,
    I_z=_M0 * (_L0**2 + (2 * _W) ** 2) / 12.0 + 4 * _MW * ((_L0 / 2) ** 2 + _W**2),
    L_F=_L0 / 2, L_B=_L0 / 2, W_L=_W, W_R=_W, h_cg=0.86,
    R_F=0.1, R_R=0.3, J_wF=_MW * 0.1**2 / 2, J_wR=_MW * 0.3**2 / 2,
    mu=0.9, C_x=1.5e4, C_y=1.0e4, g=3.71, v_eps=0.05, tau_lt=0.05,
)

PRESETS = {"paper": _PAPER}


PARAMETERS = ParameterSet(
    cls=FourWheelParams, positive=_POSITIVE, non_negative=_NON_NEGATIVE,
    units={"m": "kg", "I_z": "kg m^2", "L_F": "m", "L_B": "m", "W_L": "m", "W_R": "m",
           "h_cg": "m", "R_F": "m", "R_R": "m", "J_wF": "kg m^2", "J_wR": "kg m^2", "mu": "",
           "C_x": "N", "C_y": "N/rad", "g": "m/s^2", "v_eps": "m/s", "tau_lt": "s"},
    presets=PRESETS, kind="four-wheel ")


def validate(values: Mapping[str, float]) -> None:
    """Raise ParameterError (one line) for a missing, non-finite, zero or negative value."""
    PARAMETERS.validate(values)


def preset(name: str = "paper", overrides: Mapping[str, float] | None = None,
           dtype=None) -> FourWheelParams:
    """A validated four-wheel parameter set from a named preset and overrides by symbol."""
    return PARAMETERS.preset(name, overrides, dtype)


def paper_four_wheel_params(dtype=None, **overrides) -> FourWheelParams:
    """The `paper` four-wheel preset (derived from Table 1; see the module docstring)."""
    return preset("paper", overrides, dtype=dtype)


def from_dict(values: Mapping[str, float], dtype=None) -> FourWheelParams:
    return PARAMETERS.from_dict(values, dtype)


def to_dict(params: FourWheelParams) -> dict[str, float]:
    """Plain floats (for JSON metadata); batched params are not accepted."""
    return PARAMETERS.to_dict(params)


def parse_assignments(items) -> dict[str, float]:
    """`NAME=VALUE` strings (the `--set` option) into a dict, checking four-wheel names."""
    return PARAMETERS.parse_assignments(items)
