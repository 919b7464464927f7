"""Data association for C-SAM: rendezvous validation, landmark association, robust kernels."""

from .robust import Cauchy, GemanMcClure, Huber, RobustKernel

__all__ = ["RobustKernel", "Huber", "Cauchy", "GemanMcClure"]
