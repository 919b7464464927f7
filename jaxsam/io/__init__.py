"""File formats and real data sets (run outside ``jit``).

- :mod:`jaxsam.io.g2o`: 2D g2o graphs (``VERTEX_SE2``, ``VERTEX_XY``, ``EDGE_SE2``,
  ``EDGE_SE2_XY``, ``EDGE_PRIOR_SE2``, ``FIX``) read into a problem and written back.
- :mod:`jaxsam.io.mrclam`: the UTIAS MR.CLAM multi-robot data sets (the loader lives in
  :mod:`jaxsam.datasets.mrclam`).
- :mod:`jaxsam.io.atomic`: the one atomic file write of every output.
- :mod:`jaxsam.io.report`: the ``metrics.json`` envelope of every command, atomic JSON and
  PNG writes, output folders.
- :mod:`jaxsam.io.errors`: the error types of the input layer.
"""

from .atomic import OutputError, atomic_write, check_writable
from .errors import InputError, MrclamError
from .g2o import G2oError, G2oGraph, format_g2o, g2o_chi2, parse_g2o, read_g2o, write_g2o

_MRCLAM = ("MrclamDataset", "MrclamRobot", "load_mrclam", "read_table")


def __getattr__(name):  # the MR.CLAM loader lives in jaxsam.datasets (imported on first use)
    if name in _MRCLAM:
        from . import mrclam

        return getattr(mrclam, name)
    raise AttributeError(f"module 'jaxsam.io' has no attribute {name!r}")


__all__ = ["OutputError", "atomic_write", "check_writable", "InputError", "MrclamError",
           "G2oError", "G2oGraph", "format_g2o", "g2o_chi2", "parse_g2o", "read_g2o", "write_g2o",
           "MrclamDataset", "MrclamRobot", "load_mrclam", "read_table"]
