"""Figures (matplotlib, Agg backend); outside jit and outside the numeric core's import."""

from .maps import covariance_ellipse, plot_map

__all__ = ["covariance_ellipse", "plot_map"]
