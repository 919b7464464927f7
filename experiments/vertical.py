"""Vertical EKF vs baselines (same as ``jaxsam vertical``):
``python experiments/vertical.py --scenario corridor|curb [--runs N] --out DIR``."""

import sys

from jaxsam.experiments.vertical import main

if __name__ == "__main__":
    sys.exit(main())
