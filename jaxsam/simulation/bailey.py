"""Tim Bailey's EKF-SLAM simulator setup (Bailey, Nieto, Guivant, Stevens, Nebot, IROS 2006).

A car-like vehicle (bicycle model, wheelbase ``B``) drives a loop of waypoints at constant
speed ``V``, steered by Bailey's ``compute_steering`` law (turn towards the current waypoint
at most ``rate_steer`` rad/s, steering angle at most ``max_steer``). Controls ``(V, G)``
(m/s, rad) come every ``dt_control`` s; the vehicle model over one control period is::

    x'   = x + V dt cos(G + psi)
    y'   = y + V dt sin(G + psi)
    psi' = psi + V dt sin(G) / B

As in Bailey's simulator, the true vehicle follows the noise-free controls (so the truth
is the same in every trial) and the estimator receives them corrupted by white noise
``N(0, diag(sigma_v^2, sigma_g^2))`` per control period. Every ``dt_observe`` s it observes
the range (m) and bearing (rad) of every landmark within ``max_range`` in front of it
(``|bearing| < 90 deg``, Bailey's ``get_visible_landmarks``), with noise ``sigma_r``,
``sigma_b``. Visibility is decided on the (deterministic) true trajectory, so every trial
has the same data association and shapes: one compile serves a Monte Carlo batch.

The waypoint loop and the landmarks are ours (Bailey's example map is not bundled): a
rounded-rectangle loop with landmarks scattered on both sides of it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import wrap_angle
from .sensors import noisy_controls_and_observations

__all__ = ["BaileyConfig", "BaileyLayout", "BaileyData", "vehicle_model", "make_layout", "simulate"]


class BaileyConfig(NamedTuple):
    """Configuration (SI units, radians). Defaults: Bailey's simulator values."""

    speed: float = 3.0                          # V (m/s)
    sigma_v: float = 0.3                        # m/s
    sigma_g: float = float(np.deg2rad(3.0))     # steering noise (rad)
    wheelbase: float = 4.0                      # B (m)
    max_range: float = 30.0                     # m
    sigma_r: float = 0.1                        # m
    sigma_b: float = float(np.deg2rad(1.0))     # rad
    dt_control: float = 0.025                   # s
    dt_observe: float = 0.2                     # s (a multiple of dt_control)
    max_steer: float = float(np.deg2rad(30.0))  # rad
    rate_steer: float = float(np.deg2rad(20.0)) # rad/s
    waypoint_radius: float = 1.0                # m, a waypoint counts as reached within it
    loop_size: tuple = (60.0, 40.0)             # width, height of the waypoint loop (m)
    num_loops: float = 1.0                      # laps driven (fractions allowed)
    landmark_spacing: float = 10.0              # m between landmarks along the loop (per side)
    landmark_offset: tuple = (4.0, 12.0)        # min, max distance of a landmark from the loop (m)
    max_epochs: int = 0                         # > 0 truncates the run to this many observation epochs
    seed: int = 0                               # layout seed (landmark jitter)

    @property
    def substeps(self) -> int:
        n = self.dt_observe / self.dt_control
        return int(round(n))


class BaileyLayout(NamedTuple):
    """Static part: true controls, truth at the observation epochs, landmarks, visibility.

    Attributes:
        controls: ``(K-1, S, 2)`` true ``(V, G)`` of the ``S`` control periods between epochs.
        truth: ``(K, 3)`` true poses at the observation epochs (epoch 0 = start).
        landmarks: ``(M, 2)`` true landmark positions (m).
        obs_pose, obs_landmark: ``(n_obs,)`` numpy ints: epoch and landmark of each
            observation, sorted by epoch (epoch 0 has none).
        waypoints: ``(W, 2)`` the loop.
    """

    controls: jax.Array
    truth: jax.Array
    landmarks: jax.Array
    obs_pose: np.ndarray
    obs_landmark: np.ndarray
    waypoints: np.ndarray


class BaileyData(NamedTuple):
    """One trial: noisy controls ``(K-1, S, 2)`` and observations ``(n_obs,)`` (m, rad)."""

    controls: jax.Array
    ranges: jax.Array
    bearings: jax.Array


def vehicle_model(x, u, dt, wheelbase):
    """Bailey's ``vehicle_model``: pose ``(3,)`` after control ``u = (V, G)`` for ``dt`` s."""
    v, g = u[..., 0], u[..., 1]
    return jnp.stack([x[..., 0] + v * dt * jnp.cos(g + x[..., 2]),
                      x[..., 1] + v * dt * jnp.sin(g + x[..., 2]),
                      wrap_angle(x[..., 2] + v * dt * jnp.sin(g) / wheelbase)], -1)


def _waypoints(cfg: BaileyConfig) -> np.ndarray:
    w, h = cfg.loop_size
    r = 0.2 * min(w, h)
    pts = []
    corners = [(w, 0.0, -np.pi / 2), (w, h, 0.0), (0.0, h, np.pi / 2), (0.0, 0.0, np.pi)]
    # corners counter-clockwise, each rounded with three points
    for cx, cy, a0 in corners:
        ox = cx - r if cx > 0 else cx + r
        oy = cy + r if cy == 0 else cy - r
        for a in a0 + np.array([0.0, np.pi / 4, np.pi / 2]):
            pts.append((ox + r * np.cos(a), oy + r * np.sin(a)))
    return np.asarray(pts)


