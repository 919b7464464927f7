"""Monte Carlo runner: ``vmap`` over seeds, compiled batches, sharded over devices and hosts.

Run ``seed`` uses the key ``jax.random.fold_in(base_key, seed)``, so every run's numbers
depend on its seed only, never on the batch size, the number of devices or processes: to
the last bit for one vmap width (``chunk`` dividing ``batch_per_device``, or the same
``batch_per_device``), to rounding otherwise (XLA vectorises a wider vmap differently).

- One process: seeds ``0..N-1`` are cut into batches of ``batch_per_device`` runs per
  device (the last batch is padded with extra seeds whose results are dropped). Each batch
  is one call of ``jit(vmap(fn))`` with the batch axis sharded over all devices (``jax.sharding.NamedSharding`` on a 1-D mesh ``("runs",)``): on CPU,
  ``XLA_FLAGS=--xla_force_host_platform_device_count=n`` gives ``n`` host devices.
  Every device runs the same program on the same shape (``batch_per_device`` runs), so the
  numbers are bitwise the same for any device count (a per-device shape that changed with
  the device count could change XLA's vectorisation and the last bits).
- Several processes (``jax.distributed.initialize()`` first, one process per host): each
  process takes the contiguous block of seeds ``[p * ceil(N/P), (p+1) * ceil(N/P))`` with
  ``p = jax.process_index()``, ``P = jax.process_count()``, runs it on its local devices
  as above, and the blocks are gathered to every process with
  ``jax.experimental.multihost_utils.process_allgather`` (in seed order). Every process
  returns the full result, so process 0 can write the report.

Inside a device the batch runs as ``lax.map(fn, keys, batch_size=chunk)`` (``chunk`` runs
vmapped at a time; ``chunk=None``: one ``vmap`` over the whole batch), under ``shard_map`` so each
device compiles and runs the same one-device program.

CPU: XLA's intra-op thread pool buys nothing on these small matrices and, on a shared
(overloaded) machine, its spin-waits made a Bailey EKF batch 5-100x slower run to run.
:func:`configure_cpu` (call before JAX starts its backend; ``jaxsam consistency`` does)
turns it off and exposes one host device per core instead, so the cores are used through
the sharded batch axis. It also limits OpenBLAS to one thread (:func:`limit_blas_threads`):
JAX's CPU LAPACK calls (Cholesky solves, ``lapack_dtrsm``) run on scipy's OpenBLAS, whose
own thread pool made one ``cho_solve`` of a 20 x 20 system with 79 right-hand sides take
16 ms instead of 0.03 ms on the shared 2-core machine under load (measured 2026-12-17).

Progress: a ``tqdm`` bar over batches (stderr) on process 0.
"""

from __future__ import annotations

import math
import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..log import get_logger
from ..log import progress as _progress

_log = get_logger("montecarlo")

__all__ = ["run_keys", "monte_carlo", "seed_share", "MonteCarloResult", "configure_cpu", "init_distributed",
           "limit_blas_threads"]


def run_keys(base_key, seeds):
    """Per-run keys ``fold_in(base_key, seed)`` for an int array of seeds: ``(n, 2)`` uint32."""
    return jax.vmap(lambda s: jax.random.fold_in(base_key, s))(jnp.asarray(seeds, dtype=jnp.uint32))


def seed_share(num_runs: int, process_index: int, process_count: int) -> np.ndarray:
    """The contiguous block of seeds of one process (possibly empty at the end)."""
    if not 0 <= process_index < process_count:
        raise ValueError(f"seed_share: process_index {process_index} not in 0..{process_count - 1}")
    per = math.ceil(num_runs / process_count)
    return np.arange(process_index * per, min((process_index + 1) * per, num_runs))


class MonteCarloResult(dict):
    """The stacked per-run outputs (numpy, leading axis = runs in seed order) plus
    ``.seconds`` (wall time of the batches after the first, i.e. after compile) and
    ``.compile_seconds`` (the first batch, compile included)."""

    seconds: float = float("nan")
    compile_seconds: float = float("nan")
    runs_timed: int = 0


