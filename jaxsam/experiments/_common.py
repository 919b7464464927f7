"""Shared helpers of the experiments: output folders, atomic writes, timing."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np


def out_dir(path) -> Path:
    """Create (if needed) and return the output folder.

    Raises:
        OutputError: ``path`` exists and is not a folder, or it cannot be created or written.
    """
    from ..io.atomic import OutputError

    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"--out {path}: exists and is not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"--out {path}: cannot create the folder ({e.strerror or e})") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"--out {path}: the folder is not writable")
    return p


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return _jsonable(np.asarray(x).tolist())
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def write_json(path, obj) -> None:
    """Write JSON atomically (:func:`jaxsam.io.atomic.atomic_write`); NaN and inf become null."""
    from ..io.atomic import atomic_write

    atomic_write(path, json.dumps(_jsonable(obj), indent=2, sort_keys=True) + "\n")


def save_figure(fig, path, dpi: int = 130) -> None:
    """Save a matplotlib figure as PNG atomically (:func:`jaxsam.io.atomic.atomic_write`)."""
    from ..io.atomic import atomic_write

    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png"))


class Timer:
    """``with Timer() as t: ...``; ``t.s`` is the elapsed wall time (s)."""

    def __enter__(self):
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.s = time.perf_counter() - self._t0
        return False


def log(msg: str) -> None:
    print(f"[jaxsam] {msg}", flush=True)
