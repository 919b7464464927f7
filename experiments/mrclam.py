"""MR.CLAM C-SAM experiment: ``python experiments/mrclam.py DATASET_DIR --out DIR``.

Same as ``jaxsam mrclam``; see :mod:`jaxsam.experiments.mrclam`.
"""

from jaxsam.experiments.mrclam import main

if __name__ == "__main__":
    raise SystemExit(main())
