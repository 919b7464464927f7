"""Two-vehicle C-SAM demo (same as ``jaxsam demo``): ``python experiments/demo.py --out DIR``."""

import sys

from jaxsam.experiments.demo import main

if __name__ == "__main__":
    sys.exit(main())
