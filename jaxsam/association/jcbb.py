"""Landmark association: nearest neighbour with gating and JCBB (Neira & Tardos 2001).

Observations ``x_i`` (``(n, d)``: detections turned into map coordinates, or another
sub-map's landmarks after alignment) are paired with map landmarks ``y_j`` (``(m, d)``);
``x`` and ``y`` are jointly Gaussian with covariance ``P`` over the stacked vector
``[x_1..x_n, y_1..y_m]`` (``((n+m)d, (n+m)d)``). The innovation of a pairing is
``nu_ij = x_i - y_j``; its covariance follows from ``P`` (cross terms included), so the
joint compatibility of a hypothesis (a partial injective map ``i -> a_i``) is the chi-square
test of the stacked innovation against its joint covariance.

The individual compatibility matrix is computed in JAX (vmapped over all pairs). The
search over hypotheses (nearest neighbour's greedy choice, JCBB's branch and bound) is
data-dependent combinatorics with no static shape, so it runs in NumPy on the host.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from ..montecarlo.chi2 import chi2_ppf

__all__ = ["individual_compatibility", "joint_nis", "nearest_neighbour", "jcbb", "Association"]


from typing import NamedTuple


class Association(NamedTuple):
    """``pairing`` ``(n,)`` int: the landmark of each observation, -1 for none; ``nis``: the
    joint normalised innovation squared of the paired set; ``num_paired``."""

    pairing: np.ndarray
    nis: float
    num_paired: int


def _check(x, y, P):
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or y.ndim != 2 or (x.size and y.size and x.shape[1] != y.shape[1]):
        raise ValueError(f"association: expected x (n, d) and y (m, d), got {x.shape} and {y.shape}")
    d = x.shape[1] if x.ndim == 2 else y.shape[1]
    N = (x.shape[0] + y.shape[0]) * d
    P = np.asarray(P, dtype=np.float64)
    if P.shape != (N, N):
        raise ValueError(f"association: expected P of shape ({N}, {N}), got {P.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(np.isfinite(P))):
        raise ValueError("association: non-finite value in x, y or P")
    return x, y, P, d


@jax.jit
def _ic(x, y, P):
    n, d = x.shape
    m = y.shape[0]
    Pb = P.reshape(n + m, d, n + m, d).transpose(0, 2, 1, 3)  # (n+m, n+m, d, d) blocks

    def one(i, j):
        nu = x[i] - y[j]
        S = Pb[i, i] + Pb[n + j, n + j] - Pb[i, n + j] - Pb[n + j, i]
        return nu @ jnp.linalg.solve(S, nu)

    return jax.vmap(lambda i: jax.vmap(lambda j: one(i, j))(jnp.arange(m)))(jnp.arange(n))


def individual_compatibility(x, y, P):
    """Squared Mahalanobis distances ``(n, m)`` of every pairing ``x_i - y_j`` (JAX)."""
    x, y, P, d = _check(x, y, P)
    n, m = x.shape[0], y.shape[0]
    if n == 0 or m == 0:
        return np.zeros((n, m))
    # pad to a few static sizes (one compile serves many calls); padding is independent unit noise
    n2, m2 = max(4, 1 << (n - 1).bit_length()), 16 * -(-m // 16)
    xp = np.zeros((n2, d))
    xp[:n] = x
    yp = np.zeros((m2, d))
    yp[:m] = y
    idx = np.concatenate([np.arange(n * d), n2 * d + np.arange(m * d)])
    Pp = np.eye((n2 + m2) * d)
    Pp[np.ix_(idx, idx)] = P
    return np.asarray(_ic(jnp.asarray(xp), jnp.asarray(yp), jnp.asarray(Pp)))[:n, :m]


def _joint(x, y, P, d, pairs):
    """Joint NIS of ``pairs`` [(i, j), ...] (NumPy)."""
    if not pairs:
        return 0.0
    n = x.shape[0]
    nu = np.concatenate([x[i] - y[j] for i, j in pairs])
    k = len(pairs)
    # innovation = A [x; y]: rows pick +x_i and -y_j
    A = np.zeros((k * d, P.shape[0]))
    for r, (i, j) in enumerate(pairs):
        A[r * d:(r + 1) * d, i * d:(i + 1) * d] = np.eye(d)
        A[r * d:(r + 1) * d, (n + j) * d:(n + j + 1) * d] = -np.eye(d)
    S = A @ P @ A.T
    return float(nu @ np.linalg.solve(S, nu))


def joint_nis(x, y, P, pairing) -> float:
    """Joint normalised innovation squared of a hypothesis ``pairing`` ``(n,)`` (-1: none)."""
    x, y, P, d = _check(x, y, P)
    return _joint(x, y, P, d, [(i, int(j)) for i, j in enumerate(pairing) if j >= 0])


def nearest_neighbour(x, y, P, prob: float = 0.99) -> Association:
    """Greedy nearest neighbour with gating: pairs sorted by Mahalanobis distance, each
    observation and landmark used once, only individually compatible pairs (``chi2_d(prob)``)."""
    x, y, P, d = _check(x, y, P)
    n, m = x.shape[0], y.shape[0]
    pairing = -np.ones(n, int)
    if n and m:
        D = individual_compatibility(x, y, P)
        gate = chi2_ppf(prob, d)
        used = np.zeros(m, bool)
        for flat in np.argsort(D, axis=None, kind="stable"):
            i, j = divmod(int(flat), m)
            if D[i, j] > gate:
                break
            if pairing[i] < 0 and not used[j]:
                pairing[i], used[j] = j, True
    pairs = [(i, int(j)) for i, j in enumerate(pairing) if j >= 0]
    return Association(pairing, _joint(x, y, P, d, pairs), len(pairs))


def jcbb(x, y, P, prob: float = 0.99, max_nodes: int = 200_000) -> Association:
    """Joint compatibility branch and bound (Neira & Tardos 2001), exact.

    Visits observations in order; each is paired with an individually compatible, unused
    landmark such that the hypothesis stays jointly compatible (joint NIS within
    ``chi2_{d k}(prob)`` for ``k`` pairings), or left unpaired (the null branch, explored only
    while it can still beat the best). The best hypothesis has the most pairings, ties
    broken by the lower joint NIS.

    Raises:
        RuntimeError: the search visited more than ``max_nodes`` nodes (say so, never a
            silent partial answer).
    """
    x, y, P, d = _check(x, y, P)
    n, m = x.shape[0], y.shape[0]
    if n == 0 or m == 0:
        return Association(-np.ones(n, int), 0.0, 0)
    D = individual_compatibility(x, y, P)
    gate1 = chi2_ppf(prob, d)
    cands = [np.nonzero(D[i] <= gate1)[0][np.argsort(D[i][D[i] <= gate1])].tolist() for i in range(n)]
    gates = [0.0] + [chi2_ppf(prob, d * k) for k in range(1, n + 1)]
    best = {"pairs": [], "nis": 0.0}
    nodes = [0]

    def better(pairs, nis):
        return len(pairs) > len(best["pairs"]) or (len(pairs) == len(best["pairs"]) and nis < best["nis"])

    def rec(i, pairs, used, nis):
        nodes[0] += 1
        if nodes[0] > max_nodes:
            raise RuntimeError(f"jcbb: more than {max_nodes} nodes visited; gate tighter or split the problem")
        if i == n:
            if better(pairs, nis):
                best["pairs"], best["nis"] = list(pairs), nis
            return
        if len(pairs) + (n - i) < len(best["pairs"]):
            return
        for j in cands[i]:
            if j in used:
                continue
            new = pairs + [(i, j)]
            jn = _joint(x, y, P, d, new)
            if jn <= gates[len(new)]:
                rec(i + 1, new, used | {j}, jn)
        if len(pairs) + (n - i - 1) >= len(best["pairs"]):
            rec(i + 1, pairs, used, nis)

    rec(0, [], frozenset(), 0.0)
    pairing = -np.ones(n, int)
    for i, j in best["pairs"]:
        pairing[i] = j
    return Association(pairing, best["nis"], len(best["pairs"]))
