"""Identification from what a field rover records (`simulate --sensors`): wheel encoders, a
gyro with a bias and a latency, an accelerometer, struts at 50 Hz, the arm encoder and x at
10 Hz, with dropouts; no z, pitch, speeds, tyre forces. Parameters away from the preset."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _fit_checks import covariance_agrees, joint_distance
from scipy.stats import chi2

from rover_jax.cli import main
from rover_jax.logs import read_log, write_log
from rover_jax.sensors import FIELD

TRUTH = dict(K_F=34000.0, K_R=24000.0, C_F=3300.0, C_R=2400.0, C_x=19000.0, mu=0.72)
OFFSET, DELAY = 0.01, 0.02  # the gyro's bias [rad/s] and latency [s]
TERRAIN = "iso8608:C,23"
FIT = tuple(TRUTH) + ("offset:pitch_rate", "delay:pitch_rate")
# The tolerances a field log is held to: stiffnesses and C_x 5%, mu 3%, dampings 10%.
TOLERANCE = dict(K_F=0.05, K_R=0.05, C_x=0.05, mu=0.03, C_F=0.10, C_R=0.10)


def _simulate(tmp, name, sensors, duration=6):
    spec = tmp / f"{name}.sensors.json"
    spec.write_text(json.dumps(sensors))
    path = tmp / f"{name}.csv"
    sets = ",".join(f"{k}={v}" for k, v in TRUTH.items())
    assert main(["simulate", "--excite", "--duration", str(duration), "--terrain", TERRAIN,
                 "--set", sets,
                 "--seed", "4", "--sensors", str(spec), "--out", str(path), "--quiet"]) == 0
    return path


def _with_dropouts(path):
    """The IMU and the front encoder silent for 0.25 s twice (a bus dropout), and no
    metadata: a field log states neither its noise levels nor its terrain. Returns the path
    and the metadata the simulator wrote (the truth)."""
    lg = read_log(str(path))
    cols = dict(lg.columns)
    gap = ((lg.t > 1.6) & (lg.t < 1.85)) | ((lg.t > 4.1) & (lg.t < 4.35))
    for c in ("pitch_rate", "acc_x", "acc_z", "omega_f"):
        cols[c] = np.where(gap, np.nan, cols[c])
    write_log(path, cols, None)
    return path, lg.meta


@pytest.fixture(scope="module")
def field_log(tmp_path_factory):
    sensors = {**FIELD, "pitch_rate": {**FIELD["pitch_rate"], "offset": OFFSET, "delay": DELAY}}
    return _with_dropouts(_simulate(tmp_path_factory.mktemp("field"), "field", sensors))[0]


def _fit(path, tmp):
    out = tmp / (path.stem + ".json")
    assert main(["identify", str(path), "--terrain", TERRAIN, "--fit", ",".join(FIT),
                 "--json", str(out), "--no-plots", "--quiet"]) == 0
    return json.loads(out.read_text())


def test_a_field_log_is_read_with_its_rates_and_dropouts(field_log):
    lg = read_log(str(field_log))
    assert lg.meta == {}
    taken = {c: int(np.isfinite(lg.columns[c]).sum()) for c in FIELD}
    n = len(lg.t)
    assert taken["x"] == pytest.approx(n / 10, abs=1)
    assert taken["susp_f"] == pytest.approx(n / 2, abs=1)
    assert taken["omega_r"] == n
    assert n - 60 < taken["pitch_rate"] < n - 40  # two 0.25 s dropouts at 100 Hz
    assert not any(c in lg.columns for c in ("z", "pitch", "vx", "fx_f"))


def test_a_field_log_is_identified_with_the_gyro_bias_and_latency(field_log, tmp_path):
    out = _fit(field_log, tmp_path)
    par = out["parameters"]
    for n, tol in TOLERANCE.items():
        assert abs(par[n]["value"] / TRUTH[n] - 1) < tol, (n, par[n])
    assert abs(par["offset:pitch_rate"]["value"] - OFFSET) < 0.003
    truth = {**TRUTH, "offset:pitch_rate": OFFSET, "delay:pitch_rate": DELAY}
    assert all(par[n]["identifiable"] for n in truth)
    # The truth inside the fit's joint 95% region: eight calibrated 95% intervals all cover
    # a single log's truth in only 66% of logs (this one's C_F lies at 1.97 std).
    assert joint_distance(out, truth) < chi2.ppf(0.95, len(truth)), par
    assert not out["noise_known"]  # weighed by the noise read off the samples
    assert out["adequate"] and out["converged"], out["warnings"]
    # The bias and a physical parameter are estimated together: their correlation is there.
    names = out["correlation"]["names"]
    assert "offset:pitch_rate" in names and np.isfinite(out["correlation"]["matrix"]).all()
    covariance_agrees(out)


@pytest.mark.slow
def test_a_log_at_three_rates_with_gaps_fits_as_well_as_every_sample(field_log, tmp_path):
    """The same run, noise and sensors with every channel at 100 Hz and no dropout: the
    three-rate log's estimates agree with it within their intervals, and neither misses."""
    every = {c: {k: v for k, v in s.items() if k != "rate"} for c, s in FIELD.items()}
    every["pitch_rate"] = {**every["pitch_rate"], "offset": OFFSET, "delay": DELAY}
    every_path = _simulate(tmp_path, "every", every)
    lg = read_log(str(every_path))
    write_log(every_path, dict(lg.columns), None)  # no metadata, as the three-rate log
    full = _fit(every_path, tmp_path)
    sparse = _fit(field_log, tmp_path)
    truth = {**TRUTH, "offset:pitch_rate": OFFSET, "delay:pitch_rate": DELAY}
    for n, v in truth.items():
        a, b = sparse["parameters"][n], full["parameters"][n]
        assert a["ci95"][0] <= v <= a["ci95"][1] and b["ci95"][0] <= v <= b["ci95"][1], n
        assert abs(a["value"] - b["value"]) < 1.96 * np.hypot(a["std"], b["std"]), n
    assert sparse["adequate"] and full["adequate"]


