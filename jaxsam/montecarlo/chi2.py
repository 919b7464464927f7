"""Chi-square quantiles and the two-sided ANEES bounds, in JAX (no SciPy at runtime).

For ``N`` independent runs of a consistent estimator of a ``d``-dimensional state, the
sum of the ``N`` NEES values is chi-square with ``N d`` degrees of freedom, so the average
(ANEES) lies in ``[q(alpha/2), q(1-alpha/2)] / N`` with probability ``1 - alpha``, ``q`` the
chi-square quantiles of ``N d`` dof (Bar-Shalom, Li, Kirubarajan 2001, sec. 5.4.2;
Bailey et al. 2006).

:func:`chi2_quantile` starts from the Wilson-Hilferty cube-root approximation (or, in the lower tail, the small-x
series ``(x/2)^(d/2) / Gamma(d/2 + 1)``) and polishes
it by Newton steps on the regularised lower incomplete gamma function
(``jax.scipy.special.gammainc``), carried out on ``log x`` so it stays positive.
:func:`chi2_ppf` is the same quantile as Python floats, cached, for gates set outside jit
(association, outlier masking): the one chi-square quantile of the package.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["chi2_quantile", "chi2_ppf", "anees_bounds"]


def _normal_quantile(p):
    return jnp.sqrt(2.0) * jax.scipy.special.erfinv(2.0 * p - 1.0)


def chi2_quantile(p, dof, newton_steps: int = 16):
    """Quantile ``x`` with ``P(chi2_dof <= x) = p``; ``p`` in (0, 1), ``dof > 0`` (broadcast).

    Accurate to ~1e-12 relative for dof >= 1 and 1e-6 <= p <= 1 - 1e-6.
    """
    p = jnp.asarray(p, dtype=jnp.float64)
    k = jnp.asarray(dof, dtype=jnp.float64)
    p, k = jnp.broadcast_arrays(p, k)
    z = _normal_quantile(p)
    h = 2.0 / (9.0 * k)
    a = 0.5 * k
    x_wh = k * jnp.maximum(1.0 - h + z * jnp.sqrt(h), 1e-3) ** 3
    # small-x series cdf ~ (x/2)^a / Gamma(a+1): the better start in the lower tail
    x_series = 2.0 * jnp.exp((jnp.log(p) + jax.scipy.special.gammaln(a + 1.0)) / a)
    x0 = jnp.where(p < 0.5, jnp.maximum(x_series, x_wh), x_wh)

    def step(y, _):
        x = jnp.exp(y)
        cdf = jax.scipy.special.gammainc(a, 0.5 * x)
        # log pdf of chi2_k at x; d cdf / d log x = x pdf(x)
        log_xpdf = a * jnp.log(0.5 * x) - 0.5 * x - jax.scipy.special.gammaln(a)
        dy = (cdf - p) / jnp.exp(log_xpdf)
        dy = jnp.clip(dy, -1.0, 1.0)
        return y - dy, None

    y, _ = jax.lax.scan(step, jnp.log(x0), None, length=newton_steps)
    return jnp.exp(y)


@functools.lru_cache(maxsize=4096)
def _ppf(prob: float, dof: float) -> float:
    if not (0.0 < prob < 1.0 and dof > 0):
        raise ValueError(f"chi-square quantile needs 0 < prob < 1 and dof > 0, got {prob}, {dof}")
    with jax.ensure_compile_time_eval():   # a constant even when called while tracing
        return float(chi2_quantile(prob, dof))


def chi2_ppf(prob, dof):
    """:func:`chi2_quantile` outside jit (``scipy.stats.chi2.ppf``'s arguments): a float for
    scalar ``prob`` and ``dof``, a NumPy array when they broadcast to one; scalar values are
    cached. Evaluated at once, also inside a jitted function (a constant there).

    Raises:
        ValueError: ``prob`` not in (0, 1) or ``dof <= 0``.
    """
    p, d = np.broadcast_arrays(np.asarray(prob, float), np.asarray(dof, float))
    if p.ndim == 0:
        return _ppf(float(p), float(d))
    return np.vectorize(_ppf)(p, d)


def anees_bounds(num_runs: int, dof: int, level: float = 0.95):
    """Two-sided ``level`` bounds ``(lower, upper)`` of the ANEES of ``num_runs`` runs of
    ``dof``-dimensional NEES values (floats)."""
    if num_runs < 1 or dof < 1:
        raise ValueError(f"anees_bounds: need num_runs >= 1 and dof >= 1, got {num_runs}, {dof}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"anees_bounds: level must be in (0, 1), got {level}")
    a = 0.5 * (1.0 - level)
    q = chi2_quantile(jnp.array([a, 1.0 - a]), num_runs * dof)
    q = np.asarray(q) / num_runs
    return float(q[0]), float(q[1])
