"""The ``jaxsam`` command line: one entry point, one subcommand per experiment.

Each subcommand lives in its own module with two functions, ``add_arguments(parser)``
and ``run(args) -> int``; the module is imported only when its command runs, so
``jaxsam --help`` stays fast.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import os
import sys

from . import __version__
from .log import progress as progress  # noqa: F401  (re-exported: jaxsam.cli.progress)

# name -> (module, one-line help). Modules define add_arguments(parser) and run(args).
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("jaxsam.experiments.demo",
             "two-vehicle C-SAM demo: each vehicle's map and the joint map (paper Fig. 5, 7, 8)"),
    "solve": ("jaxsam.experiments.solve",
              "solve a g2o file (or a batch of same-structure files in one vmapped call)"),
    "mrclam": ("jaxsam.experiments.mrclam", "MR.CLAM real data: C-SAM of five robots vs dead reckoning, own SAM, EKF SLAM"),
    "traversability": ("jaxsam.experiments.traversability", "traversability maps from tilted scans: sub-grids, merged and shared maps (paper Fig. 10, 14, 18)"),
    "association": ("jaxsam.experiments.association", "rendezvous validation (PCM) and landmark association (JCBB) sweep over the spurious-rendezvous share"),
    "consistency": ("jaxsam.experiments.consistency", "Monte Carlo consistency: EKF, FEJ-EKF and SAM NEES/ANEES with chi-square bounds (bailey|huang|csam)"),
    "vertical": ("jaxsam.experiments.vertical", "vertical EKF (pitch, suspension, ground) vs flat-ground and IMU-only baselines (paper Fig. 16, 17): --scenario corridor|curb"),
    "tune": ("jaxsam.experiments.tune", "noise sigmas fitted by gradient: C-SAM Laplace likelihood (implicit diff. through the solve) and vertical-EKF innovation NLL"),
}


def _description(module_name: str, help_text: str) -> str:
    """A command's ``--help`` text: its one-liner, then its module docstring."""
    try:
        doc = importlib.import_module(module_name).__doc__ or ""
    except ImportError as e:  # pragma: no cover - a registered module that does not import
        return f"{help_text}\n\n(module {module_name} cannot be imported: {e})"
    return f"{help_text}\n\n{doc.strip()}" if doc.strip() else help_text


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxsam",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="jaxsam: C-SAM, vertical EKF and traversability grids in JAX.\n\n"
        "Each command runs one experiment and writes PNG figures and a metrics.json to\n"
        "its --out folder, printing progress on stderr.",
        epilog="Run 'jaxsam COMMAND --help' for what a command does and its options, e.g.\n"
        "  jaxsam demo --out out/demo\n"
        "  jaxsam mrclam DATA/mrclam/MRCLAM_Dataset6 --out out/mrclam\n\n"
        "Exit codes: 0 success; 2 bad arguments, malformed input or unwritable output (one\n"
        "line on stderr; --debug shows the traceback); 3 a failed solve; 4 a solve not\n"
        "converged within --max-iters; 130 interrupted (Ctrl-C).",
    )
    parser.add_argument("--version", action="version", version=f"jaxsam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        # Arguments are added lazily in main(), once the command is known.
    return parser


def command_parser(name: str) -> argparse.ArgumentParser:
    """The full parser of command ``name`` (imports its module).

    Raises:
        KeyError: unknown command.
    """
    module_name, help_text = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"jaxsam {name}",
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     description=_description(module_name, help_text))
    module.add_arguments(parser)
    _add_verbosity(parser)
    return parser


def _add_verbosity(parser: argparse.ArgumentParser) -> None:
    """``-q`` / ``-v`` of every command: the ``jaxsam`` logger's level (:mod:`jaxsam.log`)."""
    g = parser.add_argument_group("output")
    g.add_argument("-q", "--quiet", action="count", default=0,
                   help="warnings and errors only, no progress bars (stderr)")
    g.add_argument("-v", "--verbose", action="count", default=0, help="debug messages (stderr)")


# --- reliability: exit codes, one-line errors, argument checks, SIGINT -------------------

EXIT_OK, EXIT_ERROR, EXIT_SOLVE_FAILED, EXIT_NOT_CONVERGED, EXIT_INTERRUPTED = 0, 2, 3, 4, 130
EXIT_CODES = {
    EXIT_OK: "success",
    1: "internal error (a bug: a traceback is printed; please report it)",
    EXIT_ERROR: "bad arguments, malformed input file or unwritable output (one line on stderr, "
                "naming the file and line; --debug prints the traceback)",
    EXIT_SOLVE_FAILED: "jaxsam solve: the solve failed (non-finite cost or Levenberg-Marquardt "
                       "damping exhausted); -o is not written unless --write-unconverged",
    EXIT_NOT_CONVERGED: "jaxsam solve: not converged within --max-iters; -o is not written "
                        "unless --write-unconverged",
    EXIT_INTERRUPTED: "interrupted (SIGINT, Ctrl-C); nothing partial is written",
}


