"""What both rovers' two-layer controllers share: the gains pytree and the result of a
closed-loop rollout (each rover's `controller.py` builds its own law on them; tune reads
them for either rover)."""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Gains:
    """Impedance M_des, K_d, K_p (3, 3) [task units] of the rover's three task coordinates
    and force-loop gains K_F (one per driven wheel: 2 planar, 4 four-wheel) [m]. All leaves
    are differentiable; keep them positive (definite)."""

    M_des: jax.Array
    K_d: jax.Array
    K_p: jax.Array
    K_F: jax.Array


class ClosedLoopResult(NamedTuple):
    """final_state (the rover's state); stats (its controller's statistics); records: dict
    of (K // record_every, ...) arrays at the end of every record_every-th period, or None
    (each rover's controller lists its channels)."""

    final_state: Any
    stats: Any
    records: dict | None
