"""Evaluation of traversability maps: which cells the lasers saw, cell metrics of a class
layer against the true classes (:func:`jaxsam.simulation.traversability.ground_truth`),
and the split-and-merge throughput. NumPy, outside jit."""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from ._classify import OBSTACLE, TRAVERSABLE, UNKNOWN
from ._maps import MapSpec
from ._split_merge import SplitMergeConfig, split_and_merge_batch


def anchor_shift(anchor_index, before, after, true_poses, sam_index=None) -> dict:
    """How a re-solve moved the sub-grids: ``anchor_index`` ``(G,)`` (-1: unused slot), the
    anchors' poses ``before`` and ``after`` ``(G, 3)``, the true poses ``(T, >=3)`` and the
    SAM poses' steps ``sam_index``. Returns the mean and largest shift (m; deg for heading),
    the anchors' RMS position error before and after (m), and whether every anchor step is
    a SAM pose (None without ``sam_index``)."""
    from ..geometry import wrap_angle

    idx = np.asarray(anchor_index)
    used = idx >= 0
    shift = np.asarray(after - before)[used]
    true_anchor = np.asarray(true_poses)[idx[used]]
    rmse = lambda a: float(np.sqrt(np.mean(np.sum((np.asarray(a)[used, :2] - true_anchor[:, :2]) ** 2, -1))))  # noqa: E731
    dist = np.hypot(shift[:, 0], shift[:, 1])
    return {
        "anchor_steps_are_sam_poses": None if sam_index is None else bool(np.all(np.isin(idx[used], sam_index))),
        "anchor_shift_m_mean": float(np.mean(dist)), "anchor_shift_m_max": float(np.max(dist)),
        "anchor_shift_deg_max": float(np.degrees(np.max(np.abs(np.asarray(wrap_angle(shift[:, 2])))))),
        "anchor_rmse_m_before": rmse(before), "anchor_rmse_m_after": rmse(after),
    }


def observed_cells(points, valid, ms: MapSpec):
    """``(nx, ny)`` bool: map cells holding at least one valid point (``points``:
    ``(..., 3)`` world points, m; ``valid``: the matching ``(...)`` mask)."""
    p = np.asarray(points).reshape(-1, 3)[np.asarray(valid).reshape(-1)]
    i = np.floor((p[:, 0] - ms.x0) / ms.cell).astype(int)
    j = np.floor((p[:, 1] - ms.y0) / ms.cell).astype(int)
    ok = (i >= 0) & (i < ms.nx) & (j >= 0) & (j < ms.ny)
    m = np.zeros((ms.nx, ms.ny), bool)
    m[i[ok], j[ok]] = True
    return m


def _dilate(mask, r: int = 1):
    """``mask`` grown by ``r`` cells in the 8-neighbourhood (Chebyshev distance)."""
    out = mask.copy()
    p = np.pad(mask, r)
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            out |= p[r + di:r + di + mask.shape[0], r + dj:r + dj + mask.shape[1]]
    return out


def map_metrics(pred, truth, observed, tol: int = 1) -> dict:
    """Cell metrics of a predicted class layer ``pred`` against the true classes ``truth``
    (both ``(nx, ny)``), over the ``observed`` cells that ``pred`` knows:

    - ``obstacle_precision``: predicted obstacle cells with a true obstacle within ``tol``
      cells (Chebyshev distance; ``tol=0``: the same cell);
    - ``obstacle_recall``: true obstacle cells with a predicted obstacle within ``tol``;
    - ``traversable_accuracy``: cells where "predicted traversable" equals "truly traversable";
    - ``class_accuracy``: cells of the same class; and the cell counts.

    A ratio without cells to count is NaN (``null`` in ``metrics.json``).
    """
    pred = np.asarray(pred)
    known = observed & (pred != UNKNOWN)
    p_obs = known & (pred == OBSTACLE)
    t_obs = observed & (truth == OBSTACLE)
    near_t = _dilate(t_obs, tol) if tol else t_obs
    near_p = _dilate(p_obs, tol) if tol else p_obs
    precision = float((p_obs & near_t).sum() / max(p_obs.sum(), 1)) if p_obs.any() else float("nan")
    recall = float((t_obs & near_p).sum() / max(t_obs.sum(), 1)) if t_obs.any() else float("nan")
    trav_ok = (pred == TRAVERSABLE) == (truth == TRAVERSABLE)
    return {
        "obstacle_precision": precision,
        "obstacle_recall": recall,
        "traversable_accuracy": float(trav_ok[known].mean()) if known.any() else float("nan"),
        "class_accuracy": float((pred == truth)[known].mean()) if known.any() else float("nan"),
        "n_cells": int(known.sum()),
        "n_true_obstacle_cells": int(t_obs.sum()),
        "n_pred_obstacle_cells": int(p_obs.sum()),
    }



def split_merge_rate(points2d, valid, batch: int, repeats: int = 3) -> dict:
    """Throughput of :func:`split_and_merge_batch` on ``batch`` scans tiled from the
    ``(S, N, 2)`` cross-sections ``points2d`` (``valid``: ``(S, N)``), after compile: the best
    of ``repeats`` calls, in scans per wall-clock second (``scans_per_s``) and per CPU second
    (``scans_per_cpu_s``, which other jobs on a shared machine do not distort), with the
    compile time and the 1-minute load average."""
    n = points2d.shape[0]
    reps = int(np.ceil(batch / n))
    P = jnp.tile(points2d, (reps, 1, 1))[:batch]
    V = jnp.tile(valid, (reps, 1))[:batch]
    fn = jax.jit(split_and_merge_batch)
    cfg = SplitMergeConfig()
    t0 = time.perf_counter()
    jax.block_until_ready(fn(P, V, cfg))
    compile_s = time.perf_counter() - t0
    best, best_cpu = np.inf, np.inf
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn(P, V, cfg))
        best, best_cpu = min(best, time.perf_counter() - t0), min(best_cpu, time.process_time() - c0)
    return {"scans_per_s": batch / best, "scans_per_cpu_s": batch / best_cpu,
            "split_merge_batch": int(P.shape[0]), "split_merge_compile_s": compile_s,
            "points_per_scan": int(P.shape[1]), "load_average_1min": os.getloadavg()[0]}

