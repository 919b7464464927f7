"""Optimise a g2o file (or a batch of same-structure files): ``jaxsam solve`` as a script.

    python experiments/solve.py IN.g2o -o OUT.g2o [--method gn|lm] [--json REPORT]
"""

from jaxsam.experiments.solve import main

if __name__ == "__main__":
    raise SystemExit(main())
