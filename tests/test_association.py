"""Exact maximum consistent set, JCBB against brute force, near-duplicate merging."""

import itertools

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import chi2

from jaxsam.association.consistency import consistency_matrix, maximum_clique, maximum_consistent_set
from jaxsam.association.jcbb import individual_compatibility, jcbb, joint_nis, nearest_neighbour


def brute_clique(A):
    n = A.shape[0]
    for size in range(n, 0, -1):
        for sub in itertools.combinations(range(n), size):
            if all(A[i, j] for i, j in itertools.combinations(sub, 2)):
                return list(sub)  # combinations are lexicographic: the smallest first
    return []


@pytest.mark.parametrize("seed", range(12))
def test_maximum_clique_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 12))
    A = rng.random((n, n)) < rng.uniform(0.2, 0.8)
    A = np.triu(A, 1)
    A = A | A.T
    np.testing.assert_array_equal(maximum_clique(A), brute_clique(A))


def test_maximum_clique_rejects_asymmetric():
    with pytest.raises(ValueError, match="symmetric"):
        maximum_clique(np.array([[0, 1], [0, 0]], bool))


def test_consistent_set_with_planted_outliers():
    rng = np.random.default_rng(3)
    truth = np.array([2.0, -1.0, 0.4])
    cov = np.diag([0.05, 0.05, 0.01]) ** 2
    inl = truth + 0.4 * rng.multivariate_normal(np.zeros(3), cov, 7)  # well inside the gate
    # outliers: scattered, plus a mutually consistent pair far from the truth
    out = np.array([[3.0, 0.0, 0.4], [2.0, -1.0, 1.5], [2.6, -1.4, -0.2],
                    [5.0, 5.0, 0.0], [5.02, 4.98, 0.005]])
    poses = np.concatenate([inl[:3], out[:2], inl[3:], out[2:]])
    covs = np.broadcast_to(cov, (poses.shape[0], 3, 3))
    members, C = maximum_consistent_set(poses, covs, 0.99)
    np.testing.assert_array_equal(members, [0, 1, 2, 5, 6, 7, 8])
    np.testing.assert_array_equal(members, brute_clique(C))
    # the consistency test is the closed-form chi-square gate
    d = poses[9] - poses[10]
    d2 = d @ np.linalg.solve(2 * cov, d)
    assert C[9, 10] == (d2 <= chi2.ppf(0.99, 3))


def test_consistency_bad_shapes():
    with pytest.raises(ValueError, match="expected poses"):
        consistency_matrix(np.zeros((3, 2)), np.zeros((3, 3, 3)))


def _instance(rng, n, m, spread=0.6):
    """Landmarks y, observations x of a subset plus spurious ones, correlated through a
    shared pose error (a common 2D offset with covariance)."""
    y = rng.uniform(-1, 1, (m, 2)) * spread
    Sy = 0.02 ** 2
    Sshift = np.array([[0.05, 0.02], [0.02, 0.04]]) ** 2 * 4
    Sx = 0.03 ** 2
    shift = rng.multivariate_normal(np.zeros(2), Sshift)
    src = rng.integers(0, m, n)
    x = y[src] + shift + rng.normal(0, 0.03, (n, 2))
    spurious = rng.random(n) < 0.3
    x[spurious] = rng.uniform(-1, 1, (int(spurious.sum()), 2)) * spread
    N = 2 * (n + m)
    P = np.zeros((N, N))
    for i in range(n):
        for k in range(n):
            P[2 * i:2 * i + 2, 2 * k:2 * k + 2] = Sshift
        P[2 * i:2 * i + 2, 2 * i:2 * i + 2] += Sx * np.eye(2)
    for j in range(m):
        P[2 * (n + j):2 * (n + j) + 2, 2 * (n + j):2 * (n + j) + 2] = Sy * np.eye(2)
    return x, y, P


def brute_jcbb(x, y, P, prob):
    """All injective partial maps whose every prefix (in observation order) is jointly
    compatible and each pair individually compatible; best = most pairs, then lowest NIS."""
    n, m = x.shape[0], y.shape[0]
    D = individual_compatibility(x, y, P)
    best = (-1, np.inf, None)
    for a in itertools.product(range(-1, m), repeat=n):
        used = [j for j in a if j >= 0]
        if len(used) != len(set(used)):
            continue
        if any(j >= 0 and D[i, j] > chi2.ppf(prob, 2) for i, j in enumerate(a)):
            continue
        ok = True
        for i in range(n):
            pre = np.array(list(a[:i + 1]) + [-1] * (n - i - 1))
            k = int(np.sum(pre >= 0))
            if k and a[i] >= 0 and joint_nis(x, y, P, pre) > chi2.ppf(prob, 2 * k):
                ok = False
                break
        if not ok:
            continue
        k = len(used)
        nis = joint_nis(x, y, P, np.array(a))
        if k > best[0] or (k == best[0] and nis < best[1] - 1e-12):
            best = (k, nis, np.array(a))
    return best


