"""Huang, Mourikis and Roumeliotis's circle (ICRA 2008, "Analysis and improvement of the
consistency of extended Kalman filter based SLAM"), the scenario of the FEJ-EKF paper.

A unicycle drives a circle of radius ``v / omega`` (10 m) at ``v`` = 0.25 m/s, ``omega`` =
0.025 rad/s, starting at the origin heading along +x (centre ``(0, 10)``). Odometry
``(v, omega)`` comes every ``dt_odometry`` s with white noise ``N(0, diag(sigma_v^2,
sigma_omega^2))`` per sample; the motion over one sample is the exact constant-turn
increment (paper eq. 4 with ``vlat = 0``). The truth follows the noise-free controls (the
same circle in every trial). Every ``dt_observe`` s the robot measures range and bearing
to each of the 20 landmarks between ``min_range`` and ``max_range`` (0.5-5 m, all around).

The brief fixes the geometry and speeds; the noise levels and the landmark placement
(alternately ``landmark_offset`` inside and outside the circle, evenly spaced in angle)
are our choice, stated in the defaults below.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import wrap_angle
from ..horizontal.motion import predict
from .sensors import noisy_controls_and_observations

__all__ = ["HuangConfig", "HuangLayout", "HuangData", "make_layout", "simulate"]


class HuangConfig(NamedTuple):
    """Configuration (SI units, radians)."""

    radius: float = 10.0                        # m (= v / omega)
    speed: float = 0.25                         # v (m/s)
    omega: float = 0.025                        # rad/s
    num_landmarks: int = 20
    landmark_offset: float = 1.5                # m inside / outside the circle
    min_range: float = 0.5                      # m
    max_range: float = 5.0                      # m
    sigma_v: float = 0.05                       # m/s per odometry sample
    sigma_omega: float = float(np.deg2rad(2.0)) # rad/s per odometry sample
    sigma_r: float = 0.1                        # m
    sigma_b: float = float(np.deg2rad(2.0))     # rad
    dt_odometry: float = 0.1                    # s
    dt_observe: float = 1.0                     # s
    num_loops: float = 1.0
    max_epochs: int = 0                         # > 0 truncates the run

    @property
    def substeps(self) -> int:
        return int(round(self.dt_observe / self.dt_odometry))


class HuangLayout(NamedTuple):
    """Static part (see :class:`jaxsam.simulation.bailey.BaileyLayout`); controls ``(K-1, S, 2)``
    are the true ``(v, omega)``."""

    controls: jax.Array
    truth: jax.Array
    landmarks: jax.Array
    obs_pose: np.ndarray
    obs_landmark: np.ndarray


class HuangData(NamedTuple):
    """One trial: noisy odometry ``(K-1, S, 2)`` and observations ``(n_obs,)`` (m, rad)."""

    controls: jax.Array
    ranges: jax.Array
    bearings: jax.Array


def unicycle_model(x, u, dt):
    """Pose after odometry ``u = (v, omega)`` held ``dt`` s (exact constant turn)."""
    return predict(x, jnp.stack([u[..., 0], jnp.zeros_like(u[..., 0]), u[..., 1]], -1), dt)


def make_layout(cfg: HuangConfig) -> HuangLayout:
    """True circle, landmarks and visibility (set-up outside jit)."""
    for name in ("radius", "speed", "omega", "sigma_v", "sigma_omega", "sigma_r", "sigma_b",
                 "dt_odometry", "dt_observe", "max_range"):
        if not getattr(cfg, name) > 0:
            raise ValueError(f"huang: {name} must be > 0, got {getattr(cfg, name)}")
    if abs(cfg.radius - cfg.speed / cfg.omega) > 1e-6 * cfg.radius:
        raise ValueError(f"huang: radius {cfg.radius} != speed / omega = {cfg.speed / cfg.omega}")
    if abs(cfg.dt_observe / cfg.dt_odometry - cfg.substeps) > 1e-9:
        raise ValueError("huang: dt_observe must be a multiple of dt_odometry")
    S = cfg.substeps
    period = 2 * np.pi / cfg.omega
    K = int(np.floor(cfg.num_loops * period / cfg.dt_observe)) + 1
    if cfg.max_epochs > 0:
        K = min(K, cfg.max_epochs)
    controls = jnp.broadcast_to(jnp.array([cfg.speed, cfg.omega]), (K - 1, S, 2))
    t = np.arange(K) * cfg.dt_observe
    a = cfg.omega * t
    truth = np.stack([cfg.radius * np.sin(a), cfg.radius * (1 - np.cos(a)),
                      np.asarray(wrap_angle(jnp.asarray(a)))], 1)
    th = np.arange(cfg.num_landmarks) * 2 * np.pi / cfg.num_landmarks + np.pi / cfg.num_landmarks
    rad = cfg.radius + cfg.landmark_offset * np.where(np.arange(cfg.num_landmarks) % 2 == 0, 1.0, -1.0)
    lm = np.stack([rad * np.sin(th), cfg.radius - rad * np.cos(th)], 1)
    d = np.hypot(lm[None, :, 0] - truth[:, None, 0], lm[None, :, 1] - truth[:, None, 1])
    vis = (d >= cfg.min_range) & (d <= cfg.max_range)
    vis[0] = False
    p, l = np.nonzero(vis)
    return HuangLayout(controls, jnp.asarray(truth), jnp.asarray(lm), p.astype(np.int32), l.astype(np.int32))


def simulate(key, cfg: HuangConfig, layout: HuangLayout) -> HuangData:
    """One trial's noisy odometry and observations (jit- and vmap-able over ``key``)."""
    return HuangData(*noisy_controls_and_observations(key, layout, [cfg.sigma_v, cfg.sigma_omega], cfg.sigma_r, cfg.sigma_b))
