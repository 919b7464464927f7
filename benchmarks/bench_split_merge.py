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

import jax
import numpy as np

import jaxsam  # noqa: F401  (float64)
from jaxsam.grids import split_merge_rate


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
    r = split_merge_rate(jax.device_put(pts), jax.device_put(valid), batch, repeats)
    return {"scans_per_s": r["scans_per_s"], "scans_per_cpu_s": r["scans_per_cpu_s"], "batch": batch,
            "points_per_scan": r["points_per_scan"], "compile_s": r["split_merge_compile_s"],
            "best_batch_s": batch / r["scans_per_s"], "cpu_count": os.cpu_count(),
            "load_average_1min": r["load_average_1min"], "devices": str(jax.devices())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(json.dumps(measure(args.batch, args.repeats)))


if __name__ == "__main__":
    main()