def limit_blas_threads(num_threads: int = 1) -> list:
    """Set the thread count of every OpenBLAS loaded in this process (numpy's, and scipy's,
    which serves JAX's CPU LAPACK calls) to ``num_threads``, and ``OPENBLAS_NUM_THREADS`` for
    libraries loaded later and child processes. Works after the libraries are loaded (the
    environment variable alone does not: numpy and scipy read it when first imported).
    Returns the libraries changed (empty where ``/proc/self/maps`` is not available)."""
    import ctypes

    os.environ.setdefault("OPENBLAS_NUM_THREADS", str(int(num_threads)))
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({ln.split()[-1] for ln in f if "openblas" in ln.lower() and ".so" in ln.split()[-1]})
    except OSError:
        return []
    done = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads", "scipy_openblas_set_num_threads64_",
                     "openblas_set_num_threads", "openblas_set_num_threads64_"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn(ctypes.c_int(int(num_threads)))
                done.append(os.path.basename(path))
                break
    return done


def configure_cpu(num_devices: int | None = None, single_thread: bool = True) -> str:
    """Set ``XLA_FLAGS`` for Monte Carlo on CPU: ``num_devices`` host devices (default: the
    cores this process may use) and, with ``single_thread``, no intra-op thread pool and
    one OpenBLAS thread (:func:`limit_blas_threads`, done even after JAX has started).

    Only possible before JAX initialises its backend and only where ``XLA_FLAGS`` does not
    already choose a device count; returns a line saying what was done (for the log).
    """
    from jax._src import xla_bridge

    flags = os.environ.get("XLA_FLAGS", "")
    if single_thread:
        limit_blas_threads(1)
    if xla_bridge.backends_are_initialized():
        return f"configure_cpu: JAX already started, kept {jax.device_count()} device(s) (XLA_FLAGS={flags!r})"
    if "xla_force_host_platform_device_count" in flags:
        return f"configure_cpu: XLA_FLAGS already set by the user, kept ({flags!r})"
    if num_devices is None:
        num_devices = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if num_devices < 1:
        raise ValueError(f"configure_cpu: num_devices must be >= 1, got {num_devices}")
    add = [f"--xla_force_host_platform_device_count={int(num_devices)}"]
    if single_thread:
        add += ["--xla_cpu_multi_thread_eigen=false", "intra_op_parallelism_threads=1"]
    os.environ["XLA_FLAGS"] = " ".join([flags] + add).strip()
    return f"configure_cpu: XLA_FLAGS={os.environ['XLA_FLAGS']!r}"


def init_distributed(coordinator: str | None, num_processes: int = 1, process_id: int = 0) -> str:
    """Join a multi-process Monte Carlo: ``jax.distributed.initialize`` (call before anything
    else starts JAX's backend, after :func:`configure_cpu`).

    ``coordinator``: ``HOST:PORT`` of process 0 (every process passes the same address);
    ``None`` or ``num_processes == 1``: nothing to do. On CPU the processes exchange results
    through JAX's CPU collectives (gloo, JAX's default), so
    :func:`monte_carlo`'s ``process_allgather`` works across hosts, or across processes of
    one host (``127.0.0.1:PORT``). Returns a line for the log.
    """
    if coordinator is None or int(num_processes) <= 1:
        return "single process"
    if not 0 <= int(process_id) < int(num_processes):
        raise ValueError(f"init_distributed: process_id {process_id} not in 0..{int(num_processes) - 1}")
    if ":" not in coordinator:
        raise ValueError(f"init_distributed: coordinator must be HOST:PORT, got {coordinator!r}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=int(num_processes),
                               process_id=int(process_id))
    return (f"jax.distributed: process {jax.process_index()} of {jax.process_count()} "
            f"(coordinator {coordinator})")


_COMPILED: dict = {}


def _compiled(fn: Callable, mesh: Mesh, chunk: int | None):
    """``jit(shard_map(lax.map / vmap of fn))``, cached per ``(fn, devices, chunk)`` so that a
    second :func:`monte_carlo` call with the same ``fn`` reuses the compile."""
    ck = (fn, tuple(d.id for d in mesh.devices.flat), chunk)
    if ck in _COMPILED:
        return _COMPILED[ck]
    if len(_COMPILED) > 32:
        _COMPILED.clear()
    spec = PartitionSpec("runs")
    sh = NamedSharding(mesh, spec)

    def local(keys):
        if chunk is None or chunk >= keys.shape[0]:
            return jax.vmap(fn)(keys)
        return jax.lax.map(fn, keys, batch_size=int(chunk))

    body = jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    f = _COMPILED[ck] = jax.jit(body, in_shardings=sh, out_shardings=sh)
    return f


