"""File formats and real data sets (run outside ``jit``).

- :mod:`jaxsam.io.g2o`: 2D g2o graphs (``VERTEX_SE2``, ``VERTEX_XY``, ``EDGE_SE2``,
  ``EDGE_SE2_XY``, ``EDGE_PRIOR_SE2``, ``FIX``) read into a problem and written back.
- :mod:`jaxsam.io.mrclam`: the UTIAS MR.CLAM multi-robot data sets.
"""

from .g2o import G2oError, G2oGraph, format_g2o, g2o_chi2, parse_g2o, read_g2o, write_g2o
from .mrclam import MrclamDataset, MrclamRobot, load_mrclam, read_table
