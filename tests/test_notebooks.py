"""Execute every notebook in ``notebooks/`` top to bottom with small settings (JAXSAM_NB_SMALL=1).

The tuning notebook is marked slow (``-m slow``); the others run in the default set.

A notebook that raises fails the test with the failing cell's traceback; the notebooks are
never stored with outputs, so this is what keeps them from rotting.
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
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert not cell.get("outputs"), f"{path.name}: stored with outputs; clear them"
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
