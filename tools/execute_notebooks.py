"""Execute the notebooks in place at small settings and strip volatile metadata.

``python tools/execute_notebooks.py [NOTEBOOK ...]`` (default: every ``notebooks/*.ipynb``).
Runs each top to bottom with ``JAXSAM_NB_SMALL=1`` in a temporary folder, keeps the outputs
(so they show on a repository host without running), and removes what changes from run to
run: cell execution timestamps, the kernel's Python version, widget state, XLA's
slow-compile alarms on stderr.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import nbclient
import nbformat

ROOT = Path(__file__).resolve().parents[1]
VOLATILE_CELL = ("execution", "collapsed", "scrolled")


def strip(nb) -> None:
    """Drop run-dependent metadata in place (outputs and execution counts stay)."""
    for cell in nb.cells:
        for k in VOLATILE_CELL:
            cell.metadata.pop(k, None)
        if cell.cell_type == "code":  # XLA's "slow compile" alarms: timestamps, thread ids
            cell.outputs = [o for o in cell.outputs if not (
                o.get("output_type") == "stream" and o.get("name") == "stderr"
                and "slow_operation_alarm" in o.get("text", ""))]
    nb.metadata.pop("widgets", None)
    li = nb.metadata.get("language_info")
    if li is not None:
        nb.metadata["language_info"] = {"name": li.get("name", "python")}
    nb.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}


def execute(path: Path) -> None:
    nb = nbformat.read(path, as_version=4)
    os.environ["JAXSAM_NB_SMALL"] = "1"
    os.environ.pop("MPLBACKEND", None)  # the kernel's inline backend stores the figures
    with tempfile.TemporaryDirectory() as d:
        nbclient.NotebookClient(nb, timeout=1800, kernel_name="python3",
                                resources={"metadata": {"path": d}}).execute()
    strip(nb)
    nbformat.write(nb, path)


if __name__ == "__main__":
    paths = [Path(p) for p in sys.argv[1:]] or sorted((ROOT / "notebooks").glob("*.ipynb"))
    for p in paths:
        print(f"executing {p.name}", file=sys.stderr, flush=True)
        execute(p)
