"""Execute every notebook in ``notebooks/`` top to bottom with small settings (JAXSAM_NB_SMALL=1).

The tuning notebook is marked slow (``-m slow``); the others run in the default set.

A notebook that raises fails the test with the failing cell's traceback. The notebooks are
stored executed at these settings, outputs kept so that they read without running, and
without run-dependent metadata (``python tools/execute_notebooks.py`` re-executes them);
this test runs them again from scratch, so stored outputs cannot hide a broken notebook.
"""

import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat", reason="nbformat not installed (pip install jaxsam[test])")
nbclient = pytest.importorskip("nbclient", reason="nbclient not installed (pip install jaxsam[test])")
pytest.importorskip("ipykernel", reason="ipykernel not installed (pip install jaxsam[test])")

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_notebooks_exist():
    names = [p.name for p in NOTEBOOKS]
    assert any("csam" in n for n in names), names


# the tuning notebook takes minutes even with small settings (a BFGS fit through the
# solver): slow; the others run in the default set (~20 s each on 2 cores)
SLOW = {"04_noise_tuning"}


@pytest.mark.parametrize("path", [pytest.param(p, marks=pytest.mark.slow) if p.stem in SLOW else p
                                  for p in NOTEBOOKS], ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch, tmp_path):
    monkeypatch.setenv("JAXSAM_NB_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    # stored executed, in order, with no error and no volatile metadata
    assert [c.get("execution_count") for c in code] == list(range(1, len(code) + 1)), \
        f"{path.name}: not stored executed top to bottom (python tools/execute_notebooks.py)"
    assert not [o for c in code for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not [c for c in nb.cells if "execution" in c.get("metadata", {})], f"{path.name}: timestamps"
    for cell in code:
        cell.outputs, cell.execution_count = [], None  # run from scratch
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
