"""Parameter samples from an identification: the estimate and covariance that `rover-jax
identify --json` writes, drawn in the fit's own space (log(p) for a physical parameter, the
value for an offset or a delay), correlations kept, optionally widened (`inflate`).

Sample i of seed s is mean + inflate * R z with z from np.random.default_rng([s, i,
POSTERIOR_STREAM]) and R R^T the covariance (its symmetric square root, so a covariance that
is only semi-definite is drawn from too): reproducible by (seed, index) like every other
sample, and a physical parameter stays positive. The fit's sensor parameters (offsets,
delays, the motor constant) do not act on the closed loop and are marginalised out (their
rows and columns dropped, which for a Gaussian is exact); a parameter the fit could not
determine has no distribution to draw from and must come from `--vary` instead.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rover_jax import rovers
from rover_jax.errors import UsageError
from rover_jax.files import read_json

from .scenarios import POSTERIOR_STREAM


def _is_sensor_parameter(name: str) -> bool:
    return name.startswith(("offset:", "delay:")) or name == "k_t"


@dataclasses.dataclass(frozen=True)
class Posterior:
    """A Gaussian over some of a rover's parameters, in the fit's space."""

    source: str  # the fit file
    names: tuple[str, ...]
    log: tuple[bool, ...]  # drawn as log(p) (else as p)
    mean: np.ndarray  # (P,) in that space
    covariance: np.ndarray  # (P, P)
    inflate: float = 1.0

    def estimate(self) -> dict[str, float]:
        """The point estimate, in physical units."""
        return {n: float(np.exp(m) if lg else m) for n, lg, m in zip(self.names, self.log,
                                                                     self.mean)}

    def root(self) -> np.ndarray:
        """R with R R^T = inflate^2 covariance (the symmetric square root)."""
        w, v = np.linalg.eigh(0.5 * (self.covariance + self.covariance.T))
        return self.inflate * (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T

    def draw(self, seed: int, indices) -> dict[str, np.ndarray]:
        """{name: (len(indices),)} physical values of the samples `indices` of `seed`."""
        R = self.root()
        x = np.empty((len(indices), len(self.names)))
        for j, i in enumerate(indices):
            z = np.random.default_rng([int(seed), int(i), POSTERIOR_STREAM]).standard_normal(
                len(self.names))
            x[j] = self.mean + R @ z
        return {n: np.exp(x[:, k]) if lg else x[:, k]
                for k, (n, lg) in enumerate(zip(self.names, self.log))}

    def settings(self) -> dict:
        """What the samples depend on, as JSON values (for a run's fingerprint and report)."""
        return {"fit": self.source, "names": list(self.names),
                "space": ["log" if lg else "linear" for lg in self.log],
                "mean": self.mean.tolist(), "covariance": self.covariance.tolist(),
                "inflate": self.inflate}


def load_fit(path: str, rover=None, inflate: float = 1.0,
             varied: tuple[str, ...] = ()) -> Posterior:
    """The posterior of the fit in `path` (an identify --json file) for `rover`, without the
    names in `varied` (they come from --vary). UsageError, one line, for a file that is not
    such a fit, of another rover, naming parameters the rover does not have, or leaving a
    parameter undetermined that --vary does not cover."""
    model = rovers.get(rover)
    if not (np.isfinite(inflate) and inflate > 0):
        raise UsageError(f"--inflate must be a positive number, got {inflate}")
    fit = read_json(path, f"--from-fit {path}")
    cov = fit.get("covariance") if isinstance(fit, dict) else None
    if not isinstance(cov, dict) or not {"names", "space", "mean", "matrix"} <= set(cov):
        raise UsageError(f"--from-fit {path}: not a fit written by `rover-jax identify --json` "
                         "(no 'covariance')")
    if fit.get("rover", "planar") != model.name:
        raise UsageError(f"--from-fit {path}: a fit of the {fit.get('rover')} rover, not of "
                         f"the {model.name} rover")
    names = list(cov["names"])
    unknown = [n for n in names if not _is_sensor_parameter(n)
               and n not in model.parameters.names]
    if unknown:
        raise UsageError(f"--from-fit {path}: the {model.name} rover has no parameter "
                         f"{', '.join(unknown)}")
    overlap = [n for n in varied if n in names]
    keep = [k for k, n in enumerate(names) if not _is_sensor_parameter(n) and n not in varied]
    if not keep:
        raise UsageError(f"--from-fit {path}: no rover parameter left to draw (fitted: "
                         f"{', '.join(names)}; from --vary: {', '.join(overlap) or 'none'})")
    matrix = np.array([[np.nan if c is None else c for c in row] for row in cov["matrix"]],
                      float)[np.ix_(keep, keep)]
    mean = np.asarray(cov["mean"], float)[keep]
    undetermined = [names[k] for j, k in enumerate(keep) if not np.isfinite(matrix[j, j])]
    if undetermined:
        raise UsageError(f"--from-fit {path}: the fit did not determine "
                         f"{', '.join(undetermined)}; give its range with --vary")
    if not (np.all(np.isfinite(matrix)) and np.all(np.isfinite(mean))):
        raise UsageError(f"--from-fit {path}: its covariance is not finite")
    return Posterior(path, tuple(names[k] for k in keep),
                     tuple(cov["space"][k] == "log" for k in keep), mean, matrix,
                     float(inflate))
