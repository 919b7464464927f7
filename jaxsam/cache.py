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

import hashlib
import os
import pickle
import re
from pathlib import Path

__all__ = ["cache_dir", "enable_compilation_cache", "compile_events", "compile_traced", "cached_analysis"]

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


# --- traced programs (jax.export), so a cached rerun skips tracing too ---------------------

_FUNC = re.compile(r"<function ([\w.<>]+) at (0x[0-9a-f]+)>")
_CLASS = re.compile(r"<class '([\w.]+)'>")


def _source_fingerprint() -> str:
    """Size and mtime of every source file of the package (a stale trace never survives an edit)."""
    root = Path(__file__).parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        st = f.stat()
        h.update(f"{f.relative_to(root)}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()


def _structure_key(fn, args):
    """Text key of ``fn(*args)``'s traced program: the static structure with every function and
    class named by module (``None`` when one is not jaxsam's: user code may change unseen)."""
    import equinox as eqx
    import jax

    dyn, static = eqx.partition(args, eqx.is_array)
    text = repr(jax.tree.structure(dyn)) + repr(jax.tree.leaves(static))
    names = {}                            # the factor kinds' residuals (static fields)
    for g in getattr(args[0], "groups", ()):
        f = getattr(getattr(g, "spec", None), "fn", None)
        if callable(f) and hasattr(f, "__qualname__"):
            names[hex(id(f))] = f"{f.__module__}.{f.__qualname__}"
    for m in _FUNC.finditer(text):
        if m.group(2) not in names:
            return None
    text = _FUNC.sub(lambda m: f"<function {names[m.group(2)]}>", text)
    if any(not c.startswith("jaxsam.") for c in _CLASS.findall(text)) or " at 0x" in text or \
            any(not n.startswith("jaxsam.") for n in names.values()):
        return None
    base = getattr(fn, "__wrapped__", fn)
    name = f"{getattr(base, '__module__', '')}.{getattr(base, '__qualname__', '')}"
    if not name.startswith("jaxsam.") or name.endswith("."):
        return None
    shapes = [(tuple(x.shape), str(x.dtype)) for x in jax.tree.leaves(dyn)]
    return "|".join([name, text, repr(shapes), jax.__version__,
                     str(jax.config.jax_enable_x64), _source_fingerprint()])


#: XLA custom-call targets of jaxsam's own (registered by the module that uses them before any
#: program calling them is built), which ``jax.export`` may serialise.
OWN_CUSTOM_CALLS = ("jaxsam_cholmod",)


def compile_traced(fn, args):
    """``fn(*args)`` (``fn`` not jitted) compiled ahead of time, through a cache of its traced
    program (``jax.export``, under :func:`cache_dir` ``/export``), so a cached rerun of the same
    structure neither traces nor compiles (XLA's cache holds the executable).

    Returns a callable taking arguments of the same structure as ``args`` (arrays may differ).
    The trace is only cached when every function and class in ``args``' static structure is
    jaxsam's and the package sources are unchanged; otherwise (or on any cache error) this is
    ``eqx.filter_jit(fn).lower(*args).compile()``.
    """
    import equinox as eqx
    import jax

    folder = cache_dir()
    key = _structure_key(fn, args) if folder is not None else None
    if key is None:
        return eqx.filter_jit(fn).lower(*args).compile()
    dyn, static = eqx.partition(args, eqx.is_array)
    leaves, tdef = jax.tree.flatten(dyn)
    path = folder / "export" / (hashlib.sha256(key.encode()).hexdigest() + ".jaxexport")
    exp = out_tree = None
    try:
        if path.exists():
            exp_bytes, out_tree = pickle.loads(path.read_bytes())
            exp = jax.export.deserialize(exp_bytes)
    except Exception:                     # a corrupt or incompatible entry: trace again
        exp = None
    if exp is None:
        box = {}

        def flat(*lv):
            out = fn(*eqx.combine(jax.tree.unflatten(tdef, lv), static))
            o_leaves, box["tree"] = jax.tree.flatten(out)
            return o_leaves

        try:
            safe = [jax.export.DisabledSafetyCheck.custom_call(t) for t in OWN_CUSTOM_CALLS]
            exp = jax.export.export(jax.jit(flat), disabled_checks=safe)(*leaves)
        except Exception:                 # not exportable (e.g. a user's custom call): no trace cache
            return eqx.filter_jit(fn).lower(*args).compile()
        out_tree = box["tree"]
        try:
            from .io.atomic import atomic_write
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(path, pickle.dumps((exp.serialize(), out_tree)))
        except Exception:
            pass                          # not cached: not an error
    compiled = jax.jit(exp.call).lower(*leaves).compile()

    def call(*a):
        d, _ = eqx.partition(a, eqx.is_array)
        lv, td = jax.tree.flatten(d)
        if td != tdef:
            raise ValueError("compile_traced: called with arguments of another structure")
        return jax.tree.unflatten(out_tree, compiled(*lv))
    return call


def cached_analysis(build, problem, tag=()):
    """``build()`` (a linear solver's symbolic analysis of ``problem``, NumPy, ~1-2 s on the
    standard files), through a pickle cache under :func:`cache_dir` ``/analysis`` keyed by
    ``problem``'s structure: its static structure (as :func:`compile_traced` keys it) and the
    values of its integer and boolean arrays (the factor index arrays, masks), ``tag``, JAX's
    version and the package sources. Not cached (plain ``build()``) when the cache is off or
    the problem holds a function or class that is not jaxsam's; a corrupt entry is rebuilt.
    """
    import jax
    import numpy as np

    folder = cache_dir()
    key = _structure_key(cached_analysis, (problem,)) if folder is not None else None
    if key is None:
        return build()
    h = hashlib.sha256((key + "|" + repr(tag)).encode())
    for x in jax.tree.leaves(problem):
        if np.dtype(getattr(x, "dtype", np.float64)).kind in "iub":   # index arrays and masks only
            a = np.ascontiguousarray(np.asarray(x))
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.tobytes())
    path = folder / "analysis" / (h.hexdigest() + ".pkl")
    try:
        if path.exists():
            return pickle.loads(path.read_bytes())
    except Exception:                     # corrupt or incompatible: analyse again
        pass
    out = build()
    try:
        from .io.atomic import atomic_write
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, pickle.dumps(out))
    except Exception:
        pass                              # not cached: not an error
    return out
