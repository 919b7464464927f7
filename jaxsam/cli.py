"""The ``jaxsam`` command line: one entry point, one subcommand per experiment.

Each subcommand lives in its own module with two functions, ``add_arguments(parser)``
and ``run(args) -> int``; the module is imported only when its command runs, so
``jaxsam --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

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
}


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxsam",
        description="jaxsam: C-SAM, vertical EKF and traversability grids in JAX. "
        "Run 'jaxsam COMMAND --help' for the options of each command.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        # Arguments are added lazily in main(), once the command is known.
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _build_parser()
    if not argv or argv[0] not in COMMANDS:
        args = parser.parse_args(argv)  # prints help / error for unknown commands
        if args.command is None:
            parser.print_help()
            return 0
    name = argv[0]
    module_name, help_text = COMMANDS[name]
    module = importlib.import_module(module_name)
    sub_parser = argparse.ArgumentParser(prog=f"jaxsam {name}", description=help_text)
    module.add_arguments(sub_parser)
    args = sub_parser.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
