"""Data association sweep (same as ``jaxsam association``): ``python experiments/association.py --out DIR``."""

import sys

from jaxsam.experiments.association import main

if __name__ == "__main__":
    sys.exit(main())
