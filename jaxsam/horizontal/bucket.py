"""Shape bucketing: pad a problem to a few sizes, so that problems of similar size share one
compiled solve (and one entry of the persistent compilation cache).

:func:`pad_problem` rounds every variable count and every factor group's size up to the next
bucket, a geometric sequence of ratio ``2^(1/4)`` (at most 19% padding):

- the padded variables are **fixed** and coupled to nothing (only their diagonal: step 0,
  cost 0, and 0 in ``logdet``), at the value of the type's first variable;
- the padded factors repeat the group's first factor (its variables, measurement and
  square-root information) with **weight 0**: the whitened residual and Jacobian are exactly
  zero, so the cost, the step and the normal matrix's pattern are those of the original
  problem (and ``dof`` counts only active factors).

The optimum, the iterates and the reported chi2 are the original problem's (to rounding: the
padded zeros are summed). :func:`unpad_values` takes the original variables back. The
linear solver is then built for the padded problem; with
:class:`~jaxsam.horizontal.cholmod.CholmodCholesky`, whose pattern is an input of the
compiled code, ``CholmodCholesky(padded, bucket=True)`` also rounds the number of stored
entries up, so every array of the compiled solve has a bucketed shape. ``jaxsam solve`` does
this when it picks CHOLMOD.
"""

from __future__ import annotations

import math

import numpy as np

from .factors import FactorGroup
from .problem import Problem, Values

__all__ = ["bucket_size", "pad_problem", "unpad_values", "RATIO"]

#: Ratio of consecutive bucket sizes.
RATIO = 2.0 ** 0.25


def bucket_size(k: int, minimum: int = 8) -> int:
    """The smallest bucket ``>= k``: ``ceil(minimum * RATIO^j)`` (``0`` stays ``0``)."""
    k = int(k)
    if k < 0:
        raise ValueError(f"bucket_size: negative size {k}")
    if k == 0:
        return 0
    if k <= minimum:
        return minimum
    j = max(0, math.floor(math.log(k / minimum, RATIO)) - 1)   # just below; then step up
    while math.ceil(minimum * RATIO ** j - 1e-9) < k:
        j += 1
    return math.ceil(minimum * RATIO ** j - 1e-9)


def _pad_rows(x, k):
    """``x`` ``(n, ...)`` padded to ``k`` rows by repeating its first row (NumPy: no eager
    JAX ops, which would each compile for every new shape)."""
    x = np.asarray(x)
    if x.shape[0] == k:
        return x
    return np.concatenate([x, np.broadcast_to(x[:1], (k - x.shape[0],) + x.shape[1:])], 0)


def pad_problem(problem: Problem, values: Values):
    """``(padded_problem, padded_values)``: every count and group size rounded up to
    :func:`bucket_size` (see the module). Index arrays must be concrete (outside ``jit``).
    The padded problem has no ``gauge_note`` (a static text that names the sizes would give
    every problem its own compile)."""
    lay = problem.layout
    counts = tuple(bucket_size(c) for c in lay.counts)
    layout = type(lay)(lay.types, counts)
    fixed = tuple(np.concatenate([np.asarray(f, bool), np.ones((c - np.shape(f)[0],), bool)])
                  for f, c in zip(problem.fixed, counts))
    groups = []
    for g in problem.groups:
        if g.size == 0:
            groups.append(g)
            continue
        k = bucket_size(g.size)
        w = np.asarray(g.weight)
        w = np.concatenate([w, np.zeros((k - g.size,), w.dtype)])
        groups.append(FactorGroup(g.kind, tuple(_pad_rows(i, k) for i in g.indices), _pad_rows(g.measurement, k),
                                  _pad_rows(g.sqrt_info, k), w, g.robust))
    padded = Problem(groups, layout=layout, fixed=fixed)   # no gauge_note: a static text naming sizes
    vals = {}
    for t, c in zip(lay.types, counts):
        v = np.asarray(values[t])
        vals[t.name] = _pad_rows(v, c) if v.shape[0] else np.zeros((c,) + v.shape[1:], v.dtype)
    names = [t.name for t in lay.types]
    extra = {n: vals[n] for n in names[2:]}
    return padded, Values(vals[names[0]], vals[names[1]], extra)


def unpad_values(problem: Problem, values: Values) -> Values:
    """The variables of the original ``problem`` from the values of its padded problem."""
    lay = problem.layout
    out = {t.name: values[t][:c] for t, c in zip(lay.types, lay.counts)}
    names = [t.name for t in lay.types]
    return Values(out[names[0]], out[names[1]], {n: out[n] for n in names[2:]})