@pytest.fixture(scope="module")
def current_log(tmp_path_factory):
    """A short field log whose wheel motors record currents (k_t = 0.6 N m/A), no torques."""
    return _simulate(tmp_path_factory.mktemp("currents"), "currents", {**FIELD, "k_t": 0.6},
                     duration=3)


def test_a_log_of_motor_currents_needs_k_t_and_says_so(current_log, tmp_path, capsys):
    lg = read_log(str(current_log))
    assert "current_f" in lg.columns and "torque_f" not in lg.columns
    assert lg.meta["truth"]["k_t"] == 0.6
    out = tmp_path / "x.json"
    assert main(["identify", str(current_log), "--json", str(out), "--no-plots"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--init k_t=" in err[0] and "--set k_t=" in err[0], err
    assert not out.exists()


@pytest.mark.slow
def test_the_motor_constant_is_fitted_from_currents(current_log, tmp_path):
    out = tmp_path / "kt.json"
    held = ",".join(f"{k}={TRUTH[k]}" for k in ("K_R", "C_F", "C_R"))
    assert main(["identify", str(current_log), "--fit", "K_F,C_x,mu,k_t", "--init", "k_t=0.45",
                 "--set", held, "--json", str(out), "--no-plots", "--quiet"]) == 0
    par = json.loads(out.read_text())["parameters"]
    assert abs(par["k_t"]["value"] / 0.6 - 1) < 0.03, par["k_t"]
    assert par["k_t"]["ci95"][0] <= 0.6 <= par["k_t"]["ci95"][1], par["k_t"]
    assert abs(par["K_F"]["value"] / TRUTH["K_F"] - 1) < 0.05, par["K_F"]
