"""Rover parameters as a pytree, the paper preset (docs/model.md section 2) and validation.

Every quantity an identification could fit is an array leaf, named by its docs/model.md symbol.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping

import jax

from ..parameters import ParameterError as ParameterError
from ..parameters import ParameterSet


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Planar rover parameters (SI). Field names are the docs/model.md symbols."""

    m0: jax.Array  # chassis mass [kg]
    J0: jax.Array  # chassis pitch inertia about its CoM [kg m^2]
    L0: jax.Array  # distance between strut attach points [m]
    m_arm: jax.Array  # arm mass [kg]
    L: jax.Array  # arm length [m]
    J_arm: jax.Array  # arm inertia about its CoM [kg m^2]
    psi0: jax.Array  # reference arm joint angle [rad]
    K_F: jax.Array  # front strut stiffness [N/m]
    K_R: jax.Array  # rear strut stiffness [N/m]
    C_F: jax.Array  # front strut damping [N s/m]
    C_R: jax.Array  # rear strut damping [N s/m]
    l_nF: jax.Array  # front natural strut length [m]
    l_nR: jax.Array  # rear natural strut length [m]
    R_F: jax.Array  # front wheel radius [m]
    R_R: jax.Array  # rear wheel radius [m]
    m_w: jax.Array  # mass of each wheel [kg]
    J_wF: jax.Array  # front wheel spin inertia [kg m^2]
    J_wR: jax.Array  # rear wheel spin inertia [kg m^2]
    mu: jax.Array  # tyre-ground friction coefficient
    C_x: jax.Array  # longitudinal tyre stiffness [N]
    C_y: jax.Array  # cornering stiffness [N/rad]
    g: jax.Array  # gravity [m/s^2]
    v_eps: jax.Array  # slip regularisation speed [m/s]

    def replace(self, **changes) -> "Params":
        return dataclasses.replace(self, **changes)


# Quantities that must be strictly positive / non-negative; the rest are free (psi0).
_POSITIVE = ("m0", "J0", "L0", "L", "K_F", "K_R", "l_nF", "l_nR", "R_F", "R_R", "J_wF", "J_wR",
             "mu", "C_x", "C_y", "g", "v_eps")
_NON_NEGATIVE = ("m_arm", "J_arm", "C_F", "C_R", "m_w")

# Parameters whose preset value derives from others, unless the user sets them explicitly.
_DERIVED = {
    "J_arm": lambda p: p["m_arm"] * p["L"] ** 2 / 12.0,
    "J_wF": lambda p: p["m_w"] * p["R_F"] ** 2 / 2.0,
    "J_wR": lambda p: p["m_w"] * p["R_R"] ** 2 / 2.0,
}

_PAPER = dict(
    m0=600.0, J0=20.0, L0=2.0, m_arm=20.0, L=1.0, psi0=math.radians(45.0),
    K_F=28700.0, K_R=28700.0, C_F=2870.0, C_R=2870.0, l_nF=0.8, l_nR=0.6,
    R_F=0.1, R_R=0.3, m_w=10.0, mu=0.9, C_x=1.5e4, C_y=1.0e4, g=3.71, v_eps=0.05,
)

PRESETS = {"paper": _PAPER}

PARAMETERS = ParameterSet(
    cls=Params, positive=_POSITIVE, non_negative=_NON_NEGATIVE,
    units={"m0": "kg", "J0": "kg m^2", "L0": "m", "m_arm": "kg", "L": "m", "J_arm": "kg m^2",
           "psi0": "rad", "K_F": "N/m", "K_R": "N/m", "C_F": "N s/m", "C_R": "N s/m",
           "l_nF": "m", "l_nR": "m", "R_F": "m", "R_R": "m", "m_w": "kg", "J_wF": "kg m^2",
           "J_wR": "kg m^2", "mu": "", "C_x": "N", "C_y": "N/rad", "g": "m/s^2",
           "v_eps": "m/s"},
    presets=PRESETS, derived=_DERIVED)
PARAM_NAMES: tuple[str, ...] = PARAMETERS.names


def preset(name: str = "paper", overrides: Mapping[str, float] | None = None,
           dtype=None) -> Params:
    """Build a validated parameter set from a named preset and `overrides` by symbol.

    Derived inertias (J_arm = m_arm L^2/12, J_w = m_w R^2/2) follow the other values unless
    they are overridden themselves.
    """
    return PARAMETERS.preset(name, overrides, dtype)


def paper_params(dtype=None, **overrides) -> Params:
    """The paper preset (Table 1 plus the additions of docs/model.md 2)."""
    return preset("paper", overrides, dtype=dtype)


def validate(values: Mapping[str, float]) -> None:
    """Raise ParameterError (one line) for a non-finite, negative or zero physical value."""
    PARAMETERS.validate(values)


def from_dict(values: Mapping[str, float], dtype=None) -> Params:
    return PARAMETERS.from_dict(values, dtype)


def to_dict(params: Params) -> dict[str, float]:
    """Plain floats (for JSON metadata); batched params are not accepted."""
    return PARAMETERS.to_dict(params)


def parse_assignments(items) -> dict[str, float]:
    """Parse `NAME=VALUE` strings (the `--set` option) into a dict, checking names."""
    return PARAMETERS.parse_assignments(items)