class UsageError(ValueError):
    """A command-line argument out of its range (checked before any work starts)."""


# argument dest -> (lowest allowed value, why); checked for every command that has it
_AT_LEAST = {name: 1 for name in (
    "runs", "steps", "trials", "num_steps", "max_steps", "max_iters", "ekf_runs", "timing_reps",
    "unrolled_iters", "batch", "beams", "bench_batch", "chunk", "sam_batch", "sam_steps",
    "window", "cpu_devices", "chunk_iters")}
_AT_LEAST.update({name: 0 for name in ("landmarks", "num_landmarks", "epochs", "sam_every")})
_POSITIVE_FLOATS = ("rate", "dt", "duration", "ekf_duration", "fd_step", "speed", "sam_dt", "t_max")
_FRACTIONS = ("train_fraction", "p_miss")


def check_arguments(args: argparse.Namespace) -> None:
    """Reject out-of-range arguments of any command before it starts.

    Counts (``--runs``, ``--steps``, ``--trials``, ``--max-iters``, ...) must be >= 1 (sizes
    such as ``--landmarks`` >= 0), durations and rates finite and > 0, fractions in [0, 1],
    every float finite, and ``--out`` a folder (or not yet existing).

    Raises:
        UsageError: naming the option and the value.
    """
    import math

    for dest, value in vars(args).items():
        if dest.startswith("_") or value is None or isinstance(value, bool):
            continue
        opt = "--" + dest.replace("_", "-")
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                raise UsageError(f"{opt}: must be a finite number, got {v}")
            if dest in _AT_LEAST and isinstance(v, int) and v < _AT_LEAST[dest]:
                raise UsageError(f"{opt}: must be >= {_AT_LEAST[dest]}, got {v}")
            if dest in _POSITIVE_FLOATS and isinstance(v, (int, float)) and not v > 0:
                raise UsageError(f"{opt}: must be > 0, got {v}")
            if dest in _FRACTIONS and isinstance(v, (int, float)) and not 0 <= v <= 1:
                raise UsageError(f"{opt}: must be between 0 and 1, got {v}")
    out = getattr(args, "out", None)
    if isinstance(out, str) and os.path.exists(out) and not os.path.isdir(out):
        raise UsageError(f"--out {out}: exists and is not a folder (--out names an output folder)")


class _Interrupts:
    """SIGINT handling: Ctrl-C raises ``KeyboardInterrupt`` at the next safe point.

    Inside JAX (tracing, lowering, an XLA compile: frames of ``jax``/``jaxlib``/``equinox``
    on the stack) or inside :class:`deferred_interrupts` (a chunk of solver iterations), the
    interrupt is recorded and re-checked every 0.1 s (``SIGALRM``) until the program is back
    in plain Python, so no exception unwinds through XLA (which could crash the process).
    A second Ctrl-C while one is pending exits at once with code 130.
    """

    depth = 0
    pending = False
    _MODULES = ("jax.", "jaxlib", "equinox", "lineax", "optimistix")

    @classmethod
    def _in_jax(cls, frame) -> bool:
        while frame is not None:
            mod = frame.f_globals.get("__name__", "")
            if mod == "jax" or mod.startswith(cls._MODULES):
                return True
            frame = frame.f_back
        return False

    @classmethod
    def _arm(cls):
        import signal

        if hasattr(signal, "setitimer"):
            signal.signal(signal.SIGALRM, cls.alarm)
            signal.setitimer(signal.ITIMER_REAL, 0.1)

    @classmethod
    def handler(cls, signum, frame):
        if cls.pending:
            _hard_exit("interrupted again: exiting at once")
        if cls.depth > 0 or cls._in_jax(frame):
            cls.pending = True
            print("jaxsam: interrupt received: stopping at the next safe point "
                  "(Ctrl-C again to exit at once)", file=sys.stderr, flush=True)
            if cls.depth == 0:
                cls._arm()
            return
        raise KeyboardInterrupt

    @classmethod
    def alarm(cls, signum, frame):
        if not cls.pending or cls.depth > 0:
            return
        if cls._in_jax(frame):
            cls._arm()
            return
        cls.pending = False
        raise KeyboardInterrupt


class deferred_interrupts:
    """``with deferred_interrupts(): ...``: a SIGINT inside the block is raised as
    ``KeyboardInterrupt`` when it ends (used around compiles and solver chunks, which must not
    be interrupted half-way). Without :func:`main`'s handler installed it changes nothing."""

    def __enter__(self):
        _Interrupts.depth += 1
        return self

    def __exit__(self, *exc):
        _Interrupts.depth -= 1
        if _Interrupts.depth == 0 and _Interrupts.pending:
            _Interrupts.pending = False
            if exc[0] is None:
                raise KeyboardInterrupt
        return False


