"""A persistent XLA compilation cache, so that a second run of the same structure does not
recompile.

:func:`enable_compilation_cache` points JAX's persistent cache at
``$JAXSAM_CACHE_DIR`` if set (``off``, ``0`` or an empty value disable it), else at
``$XDG_CACHE_HOME/jaxsam/xla`` (``~/.cache/jaxsam/xla``). The ``jaxsam`` command line
turns it on for every command; library users call it once, before their first solve.
:func:`compile_events` counts compiles and cache hits (JAX's monitoring events), which the
CLI reports in its JSON.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir", "enable_compilation_cache", "compile_events"]

_COUNTS = {"compiles": 0, "cache_hits": 0, "cache_misses": 0}
_LISTENING = False


def cache_dir() -> Path | None:
    """The cache folder (``None``: disabled by ``JAXSAM_CACHE_DIR``)."""
    env = os.environ.get("JAXSAM_CACHE_DIR")
    if env is not None:
        return None if env.strip().lower() in ("", "0", "off", "none", "false") else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "jaxsam" / "xla"


def _listen():
    global _LISTENING
    if _LISTENING:
        return
    import jax

    def on_event(name, *args, **kw):
        if name == "/jax/compilation_cache/cache_hits":
            _COUNTS["cache_hits"] += 1
        elif name == "/jax/compilation_cache/cache_misses":
            _COUNTS["cache_misses"] += 1

    def on_duration(name, *args, **kw):
        if name == "/jax/core/compile/backend_compile_duration":
            _COUNTS["compiles"] += 1

    jax.monitoring.register_event_listener(on_event)
    jax.monitoring.register_event_duration_secs_listener(on_duration)
    _LISTENING = True


def enable_compilation_cache(path=None) -> Path | None:
    """Turn on JAX's persistent compilation cache at ``path`` (default :func:`cache_dir`).

    Returns the folder, or ``None`` when disabled. Every compiled program is cached (no
    minimum compile time), so a rerun on a same-sized problem loads instead of compiling.
    """
    import jax

    _listen()
    folder = Path(path).expanduser() if path is not None else cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None                 # an unwritable cache is not an error: just no cache
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


def compile_events() -> dict:
    """``{"compiles", "cache_hits", "cache_misses"}`` seen since the cache was enabled
    (backend compiles include loads from the cache on some JAX versions: compare hits)."""
    _listen()
    return dict(_COUNTS)