def monte_carlo(fn: Callable, base_key, num_runs: int, *, batch_per_device: int = 100, devices=None,
                progress: bool = True, desc: str = "runs", process_index: int | None = None,
                process_count: int | None = None, gather: bool = True,
                chunk: int | None = None) -> MonteCarloResult:
    """Run ``fn(key) -> pytree`` for seeds ``0..num_runs-1``; stack the results.

    Args:
        fn: one run (jit- and vmap-able), e.g.
            :func:`jaxsam.montecarlo.estimators.make_trial_fn`.
        base_key: the experiment's key; run ``s`` gets ``fold_in(base_key, s)``.
        batch_per_device: runs per device per compiled call (a call runs
            ``batch_per_device * len(devices)`` runs).
        devices: devices to shard over (default ``jax.local_devices()``).
        process_index, process_count: this process's share of the seeds (default
            ``jax.process_index()`` / ``jax.process_count()``); pass them explicitly to
            split by hand (then ``gather=False`` returns only this share).
        gather: gather all processes' shares (needs ``jax.distributed`` when
            ``process_count > 1``).
        chunk: runs vmapped at a time inside a device (``lax.map`` over chunks); ``None``:
            one ``vmap`` over the device's ``batch_per_device`` runs.
    """
    if num_runs < 1:
        raise ValueError(f"monte_carlo: num_runs must be >= 1, got {num_runs}")
    if batch_per_device < 1:
        raise ValueError(f"monte_carlo: batch_per_device must be >= 1, got {batch_per_device}")
    if chunk is not None and chunk < 1:
        raise ValueError(f"monte_carlo: chunk must be >= 1 or None, got {chunk}")
    pi = jax.process_index() if process_index is None else int(process_index)
    pc = jax.process_count() if process_count is None else int(process_count)
    devices = list(jax.local_devices() if devices is None else devices)
    nd = len(devices)
    bs = nd * int(batch_per_device)
    mesh = Mesh(np.asarray(devices), ("runs",))
    f = _compiled(fn, mesh, chunk)
    seeds = seed_share(num_runs, pi, pc)
    per = math.ceil(num_runs / pc)
    nb = max(math.ceil(per / bs), 1)
    keys_sh = NamedSharding(mesh, PartitionSpec("runs"))
    chunks = []
    show = progress and pi == 0
    if show:
        _log.info(f"{desc}: {seeds.size} runs in {nb} compiled batch(es) of {bs} (the first compiles)")
    t_first = t_rest = 0.0
    timed = 0
    for b in (_progress(range(nb), desc=f"{desc}: batches") if show else range(nb)):
        s = np.arange(b * bs, (b + 1) * bs) + (seeds[0] if seeds.size else pi * per)
        keys = jax.device_put(run_keys(base_key, s), keys_sh)
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(keys))
        dt = time.perf_counter() - t0
        if b == 0:
            t_first = dt
        else:
            t_rest += dt
            timed += bs
        chunks.append(jax.tree.map(np.asarray, out))
    local = jax.tree.map(lambda *a: np.concatenate(a, 0)[: per], *chunks)
    local = jax.tree.map(lambda a: a[: seeds.size], local)
    if gather and pc > 1 and process_index is None:
        from jax.experimental import multihost_utils
        pad = jax.tree.map(lambda a: np.concatenate([a, np.repeat(a[-1:], per - a.shape[0], 0)], 0)
                           if a.shape[0] < per else a, local)
        allv = multihost_utils.process_allgather(pad, tiled=False)  # (P, per, ...)
        local = jax.tree.map(lambda a: np.asarray(a).reshape((-1,) + a.shape[2:])[:num_runs], allv)
    res = MonteCarloResult(local)
    res.compile_seconds = t_first
    res.seconds = t_rest
    res.runs_timed = timed
    return res
