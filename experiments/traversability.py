"""Traversability maps (same as ``jaxsam traversability``):
``python experiments/traversability.py [--scenario curb] --out DIR``."""

import sys

from jaxsam.experiments.traversability import main

if __name__ == "__main__":
    sys.exit(main())
