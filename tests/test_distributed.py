"""``jaxsam consistency`` over two local CPU processes (``jax.distributed``, loopback only)
gives the same metrics as one process."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
TIMING = {"runs_per_s", "runs_per_s_note", "compile_seconds", "seconds", "solves_per_s", "cpu_setup",
          "distributed", "processes"}


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cmd(out, extra=()):
    return [sys.executable, "-m", "jaxsam.cli", "consistency", "--scenario", "csam", "--epochs", "12",
            "--runs", "5", "--batch", "2", "--chunk", "2", "--sam-runs", "5", "--sam-batch", "2",
            "--sam-relinearize", "4", "--no-progress", "--out", str(out), *extra]


def _env():
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    return env


def _compare(a, b, path=""):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            if k not in TIMING:
                _compare(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _compare(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        if a is None or b is None:
            assert a is None and b is None, path
        else:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=path)
    else:
        assert a == b, path


_WORKER = """
import sys, json
from jaxsam.montecarlo.runner import configure_cpu, init_distributed
configure_cpu(1)
note = init_distributed(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
import jax, jax.numpy as jnp
from jaxsam.montecarlo.runner import monte_carlo
from jaxsam.montecarlo.metrics import pose_nees
def fn(key):   # a small nonlinear trial: NEES of a noisy pose against a random covariance
    k1, k2 = jax.random.split(key)
    A = jax.random.normal(k1, (3, 3))
    P = A @ A.T + jnp.eye(3)
    e = jnp.linalg.cholesky(P) @ jax.random.normal(k2, (3,))
    return {"nees": pose_nees(e, jnp.zeros(3), P), "e": e}
res = monte_carlo(fn, jax.random.PRNGKey(7), 7, batch_per_device=2, chunk=2, progress=False)
print(json.dumps({"note": note, "pi": jax.process_index(), "nees": res["nees"].tolist(), "e": res["e"].tolist()}))
"""


def _worker(args):
    return subprocess.Popen([sys.executable, "-c", _WORKER, *args], env=_env(), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_two_processes_gather_same_runs_as_one():
    """The runner over 2 local processes (jax.distributed, gloo, 127.0.0.1) returns every
    run in seed order, equal to one process to 1e-12, on both processes."""
    one = _worker(["none", "1", "0"])
    o, e = one.communicate(timeout=600)
    assert one.returncode == 0, e[-3000:]
    ref = json.loads(o.strip().splitlines()[-1])
    addr = f"127.0.0.1:{_free_port()}"
    procs = [_worker([addr, "2", str(i)]) for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, e[-3000:]
    got = [json.loads(o.strip().splitlines()[-1]) for o, _ in outs]
    assert [g["pi"] for g in got] == [0, 1] and "process 1 of 2" in got[1]["note"]
    assert len(ref["nees"]) == 7
    for g in got:
        np.testing.assert_allclose(g["nees"], ref["nees"], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(g["e"], ref["e"], rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_two_processes_same_metrics_as_one(tmp_path):
    one = tmp_path / "one"
    two = tmp_path / "two"
    r = subprocess.run(_cmd(one), env=_env(), cwd=ROOT, capture_output=True, text=True, timeout=2400)
    assert r.returncode == 0, r.stderr[-3000:]
    addr = f"127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen(_cmd(two, ["--coordinator", addr, "--num-processes", "2", "--process-id", str(i)]),
                              env=_env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    outs = [p.communicate(timeout=2400) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, e[-3000:]
    assert "process 1 of 2" in outs[1][1] or "process 1 of 2" in outs[1][0]
    m1 = json.loads((one / "metrics.json").read_text())
    m2 = json.loads((two / "metrics.json").read_text())
    assert m2["scenario"]["processes"] == 2 and m1["scenario"]["processes"] == 1
    assert m1["sam"]["epochs_evaluated"] == m1["sam"]["num_epochs"] == 11
    _compare(m1, m2)
