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


@pytest.mark.slow
def test_two_processes_same_metrics_as_one(tmp_path):
    one = tmp_path / "one"
    two = tmp_path / "two"
    r = subprocess.run(_cmd(one), env=_env(), cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    addr = f"127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen(_cmd(two, ["--coordinator", addr, "--num-processes", "2", "--process-id", str(i)]),
                              env=_env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    outs = [p.communicate(timeout=900) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, e[-3000:]
    assert "process 1 of 2" in outs[1][1] or "process 1 of 2" in outs[1][0]
    m1 = json.loads((one / "metrics.json").read_text())
    m2 = json.loads((two / "metrics.json").read_text())
    assert m2["scenario"]["processes"] == 2 and m1["scenario"]["processes"] == 1
    assert m1["sam"]["epochs_evaluated"] == m1["sam"]["num_epochs"] == 11
    _compare(m1, m2)