def run_interruptibly(fn, *args, grace_s: float = 1.0):
    """``fn(*args)`` (an XLA compile or a compiled call) in a worker thread, so that Ctrl-C is
    seen at once: the main thread waits in 50 ms steps, and after an interrupt it gives the
    call ``grace_s`` seconds to finish (then ``KeyboardInterrupt``, exit 130 through
    :func:`main`) before leaving at once with exit code 130 (nothing is half-written: outputs
    are written only after the solve, atomically). Outside :func:`main` (a library call, a
    thread) it simply calls ``fn``.
    """
    import signal
    import threading
    import time

    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) != _Interrupts.handler):
        return fn(*args)
    box = {}

    def work():
        try:
            box["out"] = fn(*args)
        except BaseException as e:  # re-raised in the main thread
            box["err"] = e

    worker = threading.Thread(target=work, name="jaxsam-xla", daemon=True)
    with deferred_interrupts():
        worker.start()
        deadline = None
        while worker.is_alive():
            worker.join(0.05)
            if _Interrupts.pending and deadline is None:
                deadline = time.monotonic() + grace_s
            if deadline is not None and worker.is_alive() and time.monotonic() > deadline:
                _hard_exit("interrupted: the running XLA call was abandoned")
    if "err" in box:
        raise box["err"]
    return box["out"]


def _hard_exit(msg: str, code: int = EXIT_INTERRUPTED):
    """Print ``msg``, flush, and leave without interpreter teardown (no XLA thread races)."""
    try:
        print(f"jaxsam: {msg}", file=sys.stderr, flush=True)
        sys.stdout.flush()
    finally:
        os._exit(code)


def run_guarded(name: str, run, args, debug: bool, hard: bool = False) -> int:
    """``run(args)`` with the errors of every layer turned into one line and an exit code."""
    import signal
    import threading

    from .io.errors import InputError

    installed = None
    if threading.current_thread() is threading.main_thread():
        installed = signal.signal(signal.SIGINT, _Interrupts.handler)
    try:
        check_arguments(args)
        return int(run(args) or 0)
    except KeyboardInterrupt:
        if debug:
            raise
        if hard:  # the console script: leave without tearing down XLA's threads
            _hard_exit(f"{name}: interrupted")
        print(f"jaxsam {name}: interrupted", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    except (InputError, UsageError, OSError, ValueError) as e:
        if debug:
            raise
        msg = str(e) or type(e).__name__
        if isinstance(e, OSError) and e.filename and str(e.filename) not in msg:
            msg = f"{e.filename}: {e.strerror or msg}"
        print(f"jaxsam {name}: error: {msg.splitlines()[0] if msg else type(e).__name__}",
              file=sys.stderr, flush=True)
        return EXIT_ERROR
    finally:
        if installed is not None:  # the console script: a late Ctrl-C exits 130 at once
            signal.signal(signal.SIGINT, (lambda *a: _hard_exit("interrupted")) if hard else installed)
            if hasattr(signal, "setitimer"):
                signal.setitimer(signal.ITIMER_REAL, 0)
        _Interrupts.depth, _Interrupts.pending = 0, False


def _pop_debug(argv: list[str]) -> tuple[list[str], bool]:
    """``--debug`` anywhere on the line: show tracebacks instead of one-line errors."""
    debug = "--debug" in argv
    return [a for a in argv if a != "--debug"], debug


def main(argv: list[str] | None = None) -> int:
    hard = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    argv, debug = _pop_debug(argv)
    parser = _build_parser()
    if argv and not argv[0].startswith("-") and argv[0] not in COMMANDS:
        close = difflib.get_close_matches(argv[0], list(COMMANDS), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        parser.error(f"unknown command '{argv[0]}'{hint}; choose from: {', '.join(COMMANDS)}")
    if not argv or argv[0] not in COMMANDS:
        args = parser.parse_args(argv)  # prints help for -h / errors for bad options
        if args.command is None:
            parser.print_help()
            return 0
    name = argv[0]
    args = command_parser(name).parse_args(argv[1:])
    module = importlib.import_module(COMMANDS[name][0])
    from .io.report import command_context
    from .log import configure

    configure(args.verbose - args.quiet)
    from .cache import enable_compilation_cache
    enable_compilation_cache()      # $JAXSAM_CACHE_DIR, default ~/.cache/jaxsam/xla ("off" disables)
    # JAX's CPU LAPACK kernels (small Cholesky / triangular solves) run on scipy's OpenBLAS,
    # whose own thread pool only adds contention to XLA's threads (500x slower under load);
    # $OPENBLAS_NUM_THREADS, when set, wins
    from .montecarlo.runner import limit_blas_threads
    limit_blas_threads(int(os.environ.get("OPENBLAS_NUM_THREADS", "1") or 1))
    with command_context(name, args):
        return run_guarded(name, module.run, args, debug, hard)


if __name__ == "__main__":  # pragma: no cover
    # run the imported module's main, so that jaxsam.cli has one copy (its SIGINT state)
    from jaxsam.cli import main as _main

    raise SystemExit(_main())


_run_guarded = run_guarded   # the old name
