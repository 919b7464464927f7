"""Tenth pass: the corridor's prior-start NEES split over the eigen-directions of P (issue 15).

    PYTHONPATH=$PWD python benchmarks/vertical_nees/start_prior_eig.py RUNS ['CONFIG']

The drives of ``jaxsam vertical --scenario corridor --runs RUNS --start-tilt prior`` (same keys
and tilts as ``start_prior.py``), filtered with ``FilterConfig(**CONFIG)``; for every 10th step
from 5 s, the mean of ``(u_j' D^-1 e)^2 / lambda_j`` for the eigen-directions ``u_j`` of the
correlation matrix ``D^-1 P D^-1`` (smallest eigenvalue first, as ``eig_nees.py``), with the
three states loading most on each. Their mean is the ANEES/n over those steps.
"""
import sys

import numpy as np


def eig_split(e, C):
    """``(R, T, n)`` errors and ``(R, T, n, n)`` covariances -> the mean NEES along each
    eigen-direction of the correlation matrix (every 10th step from step 100, smallest
    eigenvalue first) and the mean absolute loads ``(n, n)`` (state, direction)."""
    out, load = [], []
    for k in range(100, e.shape[1], 10):
        dsd = np.sqrt(np.einsum("rii->ri", C[:, k]))
        w, U = np.linalg.eigh(C[:, k] / dsd[:, :, None] / dsd[:, None, :])
        z = np.einsum("rji,rj->ri", U, e[:, k] / dsd)
        out.append(z ** 2 / w)
        load.append(np.abs(U).mean(0))
    return np.mean(out, axis=(0, 1)), np.mean(load, axis=0)


def main(N, cfgkw):
    sys.path.insert(0, "benchmarks/vertical_nees")
    from start_prior import filtered
    from jaxsam import vertical as V
    est, _, xt, _, _ = filtered(N, True, cfgkw)
    m, L = eig_split(np.asarray(est.mean - xt), np.asarray(est.cov))
    names = V.state_names(2)
    n = m.shape[0]
    print(f"config {cfgkw}: ANEES/n over these steps {m.mean():.3f}")
    for j in range(n):
        top = np.argsort(-L[:, j])[:3]
        print(f"  direction {j}: NEES {m[j]:.2f}  loads", ", ".join(f"{names[i]} {L[i, j]:.2f}" for i in top))


if __name__ == "__main__":
    main(int(sys.argv[1]), eval(sys.argv[2]) if len(sys.argv) > 2 else {})
