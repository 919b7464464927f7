"""Command outputs: output folders, atomic JSON and PNG writes, timing, the
``metrics.json`` envelope and the command log.

Every command writes one ``metrics.json`` shape (:func:`write_metrics`)::

    {"jaxsam_version": "0.1.0", "command": "demo", "args": {...},
     "metrics": {...}, "timings": {"compile_s": ..., "run_s": ..., "wall_s": ...}}

``command`` and ``args`` come from :func:`command_context`, which the command line
enters before it runs a command; ``timings.wall_s`` is the time since then.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from pathlib import Path

import numpy as np

from ..log import get_logger

__all__ = ["out_dir", "write_json", "save_figure", "Timer", "log", "command_context", "metrics_envelope",
           "write_metrics", "TIMING_KEYS"]

_logger = get_logger("experiments")  # the commands' logger, jaxsam.experiments
#: The running command: name, arguments, start time (set by :func:`command_context`).
_context: dict = {"command": None, "args": {}, "t0": None}


def out_dir(path) -> Path:
    """Create (if needed) and return the output folder.

    Raises:
        OutputError: ``path`` exists and is not a folder, or it cannot be created or written.
    """
    from .atomic import OutputError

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
    from .atomic import atomic_write

    atomic_write(path, json.dumps(_jsonable(obj), indent=2, sort_keys=True) + "\n")


def save_figure(fig, path, dpi: int = 130) -> None:
    """Save a matplotlib figure as PNG atomically (:func:`jaxsam.io.atomic.atomic_write`)."""
    from .atomic import atomic_write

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
    """An info line on the ``jaxsam`` logger (stderr, ``[jaxsam] msg``; off with ``-q``)."""
    _logger.info(msg)


def _args_dict(args) -> dict:
    d = vars(args) if isinstance(args, argparse.Namespace) else dict(args or {})
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()
            if not k.startswith("_") and k not in ("quiet", "verbose")}


@contextlib.contextmanager
def command_context(command: str, args=None):
    """Within it, :func:`write_metrics` records ``command``, ``args`` (a namespace or
    dict; private ``_*`` entries and ``-q``/``-v`` left out) and the wall time since entry."""
    old = dict(_context)
    _context.update(command=command, args=_args_dict(args), t0=time.perf_counter())
    try:
        yield
    finally:
        _context.clear()
        _context.update(old)


TIMING_KEYS = ("compile_s", "run_s", "wall_s")


def metrics_envelope(metrics: dict, timings: dict | None = None) -> dict:
    """The ``metrics.json`` object of the running command (see the module docstring).

    ``timings`` holds ``compile_s`` (first call, compile included, minus a warm call, or
    the compile alone), ``run_s`` (the timed computation after compile) and ``wall_s``
    (the whole command; filled from :func:`command_context` when not given); other
    keys are refused so that every command names its timings the same way.
    """
    from .. import __version__

    timings = dict(timings or {})
    bad = set(timings) - set(TIMING_KEYS)
    if bad:
        raise ValueError(f"timings: unknown keys {sorted(bad)}; use {TIMING_KEYS}")
    if "wall_s" not in timings and _context["t0"] is not None:
        timings["wall_s"] = time.perf_counter() - _context["t0"]
    return {"jaxsam_version": __version__, "command": _context["command"],
            "args": _context["args"], "metrics": metrics, "timings": timings}


def write_metrics(out, metrics: dict, timings: dict | None = None) -> Path:
    """Write :func:`metrics_envelope` atomically to ``out/metrics.json`` (``out`` a folder)
    or to ``out`` itself when it names a ``.json`` file. Returns the path."""
    path = Path(out)
    if path.suffix != ".json":
        path = path / "metrics.json"
    write_json(path, metrics_envelope(metrics, timings))
    return path
