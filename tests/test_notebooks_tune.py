"""Execute notebooks 03 (gain tuning) and 04 (Monte Carlo) at their tiny sizes and check what
they computed. A first cell enables x64, as tests/conftest.py does for the other tests, so the
kernels compile the same programs as tests/test_tune.py and tests/test_montecarlo.py (float32
arrays either way) and hit the persistent compilation cache."""

import json
import os

import nbformat
import pytest

nbclient = pytest.importorskip("nbclient")

HERE = os.path.dirname(__file__)


def _execute(name, tmp_path, report):
    nb = nbformat.read(os.path.join(HERE, "..", "notebooks", name), as_version=4)
    nb.cells.insert(0, nbformat.v4.new_code_cell(
        "import jax\njax.config.update('jax_enable_x64', True)"))
    nb.cells.append(nbformat.v4.new_code_cell(f"import json\nprint('RESULT', json.dumps({report}))"))
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    out = "".join(o.get("text", "") for o in nb.cells[-1].outputs)
    return json.loads(out.split("RESULT", 1)[1])


def test_notebook_03_tuning_lowers_validation_objective(tmp_path):
    r = _execute("03_gain_tuning.ipynb", tmp_path,
                 "{'before': val_before, 'after': val_after, 'positive': tuned_positive}")
    assert r["positive"]
    assert r["after"] < r["before"] / 2
    assert (tmp_path / "learning_curve.png").exists()


def test_notebook_04_monte_carlo(tmp_path):
    r = _execute("04_monte_carlo.ipynb", tmp_path,
                 "{'failures': failures, 'p95': objective_p95, 'n': s['n']}")
    assert r["n"] == 24 and r["failures"] == 0
    assert 0 < r["p95"] < 1e3
    assert (tmp_path / "bands.png").exists() and (tmp_path / "mc_out" / "chunk_00001.npz").exists()
