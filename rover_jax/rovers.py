"""One description per rover model, and one registry of them.

Every job (simulate, identify, tune, sweep, montecarlo) takes a `RoverModel` and asks it what
it needs, so none asks which rover it holds. A model names

- its parameters (`parameters`, a `rover_jax.parameters.ParameterSet`: the pytree class,
  names, bounds, units, presets);
- what `rollout` needs: the step of each scheme, the reference its steps need (the planar
  static equilibrium), its measured channels, its initial state, its default actuator law,
  its log's input and output columns, and the first-same-as-last form of a scheme;
- what identification needs (`identification`, an `Identification`) and what tuning, sweeps
  and Monte Carlo need (`tuning`, a `Tuning`).

Each rover package (`rover_jax.planar`, `rover_jax.four_wheel`) builds its model in its
`rover.py` and registers it there; importing `rover_jax` imports both. `get(name)` takes the
command-line names "planar" and "four-wheel"; `for_log_kind` reads a log's metadata "rover"
("planar", "four_wheel", docs/interfaces.md); `for_params` the model of a parameter pytree.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from .parameters import ParameterError, ParameterSet

__all__ = ["Identification", "RoverModel", "Tuning", "for_log_kind", "for_params", "get",
           "names", "register"]


@dataclasses.dataclass(frozen=True, eq=False)
class Identification:
    """What a fit from logs needs beyond the rollout.

    rollout: the model variant the fit rolls out (the same numbers, a program that compiles
    faster under forward-mode Jacobians; None: the model itself). The segment state vector:
    `state_size` numbers a multiple-shooting segment starts from (the states that enter the
    dynamics), `state_from_vector` / `vector_from_state` to and from the model's state,
    `state_names` one per component, `continuity_scale` [SI] the size of a mismatch between
    segments that counts as one standard deviation. `guess_states(log, starts, params,
    terrain)` -> (K, len(starts), state_size) candidate first guesses from the measured
    columns and the terrain. `default_fit`: the parameters fitted when none are named;
    `required_inputs(meta)`: the input columns a log with that metadata must have.
    `unmeasured_positions(log)`: the indices of the segment state's positions on the
    terrain that `log` does not measure; a fit takes the log to start at 0 in them (the
    terrain's frame) and ties them across the whole log (docs/design/identification.md).
    `unseen_states(log)`: the indices of the state components that `log` sees only through
    the rest of the rover (a position and its rate, neither measured nor pinned by other
    channels); a fit holds those that are not positions on the terrain at their guesses
    while the parameters first move, and starts its segments afresh at the fitted ones.
    """

    state_size: int
    state_from_vector: Callable
    vector_from_state: Callable
    state_names: tuple[str, ...]
    continuity_scale: np.ndarray
    guess_states: Callable
    default_fit: tuple[str, ...]
    required_inputs: Callable
    rollout: "RoverModel | None" = None
    unmeasured_positions: Callable = lambda log: ()
    unseen_states: Callable = lambda log: ()


@dataclasses.dataclass(frozen=True, eq=False)
class Tuning:
    """What tune, sweep and Monte Carlo need.

    task: the three controlled task coordinates (`task_units` their SI units, `term_task`
    their names in the objective's error terms e_<name>); `wheels`: the force loops (the
    length of K_F); `headline`: the two error terms Monte Carlo's histograms show;
    `paper_gains(dtype)`: the default gains; `objective_scales` / `objective_weights`: the
    objective's error scales (in the task's units) and weights; `closed_loop(scenario, gains,
    params, terrain)` -> (ClosedLoopResult, T_max): one closed-loop rollout whose stats carry
    sq_error (3,), friction_saturations, torque_saturations, periods and whose records carry
    x, x_d, torque, normal_load (and tau_arm where there is an arm).
    """

    task: tuple[str, str, str]
    task_units: tuple[str, str, str]
    term_task: tuple[str, str, str]
    wheels: tuple[str, ...]
    headline: tuple[str, str]
    paper_gains: Callable
    objective_scales: tuple[float, float, float]
    objective_weights: tuple[float, float, float]
    closed_loop: Callable

    @property
    def terms(self) -> tuple[str, ...]:
        """The objective's terms: the three task errors, effort, saturation, liftoff."""
        return tuple(f"e_{n}" for n in self.term_task) + ("effort", "saturation", "liftoff")


