"""`identify` on the four-wheel rover: C_y from a cornering log, the CLI, bad input.

Logs come from `rover-jax simulate --rover four-wheel --excite` (torque steps, a burst past
the friction limit, a steering sweep: cornering with side slip), with C_x, C_y and mu
30-40% away from the four-wheel preset, which is where every fit starts. The fits compare
only the motion channels (pose, body rates, wheel spins): a log with the tyre-force channels
would hand C_y over almost directly (fy / side slip), a motion log makes the fit find it in
the lateral dynamics. The planar rover has no lateral dynamics, so its identification flags
C_y as not identifiable (tests/test_identify.py).

All fits share one compiled Jacobian: same log, same channels, same dt.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from rover_jax.cli import main
from rover_jax.four_wheel import WHEELS
from rover_jax.logs import read_log, write_log

from rover_jax.four_wheel import FOUR_WHEEL
from identify.fit import fit_logs

# The four-wheel preset (C_x 1.5e4, C_y 1e4, mu 0.9), the first guess, is 32%, 33% and 38%
# off these.
TRUTH = dict(C_x=22000.0, C_y=15000.0, mu=0.65)
PRESET = dict(C_x=1.5e4, C_y=1.0e4, mu=0.9)
MOTION = ("x", "y", "yaw", "vx", "vy", "yaw_rate") + tuple(f"omega_{w}" for w in WHEELS)
FORCES = tuple(f"{f}_{w}" for f in ("fx", "fy", "fz") for w in WHEELS)
DT = 2e-3  # simulation and fit step (5 per 10 ms sample)
DURATION = 4.0


def _simulate(path, noise, duration=DURATION):
    sets = ",".join(f"{k}={v}" for k, v in TRUTH.items())
    rc = main(["simulate", "--rover", "four-wheel", "--excite", "--duration", str(duration),
               "--rate", "100", "--dt", str(DT), "--set", sets, "--noise", str(noise),
               "--seed", "3", "--out", str(path), "--quiet"])
    assert rc == 0
    return read_log(str(path), rover="four_wheel")


@pytest.fixture(scope="module")
def motion_log(tmp_path_factory):
    """A 4 s cornering log with 1% sensor noise, tyre-force columns left out."""
    d = tmp_path_factory.mktemp("fw_logs")
    full = _simulate(d / "full.csv", 0.01)
    path = d / "motion.csv"
    meta = dict(full.meta)
    meta["noise_std"] = {c: v for c, v in meta["noise_std"].items() if c not in FORCES}
    write_log(str(path), {c: v for c, v in full.columns.items() if c not in FORCES}, meta)
    return read_log(str(path), rover="four_wheel")


def test_preset_is_30_to_50_percent_off():
    assert FOUR_WHEEL.identification.default_fit == ("C_x", "C_y", "mu")
    for k, v in TRUTH.items():
        assert 0.3 <= abs(PRESET[k] / v - 1.0) <= 0.5, k


def test_identification_recovers_C_y_from_a_cornering_log(motion_log):
    """Measured (4 s, 1% noise, motion channels, from the preset): C_y -0.18%, C_x +0.08%,
    mu +0.000%; 95% intervals C_y [14842, 15107], C_x [21743, 22295], mu [0.64988, 0.65013],
    15 iterations."""
    assert motion_log.meta["rover"] == "four_wheel"
    res = fit_logs([motion_log], holdout=0.0, dt=DT, rover="four-wheel")
    assert res.names == ("C_x", "C_y", "mu") and res.problem.seg.channels == MOTION
    rel = {n: res.values[i] / TRUTH[n] - 1.0 for i, n in enumerate(res.names)}
    u = res.uncertainty
    print("\nrelative errors", {k: f"{v:+.3%}" for k, v in rel.items()},
          "\n95% intervals", {n: u.ci95[i].round(5).tolist() for i, n in enumerate(res.names)},
          f"\n{res.iterations} iterations, {res.seconds:.0f} s")
    np.testing.assert_allclose(res.start, [PRESET[n] for n in res.names])
    assert res.converged and res.noise_known
    assert abs(rel["C_y"]) < 0.05, rel
    assert abs(rel["C_x"]) < 0.02 and abs(rel["mu"]) < 0.02, rel
    for i, n in enumerate(res.names):
        assert u.identifiable[i], n
        assert u.ci95[i, 0] <= TRUTH[n] <= u.ci95[i, 1], (n, u.ci95[i], TRUTH[n])
    for c, r in res.rms.items():  # residuals at the noise level the log states
        assert r < 3.0 * res.sigma[c], (c, r, res.sigma[c])


def test_model_reproduces_every_channel_of_a_noise_free_log(tmp_path):
    """At the truth, segments started from the logged states (the ten numbers a segment
    starts from are all logged), the model replays a noise-free log: the pose, rates, spins
    and all twelve tyre-force channels, which depend on the steering angle of the sample's
    own row."""
    log = _simulate(tmp_path / "clean.csv", 0.0, duration=1.0)
    from identify.data import build_segments, terrain_for_log
    from identify.problem import Problem

    params = FOUR_WHEEL.parameters.preset("paper", TRUTH)
    seg = build_segments([log], [terrain_for_log(log)], 0.5, params, rover=FOUR_WHEEL)
    starts = np.arange(seg.t.shape[0]) * (seg.t.shape[1])
    seg.state_guess = np.stack([log.columns[c][starts] for c in FOUR_WHEEL.identification.state_names],
                               axis=1)
    assert set(MOTION + FORCES) == set(seg.channels)
    prob = Problem(seg, params, ("C_y",), np.ones(len(seg.channels)), substeps=5)
    pred, _ = prob.predictions(np.zeros(1), seg.state_guess)
    for k, c in enumerate(seg.channels):
        m = seg.mask[..., k]
        err = np.max(np.abs(pred[..., k] - seg.y[..., k])[m])
        scale = max(np.max(np.abs(seg.y[..., k][m])), 1e-12)
        assert err <= 1e-9 * scale + 1e-12, (c, err, scale)


def test_cli_writes_the_interfaces_json(motion_log, tmp_path, capsys):
    out = tmp_path / "fit.json"
    rc = main(["identify", "--rover", "four-wheel", motion_log.path, "--dt", str(DT),
               "--json", str(out), "--no-plots", "--quiet"])
    assert rc == 0
    table = capsys.readouterr().out
    assert "C_y" in table and "truth" in table
    result = json.loads(out.read_text())
    assert {"parameters", "rms", "converged", "iterations"} <= set(result)
    assert set(result["parameters"]) == {"C_x", "C_y", "mu"}
    for name, entry in result["parameters"].items():
        assert {"value", "std", "ci95"} <= set(entry)
        lo, hi = entry["ci95"]
        assert lo <= TRUTH[name] <= hi, (name, entry)
    assert set(result["rms"]) == set(MOTION)
    assert isinstance(result["converged"], bool) and isinstance(result["iterations"], int)
    assert result["rover"] == "four-wheel"


def test_bad_input_exits_2_with_one_line_naming_file_and_column(tmp_path, capsys):
    t = np.arange(20) * 0.01
    planar = {"t": t, "torque_f": 0 * t, "torque_r": 0 * t, "torque_arm": 0 * t, "vx": 0 * t}
    four = {"t": t, **{f"torque_{w}": 0 * t for w in WHEELS}, "vx": 0 * t}
    cases = {
        # a planar log given as four-wheel: no wheel torques by corner
        "planar.csv": (["--rover", "four-wheel"], planar, "torque_fl"),
        # the metadata names the rover, so no --rover is needed to read it as four-wheel
        "nosteer.csv": ([], four, "steer_fl"),
    }
    for name, (opts, columns, column) in cases.items():
        path = tmp_path / name
        meta = {"rover": "four_wheel"} if name == "nosteer.csv" else None
        write_log(str(path), columns, meta)
        out = tmp_path / f"{name}.json"
        rc = main(["identify", *opts, str(path), "--json", str(out), "--no-plots"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2, name
        assert len(err) == 1 and name in err[0] and column in err[0], (name, err)
        assert not out.exists(), name
    rc = main(["identify", "--rover", "four-wheel", str(tmp_path / "planar.csv"), "--fit",
               "K_F", "--no-plots"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "K_F" in err[0], err
