"""``chi2.ppf`` for the association gates, from :func:`jaxsam.montecarlo.chi2.chi2_quantile`
(JAX; no SciPy at runtime). Scalar quantiles are cached as floats."""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["chi2"]


@functools.lru_cache(maxsize=4096)
def _ppf(prob: float, dof: float) -> float:
    from ..montecarlo.chi2 import chi2_quantile

    if not (0.0 < prob < 1.0 and dof > 0):
        raise ValueError(f"chi-square quantile needs 0 < prob < 1 and dof > 0, got {prob}, {dof}")
    return float(chi2_quantile(prob, dof))


class chi2:  # noqa: N801 - the scipy.stats spelling the call sites use
    """``chi2.ppf(prob, dof)``: the quantile (float for scalars, an array otherwise)."""

    @staticmethod
    def ppf(prob, dof):
        p, d = np.broadcast_arrays(np.asarray(prob, float), np.asarray(dof, float))
        if p.ndim == 0:
            return _ppf(float(p), float(d))
        return np.vectorize(_ppf)(p, d)
