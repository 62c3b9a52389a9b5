"""Execute notebooks/01_paper_reproduction.ipynb at a small size and check what it computed."""

import os

import nbformat
import pytest

nbclient = pytest.importorskip("nbclient")

NOTEBOOK = os.path.join(os.path.dirname(__file__), "..", "notebooks", "01_paper_reproduction.ipynb")


def test_notebook_01_executes_and_reports_pitch_failure(tmp_path):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    # Short run: 3 s covers the z_ee settling (initial error) and the start of the pitch demand.
    nb.cells[1].source = "DURATION = 3.0\nDT = 1e-3"
    nb.cells.append(nbformat.v4.new_code_cell(
        "import json\nprint('RESULT', json.dumps({'pitch': pitch_error_final, 'z_settle': z_settle,"
        " 'cond_min': cond_min}))"))
    client = nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    out = "".join(o.get("text", "") for o in nb.cells[-1].outputs)
    import json
    result = json.loads(out.split("RESULT", 1)[1])
    assert result["z_settle"] is not None and result["z_settle"] < 1.0
    assert result["cond_min"] > 100
    assert abs(result["pitch"]) > 0.02  # 0.03 rad demanded at 3 s, not realised
