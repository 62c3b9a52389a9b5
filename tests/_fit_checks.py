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
