"""Execute notebooks/05_identify_design_tune_certify.ipynb at its small size
(ROVER_JAX_NB_SMALL=1: 4 s drives, the design assessed but not optimised, tiny tuning and
Monte Carlo batches) and check what each step of the loop computed."""

import json
import os

import nbformat
import pytest

nbclient = pytest.importorskip("nbclient")

NOTEBOOK = os.path.join(os.path.dirname(__file__), "..", "notebooks",
                        "05_identify_design_tune_certify.ipynb")
TOLERANCE = {"K_F": 0.03, "K_R": 0.03, "C_F": 0.08, "C_R": 0.08, "C_x": 0.03, "mu": 0.03}


def test_notebook_05_runs_the_loop(tmp_path, monkeypatch):
    monkeypatch.setenv("ROVER_JAX_NB_SMALL", "1")  # the kernel inherits the environment
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell("print('RESULT', json.dumps(summary))"))
    nbclient.NotebookClient(nb, timeout=900, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    out = "".join(o.get("text", "") for o in nb.cells[-1].outputs)
    r = json.loads(out.split("RESULT", 1)[1])
    # Both fits recover the rover from the preset (24-45% away) and call themselves adequate.
    assert r["adequate"] == [True, True]
    for n, tol in TOLERANCE.items():
        assert abs(r["fit1_error"][n]) < tol and abs(r["fit2_error"][n]) < tol, n
        # Two logs determine every parameter at least as well as the first alone.
        assert r["fit2_std"][n] <= 1.02 * r["fit1_std"][n], n
        assert r["predicted"][n]["designed"] > 0 and r["predicted"][n]["excite"] > 0
    assert sum(r["fit2_covers"].values()) >= 5, r["fit2_covers"]
    # Tuned over the posterior: better than the paper's gains on held-out draws, and the
    # Monte Carlo over fresh draws and terrains agrees.
    assert r["tune_p95"]["tuned"] < r["tune_p95"]["paper"]
    assert r["mc_n"] == {"paper": 32, "tuned": 32} and r["mc_failures"]["tuned"] == 0
    assert r["mc_p95"]["tuned"] < r["mc_p95"]["paper"]
    assert (tmp_path / "nb05_out" / "plan.csv").exists()
