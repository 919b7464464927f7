"""Noise-parameter tuning by gradient (issue 7): ``python experiments/tune.py --out DIR``.

Same as ``jaxsam tune --out DIR``; see :mod:`jaxsam.experiments.tune`.
"""

from jaxsam.experiments.tune import main

if __name__ == "__main__":
    raise SystemExit(main())
