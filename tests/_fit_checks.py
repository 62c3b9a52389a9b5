"""Checks shared by the identification tests."""

import numpy as np
import pytest


def covariance_agrees(out: dict) -> None:
    """The covariance that `--from-fit` draws from gives the report's standard errors (relative
    ones for a physical parameter, absolute for an offset or a delay) and correlations."""
    cov, par = out["covariance"], out["parameters"]
    names = cov["names"]
    assert names == out["correlation"]["names"] == list(par)
    C = np.array(cov["matrix"], float)
    d = np.sqrt(np.diag(C))
    for i, n in enumerate(names):
        log = cov["space"][i] == "log"
        assert log == (not n.startswith(("offset:", "delay:"))), n
        assert cov["mean"][i] == pytest.approx(np.log(par[n]["value"]) if log
                                               else par[n]["value"], rel=1e-12), n
        expect = par[n]["std"] / (par[n]["value"] if log else 1.0)
        assert d[i] == pytest.approx(expect, rel=1e-9), n
    np.testing.assert_allclose(C / np.outer(d, d), out["correlation"]["matrix"], atol=2e-6)


def joint_distance(out: dict, truth: dict) -> float:
    """Squared Mahalanobis distance of `truth` from the fit `out` (its JSON) in the fit's own
    covariance and space (log for a physical parameter, linear for an offset or a delay):
    chi-square with one degree of freedom per parameter where the intervals are right."""
    cov = out["covariance"]
    C = np.array(cov["matrix"], float)
    t = np.array([truth[n] if s == "linear" else np.log(truth[n])
                  for n, s in zip(cov["names"], cov["space"])])
    d = t - np.array(cov["mean"], float)
    return float(d @ np.linalg.solve(C, d))