# eq=False: hashed by identity, so a model is a static argument of jitted functions (its
# parts hold arrays and functions) and each model compiles once.
@dataclasses.dataclass(frozen=True, eq=False)
class RoverModel:
    """A rover model as every job sees it (see the module docstring).

    step(scheme) -> step(params, ref, terrain, law, command, state, dt, classic) -> state;
    reference(params) -> ref (a pytree computed once per rollout); measurements(params, ref,
    terrain, law, command, state, classic=False) -> dict of log channels; initial_state(params,
    v0=0.0, dtype=None) -> state; default_law() -> the law used when none is given;
    first_same_as_last(scheme) -> (start, step_from) or None: a scheme whose steps hand their
    last stage's evaluation to the next step; the rollout then carries it, and hands it to a
    policy or record function that takes it (`uses_start`).
    """

    name: str  # command-line name: "planar", "four-wheel"
    log_kind: str  # a log's metadata "rover": "planar", "four_wheel"
    parameters: ParameterSet
    step: Callable
    reference: Callable
    measurements: Callable
    initial_state: Callable
    default_law: Callable
    inputs: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    first_same_as_last: Callable = lambda scheme: None
    # The model moves in the horizontal plane: its terrain must be flat (its friction may vary).
    flat_ground: bool = False
    identification: Identification | None = None
    tuning: Tuning | None = None
    variants: Callable | None = None  # (**options) -> RoverModel

    def with_options(self, **options) -> "RoverModel":
        """The variant of this model with `options` (the four-wheel rover's load_transfer);
        a model without variants takes none."""
        if self.variants is None:
            if options:
                raise ParameterError(f"the {self.name} model takes no options "
                                     f"({', '.join(options)})")
            return self
        return self.variants(**options)

    def nominal(self, overrides: dict | None = None, dtype=None):
        """The paper preset with `overrides` by symbol."""
        return self.parameters.preset("paper", overrides, dtype=dtype)

    def fit_rollout(self) -> "RoverModel":
        """The variant a fit rolls out (`Identification.rollout`), else this model."""
        ident = self.identification
        return self if ident is None or ident.rollout is None else ident.rollout


_REGISTRY: dict[str, RoverModel] = {}


def register(model: RoverModel) -> RoverModel:
    """Add a model to the registry under its name (a rover package does, on import)."""
    _REGISTRY[model.name] = model
    return model


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def get(rover: "str | RoverModel | None") -> RoverModel:
    """The model named `rover` ("planar", "four-wheel"); a model is returned as it is; None:
    planar. Raises ParameterError for an unknown name."""
    if rover is None:
        rover = "planar"
    if isinstance(rover, RoverModel):
        return rover
    if rover not in _REGISTRY:
        raise ParameterError(f"unknown rover '{rover}' (known: {', '.join(_REGISTRY)})")
    return _REGISTRY[rover]


def for_log_kind(kind: str | None) -> RoverModel:
    """The model whose logs carry `kind` as their metadata "rover" (None: planar)."""
    kind = kind or "planar"
    for model in _REGISTRY.values():
        if model.log_kind == kind:
            return model
    known = ", ".join(m.log_kind for m in _REGISTRY.values())
    raise ParameterError(f"unknown rover '{kind}' in the log (known: {known})")


def for_params(params) -> RoverModel:
    """The registered model whose parameter pytree `params` is."""
    for model in _REGISTRY.values():
        if isinstance(params, model.parameters.cls):
            return model
    raise ParameterError(f"no rover model has parameters of type {type(params).__name__}")
