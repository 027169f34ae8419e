"""The notebooks are committed with their outputs, and notebooks/execute.py makes them."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


@pytest.mark.parametrize("path", sorted(NOTEBOOKS.glob("*.ipynb")), ids=lambda p: p.name)
def test_notebooks_are_committed_with_their_outputs(path):
    cells = [c for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"]
    assert all(c["execution_count"] for c in cells), "run python notebooks/execute.py"  # every cell ran
    assert any("image/png" in o.get("data", {}) for c in cells for o in c["outputs"])


def test_execute_runs_a_notebook_in_place_and_saves_its_outputs(tmp_path):
    pytest.importorskip("nbclient")
    nbformat = pytest.importorskip("nbformat")
    good, bad = tmp_path / "good.ipynb", tmp_path / "bad.ipynb"
    cell = nbformat.v4.new_code_cell
    nbformat.write(nbformat.v4.new_notebook(cells=[cell("from pathlib import Path\nprint(Path.cwd().name)")]), good)
    nbformat.write(nbformat.v4.new_notebook(cells=[cell("1 / 0")]), bad)
    before = bad.read_text()
    proc = subprocess.run(
        [sys.executable, str(NOTEBOOKS / "execute.py"), str(good), str(bad)], capture_output=True, text=True
    )
    assert proc.returncode == 1 and "ZeroDivisionError" in proc.stderr and "failed: bad.ipynb" in proc.stderr
    out = nbformat.read(good, as_version=4).cells[0]
    assert out.outputs[0]["text"] == f"{tmp_path.name}\n"  # run in the notebook's folder
    assert "execution" not in out.metadata  # no timestamps to churn the diff
    assert bad.read_text() == before  # a failed notebook is not written
