"""Data sets and their pipelines (run outside ``jit``).

- :mod:`jaxsam.datasets.g2o`: solving g2o graphs (one file in interruptible chunks, batches);
  the reader and writer are :mod:`jaxsam.io.g2o`.
- :mod:`jaxsam.datasets.mrclam`: the UTIAS MR.CLAM multi-robot data sets: the checked loader
  and the team pipeline (keyframes, time offsets, noise from ground truth, gated solves,
  aligned ATE).
"""
