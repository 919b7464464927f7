"""The persistent compilation cache: a second process solving the same structure loads the
compiled solve from the cache instead of compiling it."""

import json
import os
import subprocess
import sys

SCRIPT = r"""
import json, numpy as np, jax.numpy as jnp
import jaxsam.horizontal as hz
from jaxsam.cache import enable_compilation_cache, compile_events
enable_compilation_cache()
i = np.arange(5); z = np.tile([[1.0, 0.0, 0.3]], (5, 1))
p = hz.make_problem(6, 0, [hz.between_factors(i, i + 1, z)], fixed_poses=[0])
sol = hz.solve(p, hz.Values(jnp.zeros((6, 3)), jnp.zeros((0, 2))))
print(json.dumps(dict(compile_events(), cost=float(sol.cost))))
"""


def _run(env):
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_second_run_hits_the_cache(tmp_path):
    env = dict(os.environ, JAXSAM_CACHE_DIR=str(tmp_path / "xla"))
    first = _run(env)
    assert first["cache_misses"] >= 1 and first["cache_hits"] == 0
    assert any((tmp_path / "xla").iterdir())
    second = _run(env)
    assert second["cache_hits"] >= first["cache_misses"] and second["cache_misses"] == 0
    assert abs(second["cost"] - first["cost"]) <= 1e-12 * max(1.0, first["cost"])


def test_cache_can_be_disabled(tmp_path):
    env = dict(os.environ, JAXSAM_CACHE_DIR="off")
    r = _run(env)
    assert r["cache_hits"] == 0 and r["cache_misses"] == 0


def _chain_problem():
    import jax.numpy as jnp
    import numpy as np

    import jaxsam.horizontal as hz
    i = np.arange(5)
    z = np.tile([[1.0, 0.0, 0.3]], (5, 1))
    p = hz.make_problem(6, 0, [hz.between_factors(i, i + 1, z)], fixed_poses=[0])
    return p, hz.Values(jnp.zeros((6, 3)), jnp.zeros((0, 2)))


def test_traced_program_is_reused_without_tracing(tmp_path, monkeypatch):
    """compile_traced: the second compile of one structure loads the exported trace (the
    function is not traced again) and gives the same solution as a direct solve."""
    import jax

    import jaxsam.horizontal as hz
    from jaxsam.cache import compile_traced
    monkeypatch.setenv("JAXSAM_CACHE_DIR", str(tmp_path))
    p, v = _chain_problem()
    solver = hz.LevenbergMarquardt(linear_solver=hz.DenseCholesky())
    traced = []

    def run(problem, values, s):
        traced.append(1)
        return hz.solve(problem, values, s)
    run.__module__ = "jaxsam.tests_probe"          # counted as the package's own code
    first = compile_traced(run, (p, v, solver))(p, v, solver)
    assert len(traced) == 1 and len(list((tmp_path / "export").iterdir())) == 1
    again = compile_traced(run, (p, v, solver))
    assert len(traced) == 1                        # loaded, not traced
    v2 = hz.Values(v.poses + 0.01, v.points)       # other arrays, same structure
    ref = hz.solve(p, v2, solver)
    out = again(p, v2, solver)
    np_close = lambda a, b: float(jax.numpy.max(jax.numpy.abs(a - b)))  # noqa: E731
    assert np_close(out.values.poses, ref.values.poses) <= 1e-12
    assert abs(float(first.cost) - float(ref.cost)) <= 1e-9 * max(1.0, float(ref.cost))


def test_user_code_is_not_cached(tmp_path, monkeypatch):
    """A user's factor (a residual outside the package) may change without the cache seeing
    it: its trace is not kept."""
    import jax.numpy as jnp
    import numpy as np

    import jaxsam.horizontal as hz
    from jaxsam.cache import compile_traced
    monkeypatch.setenv("JAXSAM_CACHE_DIR", str(tmp_path))

    @hz.factor(hz.Pose2, dim=3, name="test_cache_prior")
    def my_prior(x, z):
        return x - z

    p = hz.make_problem(2, 0, [my_prior(np.arange(2), measurement=np.zeros((2, 3)), sigmas=[1.0, 1.0, 1.0])])
    v = hz.Values(jnp.ones((2, 3)), jnp.zeros((0, 2)))
    solver = hz.LevenbergMarquardt(linear_solver=hz.DenseCholesky())
    sol = compile_traced(hz.solve, (p, v, solver))(p, v, solver)
    assert float(sol.cost) <= 1e-20
    assert not (tmp_path / "export").exists()


def test_analysis_is_reused_and_keyed_by_the_index_arrays(tmp_path, monkeypatch):
    """cached_analysis: a second request for the same structure loads the analysis (its
    build is not called) and it equals a fresh one; other index arrays (another graph of the
    same sizes) are analysed afresh."""
    import numpy as np

    import jaxsam.horizontal as hz
    from jaxsam.cache import cached_analysis
    from jaxsam.horizontal.sparse import SparseCholesky
    monkeypatch.setenv("JAXSAM_CACHE_DIR", str(tmp_path))
    p, _ = _chain_problem()
    calls = []

    def build(problem):
        calls.append(1)
        return SparseCholesky(problem, leaf_size=2)
    a = cached_analysis(lambda: build(p), p, tag="t")
    b = cached_analysis(lambda: build(p), p, tag="t")
    assert len(calls) == 1 and len(list((tmp_path / "analysis").iterdir())) == 1
    assert b.num_steps == a.num_steps and b.nnz == a.nnz
    for x, y in zip(b.maps + (b.diag_index,), a.maps + (a.diag_index,)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    i = np.array([0, 1, 2, 3, 0])                  # same sizes, other edges: a new analysis
    z = np.tile([[1.0, 0.0, 0.3]], (5, 1))
    q = hz.make_problem(6, 0, [hz.between_factors(i, np.array([1, 2, 3, 4, 5]), z)], fixed_poses=[0])
    cached_analysis(lambda: build(q), q, tag="t")
    assert len(calls) == 2
    monkeypatch.setenv("JAXSAM_CACHE_DIR", "off")
    cached_analysis(lambda: build(p), p, tag="t")
    assert len(calls) == 3
