"""Throughput of split-and-merge line extraction: scans of 181 points per second, after compile.

Scans are simulated road cross-sections (flat asphalt, a 0.12 m curb face, gravel noise and
~5 % max-range dropouts) in ``(lateral, height)`` coordinates, as the grids pass them.

    python benchmarks/bench_split_merge.py [--batch 4096] [--repeats 5]

Prints one JSON line: ``scans_per_s`` (wall clock, best of the repeats), ``scans_per_cpu_s``
(scans per second of process CPU time, summed over threads: a figure that a machine shared
with other jobs does not distort; on ``c`` free cores the wall rate is at least this and at
most ``c`` times it), batch size, compile time.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

import jaxsam  # noqa: F401  (float64)
from jaxsam.grids import SplitMergeConfig, split_and_merge_batch


def road_scans(seed: int, batch: int, n_points: int = 181):
    rng = np.random.default_rng(seed)
    a = np.deg2rad(np.linspace(-90, 90, n_points))
    u = 1.2 * np.tan(np.clip(a, -1.3, 1.3))  # lateral positions of a tilted scanner
    curb = rng.uniform(1.0, 2.5, (batch, 1))
    z = np.where(u[None] > curb, 0.12, 0.0) + np.where(u[None] < -2.5, rng.normal(0, 0.01, (batch, n_points)), 0.0)
    z = z + rng.normal(0, 0.004, (batch, n_points))
    pts = np.stack([np.broadcast_to(u, (batch, n_points)), z], -1)
    valid = rng.random((batch, n_points)) > 0.05
    return pts, valid


def measure(batch: int = 4096, repeats: int = 5, seed: int = 0) -> dict:
    pts, valid = road_scans(seed, batch)
    pts, valid = jax.device_put(pts), jax.device_put(valid)
    fn = jax.jit(split_and_merge_batch)
    cfg = SplitMergeConfig()
    t0 = time.perf_counter()
    jax.block_until_ready(fn(pts, valid, cfg))
    compile_s = time.perf_counter() - t0
    best, best_cpu = np.inf, np.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(pts, valid, cfg))
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return {"scans_per_s": batch / best, "scans_per_cpu_s": batch / best_cpu, "batch": batch,
            "points_per_scan": pts.shape[1], "compile_s": compile_s, "best_batch_s": best,
            "cpu_count": os.cpu_count(), "load_average_1min": os.getloadavg()[0],
            "devices": str(jax.devices())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(json.dumps(measure(args.batch, args.repeats)))


if __name__ == "__main__":
    main()
