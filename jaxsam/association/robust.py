"""Robust kernels (M-estimators) applied inside the whitening of a factor group.

A kernel maps the squared whitened norm ``s = ||W e||^2`` of one factor to its cost
``rho(s)``; the quadratic (Gaussian) cost is ``rho(s) = s``. Conventions follow GTSAM's
``noiseModel.mEstimator``: with ``x = sqrt(s)``, ``rho(s) = 2 * loss_gtsam(x)`` and
``weight(s) = rho'(s) = weight_gtsam(x)``. ``threshold`` ``k`` is in units of the whitened
residual norm (standard deviations) and is static.

A :class:`~jaxsam.horizontal.factors.FactorGroup` with ``robust=kernel`` uses it twice:

- ``whitened``: ``sqrt(rho(s) / s) * W e``, so ``sum ||r||^2 = sum rho(s)`` and the
  problem's ``cost`` (and any least-squares solver on ``residuals``) is the robust cost;
- ``linearize``: iteratively reweighted (GTSAM's robust noise model): ``r`` and ``J`` scaled
  by ``sqrt(rho'(s))``, so the normal equations carry the exact robust gradient
  ``J^T rho'(s) W e`` and the Gauss-Newton curvature ``rho'(s) J^T J``.

All functions are smooth in ``s`` where the kernel is (Huber is C^1 at ``s = k^2``),
NaN-free at ``s = 0``, jit/vmap/grad-able.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

__all__ = ["RobustKernel", "Huber", "Cauchy", "GemanMcClure"]


def _check_threshold(name, k):
    k = float(k)
    if not (k > 0 and k < float("inf")):
        raise ValueError(f"{name}: threshold must be finite and > 0, got {k}")
    return k


class RobustKernel(eqx.Module):
    """Abstract kernel: ``rho(s)``, ``weight(s) = rho'(s)``, ``scale(s) = sqrt(rho(s)/s)``."""

    threshold: float = eqx.field(static=True)

    def __check_init__(self):
        _check_threshold(type(self).__name__, self.threshold)

    def rho(self, s):
        raise NotImplementedError

    def weight(self, s):
        raise NotImplementedError

    def scale(self, s):
        """``sqrt(rho(s) / s)``, with its limit ``sqrt(rho'(0)) = 1`` at ``s = 0``."""
        small = s < 1e-12
        ss = jnp.where(small, 1.0, s)
        return jnp.where(small, 1.0, jnp.sqrt(self.rho(ss) / ss))


class Huber(RobustKernel):
    """Huber: quadratic for ``||r|| <= k``, linear beyond: ``rho = s`` or ``2k sqrt(s) - k^2``."""

    def rho(self, s):
        k = self.threshold
        inside = s <= k * k
        x = jnp.sqrt(jnp.where(inside, k * k, s))
        return jnp.where(inside, s, 2.0 * k * x - k * k)

    def weight(self, s):
        k = self.threshold
        inside = s <= k * k
        x = jnp.sqrt(jnp.where(inside, k * k, s))
        return jnp.where(inside, 1.0, k / x)


class Cauchy(RobustKernel):
    """Cauchy (Lorentzian): ``rho = k^2 log(1 + s / k^2)``, ``rho' = 1 / (1 + s / k^2)``."""

    def rho(self, s):
        k2 = self.threshold ** 2
        return k2 * jnp.log1p(s / k2)

    def weight(self, s):
        k2 = self.threshold ** 2
        return 1.0 / (1.0 + s / k2)


class GemanMcClure(RobustKernel):
    """Geman-McClure: ``rho = k^2 s / (k^2 + s)`` (bounded), ``rho' = k^4 / (k^2 + s)^2``."""

    def rho(self, s):
        k2 = self.threshold ** 2
        return k2 * s / (k2 + s)

    def weight(self, s):
        k2 = self.threshold ** 2
        return (k2 / (k2 + s)) ** 2
