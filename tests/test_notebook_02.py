"""Execute notebooks/02_identification_from_logs.ipynb at its small size (ROVER_JAX_NB_SMALL=1:
a simulated 4 s log, a 2 s window fitted with few iterations) and check what it computed."""

import json
import os

import nbformat
import pytest

nbclient = pytest.importorskip("nbclient")

NOTEBOOK = os.path.join(os.path.dirname(__file__), "..", "notebooks",
                        "02_identification_from_logs.ipynb")


def test_notebook_02_identifies_and_flags(tmp_path, monkeypatch):
    monkeypatch.setenv("ROVER_JAX_NB_SMALL", "1")  # the kernel inherits the environment
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell(
        "import json\nprint('RESULT', json.dumps(summary))"))
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    out = "".join(o.get("text", "") for o in nb.cells[-1].outputs)
    r = json.loads(out.split("RESULT", 1)[1])
    names = ("K_F", "K_R", "C_F", "C_R", "C_x", "mu")
    for n in names:
        assert 0.25 <= abs(r["start_error"][n]) <= 0.5, n  # a poor first guess
        assert abs(r["fit_error"][n]) < abs(r["start_error"][n]) / 10, (n, r["fit_error"][n])
        assert abs(r["joint_error"][n]) < abs(r["start_error"][n]) / 10, (n, r["joint_error"][n])
    for n in ("K_F", "K_R", "mu"):
        assert abs(r["fit_error"][n]) < 0.02, (n, r["fit_error"][n])
    assert r["ci_finite"]
    assert sum(r["truth_in_ci"].values()) >= 5, r["truth_in_ci"]
    # Held-out residuals near the noise level, on the well-behaved channels at least.
    for c in ("pitch", "susp_f", "susp_r", "fz_f", "fz_r"):
        assert r["validation_rms"][c] < 5 * r["noise_std"][c], (c, r["validation_rms"][c])
    # C_y does not enter the planar model: flagged, no interval; K_F still determined.
    assert r["cy_flagged"] and r["cy_std"] is None
    assert r["cy_identifiable"]["K_F"]
    for p in r["figures"]:
        assert (tmp_path / p).exists(), p
    assert (tmp_path / "nb02_out" / "log_channels.png").exists()
    # The shipped field log (sensors at their own rates, a gyro bias and latency): the
    # stiffnesses and mu near the truth, the bias to 0.003 rad/s, the latency to half a
    # sample, the truth inside every interval.
    err, truth = r["field_error"], r["field_truth"]
    for n, tol in (("K_F", 0.05), ("K_R", 0.05), ("mu", 0.03)):
        assert abs(err[n] / truth[n]) < tol, (n, err[n])
    assert abs(err["offset:pitch_rate"]) < 0.003 and abs(err["delay:pitch_rate"]) < 0.005, err
    assert all(r["field_covered"].values()), r["field_covered"]