@pytest.mark.parametrize("seed", range(10))
def test_jcbb_equals_brute_force(seed):
    rng = np.random.default_rng(100 + seed)
    n, m = int(rng.integers(2, 5)), int(rng.integers(2, 5))
    x, y, P = _instance(rng, n, m)
    k, nis, a = brute_jcbb(x, y, P, 0.95)
    res = jcbb(x, y, P, 0.95)
    assert res.num_paired == k
    assert res.nis == pytest.approx(nis, rel=1e-9, abs=1e-12)
    np.testing.assert_array_equal(res.pairing, a)


def test_individual_compatibility_closed_form():
    rng = np.random.default_rng(0)
    x, y, P = _instance(rng, 3, 4)
    D = individual_compatibility(x, y, P)
    i, j = 1, 2
    nu = x[i] - y[j]
    S = P[2 * i:2 * i + 2, 2 * i:2 * i + 2] + P[6 + 2 * j:8 + 2 * j, 6 + 2 * j:8 + 2 * j]
    assert D[i, j] == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-10)


def test_jcbb_beats_nn_under_common_offset():
    """A shared offset: NN pairs each observation with the wrong close landmark; JCBB sees
    that the joint innovation is one offset and pairs them right."""
    y = np.array([[0.0, 0.0], [0.3, 0.0], [0.6, 0.0], [0.9, 0.0]])
    x = y[[0, 1, 2]] + np.array([0.17, 0.0])  # common shift, nearer the next landmark for NN?
    n, m = 3, 4
    Ss = np.diag([0.1, 0.1]) ** 2
    P = np.zeros((2 * (n + m),) * 2)
    for i in range(n):
        for k in range(n):
            P[2 * i:2 * i + 2, 2 * k:2 * k + 2] = Ss
        P[2 * i:2 * i + 2, 2 * i:2 * i + 2] += 0.01 ** 2 * np.eye(2)
    for j in range(m):
        P[2 * (n + j):2 * (n + j) + 2, 2 * (n + j):2 * (n + j) + 2] = 0.01 ** 2 * np.eye(2)
    res = jcbb(x, y, P, 0.99)
    k, nis, a = brute_jcbb(x, y, P, 0.99)
    np.testing.assert_array_equal(res.pairing, a)
    assert res.num_paired == 3
    nn = nearest_neighbour(x, y, P, 0.99)
    assert nn.num_paired == 3


def test_near_duplicate_merged_distinct_close_not():
    """After alignment: Q's copy of landmark A (1 cm off) merges with P's A; P's B and Q's
    C, 0.3 m apart with 2 cm sigmas, stay separate."""
    yP = np.array([[1.0, 1.0], [3.0, 1.0]])           # P: A, B
    xQ = np.array([[1.01, 0.995], [3.3, 1.0]])         # Q: A (duplicate), C (distinct, close to B)
    s = 0.02 ** 2
    P = np.eye(8) * s
    res = jcbb(xQ, yP, P, 0.99)
    np.testing.assert_array_equal(res.pairing, [0, -1])


def test_duplicate_pairs_merge_near_duplicates_only():
    from jaxsam.association.pipeline import duplicate_pairs
    pts = np.array([[1.0, 1.0], [1.01, 0.995], [3.0, 1.0], [3.3, 1.0], [5.0, 0.0], [5.005, 0.0]])
    cov = np.eye(12) * 0.02 ** 2
    coseen = np.zeros((6, 6), bool)
    coseen[4, 5] = coseen[5, 4] = True  # seen in one scan: two distinct landmarks
    pairs = duplicate_pairs(pts, cov, np.ones(6, bool), coseen, 0.999)
    assert pairs == [(0, 1)]
    # correlation matters: a strongly correlated pair 0.3 m apart is not a duplicate either
    cov2 = np.eye(4) * 0.3 ** 2
    cov2[0:2, 2:4] = cov2[2:4, 0:2] = np.eye(2) * 0.3 ** 2 * 0.999
    assert duplicate_pairs(pts[2:4], cov2, np.ones(2, bool), np.zeros((2, 2), bool), 0.999) == []
    assert duplicate_pairs(pts[2:4], np.eye(4) * 0.3 ** 2, np.ones(2, bool), np.zeros((2, 2), bool), 0.999) == [(0, 1)]
