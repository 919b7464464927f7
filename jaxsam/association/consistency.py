"""Pairwise consistency and the exact maximum consistent set (in the spirit of PCM).

PCM (Mangelson, Dominic, Eustice, Vasudevan, ICRA 2018) keeps the largest set of
measurements that are *pairwise* consistent: build the consistency graph (an edge where two
measurements agree on one frame alignment, by a chi-square gate) and take its maximum
clique. Here every measurement hypothesis is a rendezvous that implies an anchor (Q's frame
in P's frame) with covariance; two agree when the Mahalanobis norm of their difference is
within the gate.

The consistency matrix is computed in JAX (vmapped over all pairs). The maximum clique is
NP-hard and its search is data-dependent branching with no static shape, so it runs in
NumPy on the host, exactly, by branch and bound (Carraghan & Pardalos 1990 with a greedy
colouring bound); fine for the tens of hypotheses of a rendezvous set.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from ..montecarlo.chi2 import chi2_ppf

from ..geometry import wrap_angle

__all__ = ["pose_difference_mahalanobis", "consistency_matrix", "maximum_clique",
           "maximum_consistent_set"]


def pose_difference_mahalanobis(a, cov_a, b, cov_b):
    """Squared Mahalanobis norm of ``[b_xy - a_xy, wrap(b_psi - a_psi)]`` w.r.t. ``cov_a + cov_b``.

    ``a``, ``b``: ``(..., 3)`` poses ``[x, y, psi]`` (m, rad) in one frame, independent
    estimates with ``(..., 3, 3)`` covariances.
    """
    d = jnp.concatenate([b[..., :2] - a[..., :2], wrap_angle(b[..., 2:] - a[..., 2:])], -1)
    S = cov_a + cov_b
    return jnp.einsum("...i,...i->...", d, jnp.linalg.solve(S, d[..., None])[..., 0])


@jax.jit
def _consistency(poses, covs, gate):
    d2 = jax.vmap(lambda a, ca: jax.vmap(lambda b, cb: pose_difference_mahalanobis(a, ca, b, cb))(
        poses, covs))(poses, covs)
    n = poses.shape[0]
    return (d2 <= gate) | jnp.eye(n, dtype=bool), d2


def consistency_matrix(poses, covs, prob: float = 0.99):
    """Pairwise consistency of pose estimates ``(n, 3)`` with covariances ``(n, 3, 3)``.

    Returns ``(C, d2)``: ``C`` ``(n, n)`` bool (numpy), true where the squared Mahalanobis
    difference ``d2`` is within the ``chi2_3(prob)`` gate (diagonal true).
    """
    poses = jnp.asarray(poses, dtype=jnp.float64)
    covs = jnp.asarray(covs, dtype=jnp.float64)
    if poses.ndim != 2 or poses.shape[1] != 3 or covs.shape != (poses.shape[0], 3, 3):
        raise ValueError(f"consistency_matrix: expected poses (n, 3) and covs (n, 3, 3), got "
                         f"{tuple(poses.shape)} and {tuple(covs.shape)}")
    if not (0.0 < prob < 1.0):
        raise ValueError(f"consistency_matrix: prob must be in (0, 1), got {prob}")
    if poses.shape[0] == 0:
        return np.zeros((0, 0), bool), np.zeros((0, 0))
    C, d2 = _consistency(poses, covs, float(chi2_ppf(prob, 3)))
    return np.asarray(C), np.asarray(d2)


def maximum_clique(adjacency) -> np.ndarray:
    """Exact maximum clique of an undirected graph (NumPy branch and bound, on the host).

    Args:
        adjacency: ``(n, n)`` symmetric bool matrix (the diagonal is ignored).

    Returns:
        Sorted int array of the vertices of one maximum clique. Among several maximum cliques
        the lexicographically smallest vertex list is returned (deterministic).

    Raises:
        ValueError: a matrix that is not square, symmetric or boolean-like.
    """
    A = np.asarray(adjacency)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"maximum_clique: adjacency must be square, got shape {A.shape}")
    A = A.astype(bool)
    if not np.array_equal(A, A.T):
        raise ValueError("maximum_clique: adjacency must be symmetric")
    n = A.shape[0]
    if n == 0:
        return np.zeros(0, int)
    A = A & ~np.eye(n, dtype=bool)
    nbr = [frozenset(np.nonzero(A[i])[0].tolist()) for i in range(n)]
    best: list[int] = []

    def colour_bound(cands):
        # greedy colouring: number of colours bounds the clique size in cands
        colours = []
        for v in cands:
            for c in colours:
                if not (nbr[v] & c):
                    c.add(v)
                    break
            else:
                colours.append({v})
        return len(colours)

    def expand(clique, cands):
        nonlocal best
        if not cands:
            if len(clique) > len(best) or (len(clique) == len(best) and clique < best):
                best = list(clique)
            return
        if len(clique) + colour_bound(cands) < len(best):
            return
        for v in list(cands):
            if len(clique) + len(cands) < len(best):
                return
            expand(clique + [v], sorted(set(cands) & nbr[v]))
            cands = [u for u in cands if u != v]

    expand([], list(range(n)))
    return np.asarray(sorted(best), int)


def maximum_consistent_set(poses, covs, prob: float = 0.99):
    """PCM-style maximum set of mutually consistent pose hypotheses.

    Returns ``(members, C)``: the sorted indices of the maximum clique of the consistency
    graph of :func:`consistency_matrix`, and the graph.
    """
    C, _ = consistency_matrix(poses, covs, prob)
    return maximum_clique(C), C
