"""The ``jaxsam`` command line: one entry point, one subcommand per experiment.

Each subcommand lives in its own module with two functions, ``add_arguments(parser)``
and ``run(args) -> int``; the module is imported only when its command runs, so
``jaxsam --help`` stays fast.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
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
        "  jaxsam mrclam DATA/mrclam/MRCLAM_Dataset6 --out out/mrclam",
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


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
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
    from .experiments._common import command_context
    from .log import configure

    configure(args.verbose - args.quiet)
    with command_context(name, args):
        return int(module.run(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
