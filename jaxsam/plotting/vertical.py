"""Figures of ``jaxsam vertical`` (paper Fig. 16, 17): body pitch over a run, the estimated
ground profile and its error, and the ANEES over time. Angles in degrees, heights in cm on
the axes; the arguments are in SI units (rad, m)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_pitch", "plot_ground_profile", "plot_anees_over_time"]

_DEG = 180.0 / np.pi


def plot_pitch(ax, t, truth, ekf, ekf_sigma, imu, flat, scenario: str) -> None:
    """Body pitch (rad) of one run against time ``t`` (s): truth, EKF with its 2-sigma band,
    the IMU-only and flat-ground baselines (paper Fig. 16)."""
    truth, ekf, sd = np.asarray(truth) * _DEG, np.asarray(ekf) * _DEG, np.asarray(ekf_sigma) * _DEG
    ax.plot(t, np.asarray(imu) * _DEG, color="0.75", lw=0.6, label="IMU only")
    ax.plot(t, np.asarray(flat) * _DEG, color="tab:orange", lw=0.6, alpha=0.7, label="flat-ground assumption")
    ax.plot(t, truth, "k", lw=1.0, label="truth")
    ax.plot(t, ekf, color="tab:blue", lw=1.0, label="EKF")
    ax.fill_between(t, ekf - 2 * sd, ekf + 2 * sd, color="tab:blue", alpha=0.2, lw=0, label="EKF 2 sigma")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("body pitch (deg, nose down > 0)")
    ax.set_title(f"Robot pitch angle ({scenario}; negative = uphill, paper Fig. 16)")
    ax.set_ylim(np.nanmin(truth) - 3, np.nanmax(truth) + 3)
    ax.legend(loc="lower left", fontsize=7, ncol=3)
    ax.grid(alpha=0.3)


def plot_ground_profile(a1, a2, x, cells, z_true, z_ekf, z_imu, z_flat: float, x_irregular, scenario: str) -> None:
    """One run's ground profile on the grid cells ``x`` (m) selected by ``cells``: truth, EKF,
    IMU-only and the flat-ground height ``z_flat`` (m) in ``a1``, with the flagged surface
    irregularities at ``x_irregular``; the EKF's and the IMU's errors in ``a2`` (Fig. 17)."""
    x, m = np.asarray(x), np.asarray(cells)
    z_true, z_ekf, z_imu = np.asarray(z_true), np.asarray(z_ekf), np.asarray(z_imu)
    a1.plot(x[m], z_true[m] * 100, "k", lw=1.2, label="truth")
    a1.plot(x[m], z_imu[m] * 100, color="0.6", lw=0.7, label="IMU only")
    a1.plot(x[m], np.full(m.sum(), z_flat * 100), color="tab:orange", lw=0.8, label="flat-ground assumption")
    a1.plot(x[m], z_ekf[m] * 100, color="tab:blue", lw=1.0, label="EKF")
    if np.size(x_irregular):
        a1.plot(x_irregular, np.interp(x_irregular, x, z_ekf) * 100, "rx", ms=4, label="flagged irregularity")
    a1.set_ylabel("height (cm)")
    a1.set_title(f"Estimated ground profile ({scenario}, run 0; paper Fig. 17, axes not to scale)")
    a1.legend(fontsize=7, loc="upper left")
    a1.grid(alpha=0.3)
    a2.plot(x[m], (z_imu - z_true)[m] * 100, color="0.6", lw=0.7, label="IMU only")
    a2.plot(x[m], (z_ekf - z_true)[m] * 100, color="tab:blue", lw=1.0, label="EKF")
    a2.axhline(0, color="k", lw=0.5)
    a2.set_xlabel("distance along the path (m)")
    a2.set_ylabel("error (cm)")
    a2.legend(fontsize=7)
    a2.grid(alpha=0.3)


def plot_anees_over_time(ax, t, nees, state_size: int, bounds) -> None:
    """ANEES (mean over runs of ``nees`` ``(runs, steps)``, over the state size) and the
    median NEES against time, on a log axis, with the 95% ``bounds``."""
    nees = np.asarray(nees)
    ax.semilogy(t, nees.mean(axis=0) / state_size, color="tab:blue", lw=0.8,
                label=f"ANEES ({nees.shape[0]} runs, / {state_size} states)")
    ax.semilogy(t, np.median(nees, axis=0) / state_size, color="tab:green", lw=0.8, label="median NEES / n")
    ax.axhline(bounds[0], color="k", ls="--", lw=0.7, label="95% bounds")
    ax.axhline(bounds[1], color="k", ls="--", lw=0.7)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("NEES / n")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
