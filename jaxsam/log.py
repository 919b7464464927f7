"""The ``jaxsam`` logger and progress bars, both on stderr.

One logger, ``logging.getLogger("jaxsam")`` (children ``jaxsam.<module>``), writes
``[jaxsam] message`` lines to stderr; stdout stays free for results (``jaxsam solve``
prints its JSON report there). The command line sets the level: ``-q`` warnings only,
default info, ``-v`` debug. A library user who never calls :func:`configure` gets
Python's default (warnings and errors), as for any library.

:func:`progress` wraps a loop: a ``tqdm`` bar on a terminal, one line per 10% when stderr
is not a terminal (logs, CI), nothing with ``-q``.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

__all__ = ["configure", "get_logger", "progress", "quiet"]

T = TypeVar("T")

logger = logging.getLogger("jaxsam")
_state = {"quiet": False}


def get_logger(name: str | None = None) -> logging.Logger:
    """The ``jaxsam`` logger, or its child ``jaxsam.<name>``."""
    return logger if not name else logger.getChild(name.removeprefix("jaxsam."))


def configure(verbosity: int = 0, stream=None) -> None:
    """Send the ``jaxsam`` logger to ``stream`` (stderr) at a level from ``verbosity``:
    ``< 0`` warnings only (``-q``: progress bars off too), ``0`` info, ``> 0`` debug.
    Calling it again replaces the handler (no duplicate lines)."""
    stream = sys.stderr if stream is None else stream
    for h in list(logger.handlers):
        if getattr(h, "_jaxsam", False):
            logger.removeHandler(h)
    h = logging.StreamHandler(stream)
    h.setFormatter(logging.Formatter("[jaxsam] %(message)s"))
    h._jaxsam = True  # type: ignore[attr-defined]
    logger.addHandler(h)
    logger.setLevel(logging.WARNING if verbosity < 0 else logging.DEBUG if verbosity > 0 else logging.INFO)
    logger.propagate = False
    _state["quiet"] = verbosity < 0


def quiet() -> bool:
    """Whether ``-q`` was given (progress bars off)."""
    return _state["quiet"]


def progress(iterable: Iterable[T], desc: str = "", total: int | None = None,
             file=None, **tqdm_kwargs) -> Iterator[T]:
    """Yield from ``iterable`` while showing progress on ``file`` (stderr).

    A ``tqdm`` bar when ``file`` is a terminal; when it is not, one line
    ``"{desc} {i}/{total} ({pct}%) {elapsed} s"`` per 10% (with a known ``total``);
    nothing after ``configure(-1)`` (``-q``). Extra keywords go to ``tqdm``.

    Example:
        >>> for seed in progress(range(100), desc="runs"):  # doctest: +SKIP
        ...     run(seed)
    """
    file = sys.stderr if file is None else file
    total = len(iterable) if total is None and hasattr(iterable, "__len__") else total  # type: ignore[arg-type]
    if _state["quiet"]:
        yield from iterable
        return
    if hasattr(file, "isatty") and file.isatty():
        from tqdm.auto import tqdm

        yield from tqdm(iterable, desc=desc, total=total, file=file, **tqdm_kwargs)
        return
    t0 = time.perf_counter()
    last = 0
    for i, item in enumerate(iterable, 1):
        yield item
        if total:
            frac = i / total
            if int(10 * frac) > last:
                last = int(10 * frac)
                file.write(f"{desc} {i}/{total} ({100 * frac:.0f}%) {time.perf_counter() - t0:.1f} s\n")
                file.flush()
