"""jaxsam: collaborative smoothing and mapping for teams of ground vehicles, in JAX.

Importing jaxsam turns on JAX's 64-bit mode (``jax_enable_x64``): the Gauss-Newton
normal equations of long trajectories lose too many digits in float32. Arrays made
before the import keep their dtype; make them after.

Layout (the folder names are the parts of the paper's system):

- ``jaxsam.geometry``: SE(2) helpers (angle wrapping, composition, g2o's ``t2v``/``v2t``).
- ``jaxsam.horizontal``: the C-SAM smoother: motion, observation and rendezvous models,
  factor groups, problem assembly, the Gauss-Newton / Levenberg-Marquardt solver and
  marginal covariances.
- ``jaxsam.vertical``: the pitch / suspension / ground EKF (a ``lax.scan``).
- ``jaxsam.grids``: traversability sub-grids, split-and-merge lines, merged maps.
- ``jaxsam.simulation``: seeded worlds, vehicles and sensors.
- ``jaxsam.montecarlo``: batched runs, NEES/ANEES, EKF SLAM baselines.
- ``jaxsam.tuning``: noise parameters fitted by gradient through the solver.
- ``jaxsam.io``: g2o files and real data sets (outside jit).
- ``jaxsam.plotting``: figures (matplotlib, outside jit).
- ``jaxsam.log``: the ``jaxsam`` logger and :func:`progress` bars (stderr).

``__version__`` below is the one place the version is written (``pyproject.toml`` reads
it; ``jaxsam --version`` prints it).
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"

from .log import progress as progress  # noqa: E402
