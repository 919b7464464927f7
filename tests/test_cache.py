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
