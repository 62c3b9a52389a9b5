"""Parameter sets: a rover's parameters as a typed pytree, with names, bounds, units and
presets, and the one error type for a bad parameter.

Each rover package declares its pytree class (every quantity a fit could change is an array
leaf, named by its docs/model.md symbol) and one `ParameterSet` describing it; the jobs reach
a rover's parameters only through that object (`RoverModel.parameters`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Mapping

import jax.numpy as jnp
import numpy as np

from .errors import InputError


class ParameterError(InputError):
    """A bad parameter value or name; the message is one line."""


@dataclasses.dataclass(frozen=True, eq=False)
class ParameterSet:
    """The parameters of one rover model.

    cls: the pytree class (a frozen dataclass of scalar array leaves); positive /
    non_negative: the names that must be > 0 / >= 0 (the rest are free); units: the SI unit
    of each name ("" for a ratio); presets: named value sets; derived: preset values that
    follow from others unless set themselves (name -> function of the value dict); kind:
    how messages name the rover ("four-wheel " etc.).
    """

    cls: type
    positive: tuple[str, ...]
    non_negative: tuple[str, ...]
    units: Mapping[str, str]
    presets: Mapping[str, Mapping[str, float]]
    derived: Mapping[str, Callable] = dataclasses.field(default_factory=dict)
    kind: str = ""

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self.cls))

    def validate(self, values: Mapping[str, float]) -> None:
        """Raise ParameterError (one line) for a missing, non-finite, zero or negative value."""
        check_values(values, self.names, self.positive, self.non_negative, self.kind)

    def preset(self, name: str = "paper", overrides: Mapping[str, float] | None = None,
               dtype=None):
        """A validated parameter set from a named preset and `overrides` by symbol; derived
        values follow the others unless they are overridden themselves."""
        if name not in self.presets:
            raise ParameterError(f"unknown {self.kind}preset '{name}' "
                                 f"(known: {', '.join(self.presets)})")
        values = dict(self.presets[name])
        overrides = dict(overrides or {})
        for key in overrides:
            if key not in self.names:
                raise ParameterError(f"unknown {self.kind}parameter '{key}' "
                                     f"(known: {', '.join(self.names)})")
        values.update({k: float(v) for k, v in overrides.items()})
        for key, rule in self.derived.items():
            if key not in overrides:
                values[key] = rule(values)
        self.validate(values)
        return self.from_dict(values, dtype=dtype)

    def from_dict(self, values: Mapping[str, float], dtype=None):
        """The pytree from plain values (not validated)."""
        dtype = dtype or jnp.result_type(float)
        return self.cls(**{k: jnp.asarray(values[k], dtype=dtype) for k in self.names})

    def to_dict(self, params) -> dict[str, float]:
        """Plain floats (for JSON metadata); batched params are not accepted."""
        return {k: float(np.asarray(getattr(params, k))) for k in self.names}

    def parse_assignments(self, items) -> dict[str, float]:
        """`NAME=VALUE` strings (the `--set` option) into a dict, checking the names."""
        return parse_assignments_of(items, self.names, self.kind)


def check_values(values: Mapping[str, float], names, positive, non_negative,
                 kind: str = "") -> None:
    """Raise ParameterError (one line) for a missing, non-finite, zero or negative value of
    `names` (positive: must be > 0; non_negative: >= 0). kind: "four-wheel " etc. in messages."""
    for key in names:
        if key not in values:
            raise ParameterError(f"{kind}parameter {key} is missing")
        v = float(values[key])
        if not math.isfinite(v):
            raise ParameterError(f"parameter {key} = {v} is not finite")
        if key in positive and v <= 0.0:
            raise ParameterError(f"parameter {key} = {v} must be positive")
        if key in non_negative and v < 0.0:
            raise ParameterError(f"parameter {key} = {v} must not be negative")


def parse_assignments_of(items, names, kind: str = "") -> dict[str, float]:
    """`NAME=VALUE` strings (the `--set` option) into a dict, checking names against
    `names`; kind ("four-wheel " etc.) names the rover in the unknown-name message."""
    out: dict[str, float] = {}
    for item in items or ():
        for part in str(item).split(","):
            part = part.strip()
            if not part:
                continue
            if "=" not in part:
                raise ParameterError(f"--set expects NAME=VALUE, got '{part}'")
            key, val = (s.strip() for s in part.split("=", 1))
            if key not in names:
                raise ParameterError(f"unknown {kind}parameter '{key}' "
                                     f"(known: {', '.join(names)})")
            try:
                out[key] = float(val)
            except ValueError:
                raise ParameterError(f"parameter {key}: '{val}' is not a number") from None
    return out
