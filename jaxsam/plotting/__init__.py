"""Figures (matplotlib, Agg backend); outside jit and outside the numeric core's import.

- :mod:`jaxsam.plotting.maps`: trajectories, landmarks and covariance ellipses (Fig. 5, 7, 8);
- :mod:`jaxsam.plotting.traversability`: class maps and height layers (Fig. 10, 14, 18);
- :mod:`jaxsam.plotting.csam` (``jaxsam demo``), :mod:`~jaxsam.plotting.consistency`,
  :mod:`~jaxsam.plotting.association`, :mod:`~jaxsam.plotting.tuning`,
  :mod:`~jaxsam.plotting.vertical` (Fig. 16, 17), :mod:`~jaxsam.plotting.mrclam`: the
  figures of the other commands.
"""

from .maps import covariance_ellipse, plot_map
from .traversability import (CLASS_COLORS, data_xlim, plot_class_maps, plot_height_map,
                             subgrid_polygons)

__all__ = ["CLASS_COLORS", "covariance_ellipse", "data_xlim", "plot_class_maps", "plot_height_map",
           "plot_map", "subgrid_polygons"]
