"""Monte Carlo runner: ``vmap`` over seeds, compiled batches, sharded over devices and hosts.

Run ``seed`` uses the key ``jax.random.fold_in(base_key, seed)``, so every run's numbers
depend on its seed only, never on the batch size, the number of devices or processes.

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

Progress: a ``tqdm`` bar over batches (stderr) on process 0.
"""

from __future__ import annotations

import math
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["run_keys", "monte_carlo", "seed_share", "MonteCarloResult"]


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


def _compiled(fn: Callable, mesh: Mesh):
    sh = NamedSharding(mesh, PartitionSpec("runs"))
    return jax.jit(jax.vmap(fn), in_shardings=sh, out_shardings=sh)


def monte_carlo(fn: Callable, base_key, num_runs: int, *, batch_per_device: int = 100, devices=None,
                progress: bool = True, desc: str = "runs", process_index: int | None = None,
                process_count: int | None = None, gather: bool = True) -> MonteCarloResult:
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
    """
    if num_runs < 1:
        raise ValueError(f"monte_carlo: num_runs must be >= 1, got {num_runs}")
    if batch_per_device < 1:
        raise ValueError(f"monte_carlo: batch_per_device must be >= 1, got {batch_per_device}")
    pi = jax.process_index() if process_index is None else int(process_index)
    pc = jax.process_count() if process_count is None else int(process_count)
    devices = list(jax.local_devices() if devices is None else devices)
    nd = len(devices)
    bs = nd * int(batch_per_device)
    mesh = Mesh(np.asarray(devices), ("runs",))
    f = _compiled(fn, mesh)
    seeds = seed_share(num_runs, pi, pc)
    per = math.ceil(num_runs / pc)
    nb = max(math.ceil(per / bs), 1)
    keys_sh = NamedSharding(mesh, PartitionSpec("runs"))
    chunks = []
    bar = None
    if progress and pi == 0:
        try:
            from tqdm.auto import tqdm
            bar = tqdm(total=len(seeds), desc=desc, unit="run", leave=True)
        except ImportError:  # pragma: no cover
            bar = None
    t_first = t_rest = 0.0
    timed = 0
    for b in range(nb):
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
        n_real = int(np.clip(seeds.size - b * bs, 0, bs))
        if bar is not None:
            bar.update(n_real)
        elif progress and pi == 0:
            print(f"{desc}: {min((b + 1) * bs, seeds.size)}/{seeds.size} runs, {dt:.2f} s", flush=True)
    if bar is not None:
        bar.close()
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