def _drive(cfg: BaileyConfig, waypoints: np.ndarray):
    """Bailey's steering law on the true vehicle (one-off set-up, numpy, outside jit)."""
    dt, S = cfg.dt_control, cfg.substeps
    x = np.zeros(3)
    g = 0.0
    iwp = 0
    n_wp = len(waypoints)
    total_wp = int(np.ceil(cfg.num_loops * n_wp))
    xs, us = [x.copy()], []
    reached = 0
    while reached < total_wp:
        cwp = waypoints[iwp % n_wp]
        d = cwp - x[:2]
        if d @ d < cfg.waypoint_radius ** 2:
            reached += 1
            iwp += 1
            continue
        dg = np.arctan2(np.sin(np.arctan2(d[1], d[0]) - x[2] - g), np.cos(np.arctan2(d[1], d[0]) - x[2] - g))
        dg = np.clip(dg, -cfg.rate_steer * dt, cfg.rate_steer * dt)
        g = float(np.clip(g + dg, -cfg.max_steer, cfg.max_steer))
        u = np.array([cfg.speed, g])
        x = np.array([x[0] + cfg.speed * dt * np.cos(g + x[2]), x[1] + cfg.speed * dt * np.sin(g + x[2]),
                      np.arctan2(np.sin(x[2] + cfg.speed * dt * np.sin(g) / cfg.wheelbase),
                                 np.cos(x[2] + cfg.speed * dt * np.sin(g) / cfg.wheelbase))])
        us.append(u)
        xs.append(x.copy())
        if len(us) > 10 ** 6:
            raise ValueError("bailey: the vehicle never reaches its waypoints (check loop_size)")
    n = (len(us) // S) * S
    if cfg.max_epochs > 0:
        n = min(n, (cfg.max_epochs - 1) * S)
    us = np.asarray(us[:n]).reshape(-1, S, 2)
    truth = np.asarray(xs[:n + 1])[::S]
    return us, truth


def _landmarks(cfg: BaileyConfig, waypoints: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(cfg.seed)
    loop = np.concatenate([waypoints, waypoints[:1]], 0)
    seg = np.diff(loop, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    s = np.arange(0.0, length.sum(), cfg.landmark_spacing) + 0.5 * cfg.landmark_spacing
    cum = np.concatenate([[0.0], np.cumsum(length)])
    out = []
    for si in s:
        i = min(np.searchsorted(cum, si, side="right") - 1, len(seg) - 1)
        t = (si - cum[i]) / length[i]
        p = loop[i] + t * seg[i]
        nrm = np.array([-seg[i, 1], seg[i, 0]]) / length[i]
        for side in (1.0, -1.0):
            off = rng.uniform(*cfg.landmark_offset)
            along = rng.uniform(-0.3, 0.3) * cfg.landmark_spacing
            out.append(p + side * off * nrm + along * seg[i] / length[i])
    return np.asarray(out)


def make_layout(cfg: BaileyConfig) -> BaileyLayout:
    """Waypoints, true run, landmarks and visibility (numpy set-up, outside jit)."""
    if cfg.speed <= 0 or cfg.wheelbase <= 0 or cfg.max_range <= 0:
        raise ValueError("bailey: speed, wheelbase and max_range must be > 0")
    for name in ("sigma_v", "sigma_g", "sigma_r", "sigma_b", "dt_control", "dt_observe"):
        if not getattr(cfg, name) > 0:
            raise ValueError(f"bailey: {name} must be > 0, got {getattr(cfg, name)}")
    if abs(cfg.dt_observe / cfg.dt_control - cfg.substeps) > 1e-9:
        raise ValueError("bailey: dt_observe must be a multiple of dt_control")
    wp = _waypoints(cfg)
    us, truth = _drive(cfg, wp)
    lm = _landmarks(cfg, wp)
    dx = lm[None, :, 0] - truth[:, None, 0]
    dy = lm[None, :, 1] - truth[:, None, 1]
    ahead = dx * np.cos(truth[:, None, 2]) + dy * np.sin(truth[:, None, 2]) > 0
    vis = ahead & (dx ** 2 + dy ** 2 < cfg.max_range ** 2)
    vis[0] = False
    p, l = np.nonzero(vis)
    return BaileyLayout(jnp.asarray(us), jnp.asarray(truth), jnp.asarray(lm), p.astype(np.int32),
                        l.astype(np.int32), wp)


def simulate(key, cfg: BaileyConfig, layout: BaileyLayout) -> BaileyData:
    """One trial's noisy controls and observations (jit- and vmap-able over ``key``)."""
    return BaileyData(*noisy_controls_and_observations(key, layout, [cfg.sigma_v, cfg.sigma_g], cfg.sigma_r, cfg.sigma_b))
