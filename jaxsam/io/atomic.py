"""The one atomic file write of jaxsam: every PNG, JSON and g2o output goes through it.

:func:`atomic_write` writes to a temporary file in the target's own folder (so the final
``os.replace`` is a rename on one file system), gives it the mode a plain ``open(path, "w")``
would (``0o666`` minus the umask; an existing target keeps its mode), and renames it over the
target. A symbolic link is followed, so the file it points to is replaced and the link stays;
a target that exists and is not a regular file (a FIFO, a device, a folder) is refused.
Nothing is left behind on failure: the temporary file is removed, the target is untouched.
"""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path
from typing import Callable, Union

__all__ = ["atomic_write", "check_writable", "OutputError"]


class OutputError(OSError):
    """An output path that cannot be written (the message names it)."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _resolve(path) -> Path:
    """The real target of ``path`` (links followed), checked to be writable as a regular file."""
    p = Path(path)
    if str(p) == "":
        raise OutputError("empty output path")
    real = Path(os.path.realpath(p))
    if real.exists() and not real.is_file():
        what = "a folder" if real.is_dir() else "not a regular file"
        raise OutputError(f"{path}: cannot write output here: it is {what}")
    parent = real.parent
    if not parent.is_dir():
        raise OutputError(f"{path}: cannot write output: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{path}: cannot write output: folder {parent} is not writable")
    if real.exists() and not os.access(real, os.W_OK):
        raise OutputError(f"{path}: cannot write output: the file is not writable")
    return real


def check_writable(path) -> Path:
    """Check, before any work, that :func:`atomic_write` could write ``path``; its real target.

    Raises:
        OutputError: the folder does not exist or is not writable, or the target exists and
            is not a writable regular file.
    """
    return _resolve(path)


def check_folder_writable(path, flag: str = "--out") -> Path:
    """Check, before any work, that the output folder ``path`` could be created or written
    (it may not exist yet: its nearest existing ancestor must be writable); ``flag`` names
    the option in the message.

    Raises:
        OutputError: ``path`` exists and is not a folder, or it cannot be written.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{flag} {p}: exists and is not a folder")
    up = next(q for q in [p, *p.resolve().parents] if q.exists())
    if not os.access(up, os.W_OK | os.X_OK):
        raise OutputError(f"{flag} {p}: {up} is not writable")
    return p


def atomic_write(path, data: Union[str, bytes, Callable[[str], None]], *,
                 encoding: str = "utf-8") -> Path:
    """Write ``data`` to ``path`` atomically; returns the real path written.

    Args:
        path: the target (a link is followed; its target is replaced).
        data: ``str`` (written with ``encoding``), ``bytes``, or a callable
            ``writer(tmp_path)`` that writes the file itself (e.g. ``fig.savefig``).

    Raises:
        OutputError: the target cannot be written (see :func:`check_writable`).
        OSError: the write itself failed (disk full, ...); the target is unchanged.
    """
    real = _resolve(path)
    mode = (stat.S_IMODE(real.stat().st_mode) if real.exists() else 0o666 & ~_umask())
    fd, tmp = tempfile.mkstemp(dir=real.parent, prefix=f".{real.name}.", suffix=".tmp")
    try:
        if callable(data):
            os.close(fd)
            fd = -1
            data(tmp)
        else:
            raw = data.encode(encoding) if isinstance(data, str) else bytes(data)
            with os.fdopen(fd, "wb") as f:
                fd = -1
                f.write(raw)
                f.flush()
                os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, real)
    except BaseException:
        if fd >= 0:
            os.close(fd)
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return real
