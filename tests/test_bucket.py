"""Shape bucketing (jaxsam.horizontal.bucket): padded problems solve to the same optimum and
problems of similar size get identical compiled signatures."""

import equinox as eqx
import jax
import numpy as np
import pytest
from test_sparse import _close, _loop_graph

from jaxsam.horizontal.bucket import RATIO, bucket_size, pad_problem, unpad_values
from jaxsam.horizontal.linear import DenseCholesky
from jaxsam.horizontal.problem import cost, dof
from jaxsam.horizontal.solver import LevenbergMarquardt, solve


def test_bucket_sizes_are_a_short_geometric_list():
    ks = np.arange(0, 20000)
    b = np.array([bucket_size(int(k)) for k in ks])
    assert np.all(b >= ks) and np.all(np.diff(b) >= 0)
    assert np.all(b[9:] <= np.ceil(ks[9:] * RATIO) + 1)                 # at most ~19% padding
    assert all(bucket_size(int(x)) == x for x in np.unique(b))          # idempotent
    assert np.unique(b).size < 50                                       # few compiles for 20k sizes
    assert bucket_size(0) == 0 and bucket_size(3) == 8
    with pytest.raises(ValueError, match="negative"):
        bucket_size(-1)


@pytest.fixture(scope="module")
def graphs():
    return _loop_graph(N=60), _loop_graph(N=63, seed=1)


def test_padded_problem_has_the_same_cost_dof_and_optimum(graphs):
    (p, v), _ = graphs
    pp, pv = pad_problem(p, v)
    assert pp.num_poses == bucket_size(p.num_poses) > p.num_poses
    assert [g.size for g in pp.groups] == [bucket_size(g.size) for g in p.groups]
    jcost = eqx.filter_jit(cost)          # compiled once per problem, not run op by op
    assert abs(float(jcost(pp, pv)) - float(jcost(p, v))) <= 1e-12 * float(jcost(p, v))
    assert int(dof(pp)) == int(dof(p))
    lm = LevenbergMarquardt(rtol=1e-14, atol=1e-14, linear_solver=DenseCholesky())
    s0, s1 = solve(p, v, lm), solve(pp, pv, lm)
    assert int(s1.status) == 0 and int(s1.iterations) == int(s0.iterations)
    assert abs(float(s1.cost) - float(s0.cost)) <= 1e-10 * float(s0.cost)
    back = unpad_values(p, s1.values)
    _close(back.poses, s0.values.poses, 1e-9)
    np.testing.assert_array_equal(s1.values.poses[p.num_poses:], pv.poses[p.num_poses:])   # padding fixed


def test_similar_problems_share_one_signature(graphs):
    """Two problems of different sizes pad to the same shapes and static structure, so one
    compiled solve (one persistent-cache entry) serves both; with CHOLMOD too."""
    (p0, v0), (p1, v1) = graphs
    assert p0.num_poses != p1.num_poses
    a, b = pad_problem(p0, v0), pad_problem(p1, v1)
    extra = []
    from jaxsam.horizontal.cholmod import CholmodCholesky, available
    if available():
        extra = [CholmodCholesky(a[0], bucket=True), CholmodCholesky(b[0], bucket=True)]
        assert extra[0].nnz == extra[1].nnz
    for x, y in [(a, b)] + ([(extra[0], extra[1])] if extra else []):
        assert jax.tree.structure(x) == jax.tree.structure(y)
        assert [np.shape(t) for t in jax.tree.leaves(x)] == [np.shape(t) for t in jax.tree.leaves(y)]
    if extra:      # and the padded CHOLMOD solve reaches the unpadded optimum
        lm = LevenbergMarquardt(rtol=1e-14, atol=1e-14)
        s = solve(*b, eqx_replace(lm, extra[1]))
        ref = solve(p1, v1, eqx_replace(lm, DenseCholesky()))
        assert abs(float(s.cost) - float(ref.cost)) <= 1e-10 * float(ref.cost)


def eqx_replace(lm, ls):
    import dataclasses
    return dataclasses.replace(lm, linear_solver=ls)
