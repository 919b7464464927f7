"""Seeded simulation of the vertical problem: a vehicle with a suspended body driving over a
2.5D terrain, with two tilted lasers' centre beams, an IMU pitch, a gyro and wheel odometry.

The vehicle drives straight along +x at lateral position ``y`` (paper section IV: the
vertical filter works along the driving direction). Frames and sign conventions as in
:mod:`jaxsam.vertical` (positive pitch = nose down).

Physics (the truth; the filter's model in :mod:`jaxsam.vertical._model` is its discrete
twin except where stated):

- Point wheel contacts on the ground along the path; the rear contact is solved so the
  contacts are exactly ``wheel_dist`` apart; ``alpha`` is the wheel-line pitch.
- A rigid body pivoting at mid-wheelbase on the wheel line, on a torsion spring and damper
  (``Vehicle.spring``, ``Vehicle.damping`` per unit inertia), excited by the terrain
  through ``alpha`` and by a white random torque (``SensorNoise.body``), integrated by
  semi-implicit Euler at the filter's time step.
- The laser positions use the exact rigid-body geometry (the filter uses eq. 17, which
  agrees to first order in the suspension angle: < 0.1 mm here). Centre-beam ranges are
  ray-cast on the terrain (:func:`jaxsam.simulation.terrain.raycast`), plus Gaussian noise;
  ``inf`` when the beam meets nothing within ``max_range``.
- IMU pitch = body pitch + a constant bias per run (std ``imu_bias``, the "static"
  error) + white noise (``imu`` while moving, the "dynamic" error, the paper's +-2 deg
  taken as 2 sigma; ``imu_rest`` at rest). Gyro = body pitch rate + white noise. Odometry = true advance of the front
  wheel along x + white noise while moving.
- The drive: standstill, a linear speed ramp, then constant speed.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..vertical import model as M
from ..vertical._filter import FilterInputs
from ..vertical._model import DEG, Vehicle
from .terrain import Terrain, height_at, height_gradient, raycast

__all__ = ["DriveConfig", "SensorNoise", "VerticalTruth", "simulate_drive", "truth_states", "SCENARIOS",
           "scenario_terrain",
           "ground_height_along"]


class DriveConfig(NamedTuple):
    """The drive: ``duration`` (s), time step ``dt`` (s), cruise ``speed`` (m/s),
    ``standstill`` (s) at rest first, ``accel_time`` (s) of linear speed ramp, front-wheel
    start ``x_start`` (m) and lateral path ``y`` (m)."""

    duration: float = 60.0
    dt: float = 0.05
    speed: float = 0.5
    standstill: float = 2.0
    accel_time: float = 2.0
    x_start: float = 0.0
    y: float = 0.0

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))


class SensorNoise(NamedTuple):
    """Sensor and disturbance standard deviations of the simulation (SI units, rad).

    ``range`` (m), ``imu_bias`` (rad, constant per run), ``imu`` (rad, white while moving),
    ``imu_rest`` (rad, white at rest), ``gyro``
    (rad/s), ``odometry`` (m/sqrt(s) while moving), ``body`` (random body angular
    acceleration, rad/s^2/sqrt(Hz)), ``max_range`` (m).
    """

    range: float = 0.01
    imu_bias: float = 0.5 * DEG
    imu: float = 1.0 * DEG
    imu_rest: float = 0.05 * DEG
    gyro: float = 0.5 * DEG
    odometry: float = 0.002
    body: float = 0.1
    max_range: float = 8.0


class VerticalTruth(NamedTuple):
    """True trajectory, ``T`` steps (and the initial rest state in ``*_init``).

    Attributes:
        t: ``(T,)`` time (s).
        x_front, z_front: ``(T,)`` front-wheel contact (m).
        x_rear, z_rear: ``(T,)`` rear-wheel contact (m).
        alpha: ``(T,)`` wheel-line pitch (rad).
        theta_r, omega_r, theta_s, omega_s: ``(T,)`` body pitch / rate, suspension / rate.
        bias: ``()`` IMU bias (rad).
        hit_x, hit_z, hit_slope: ``(T, n_lasers)`` where each centre beam meets the ground.
        ranges: ``(T, n_lasers)`` noise-free ranges (m; ``inf`` = no hit).
        x_init: ``()`` front-wheel position at step -1 (m).
    """

    t: Array
    x_front: Array
    z_front: Array
    x_rear: Array
    z_rear: Array
    alpha: Array
    theta_r: Array
    omega_r: Array
    theta_s: Array
    omega_s: Array
    bias: Array
    hit_x: Array
    hit_z: Array
    hit_slope: Array
    ranges: Array
    x_init: Array


def ground_height_along(terrain: Terrain, x: Array, y: float) -> Array:
    """Terrain height (m) along the path ``y`` at along-track positions ``x`` (any shape)."""
    x = jnp.asarray(x, dtype=float)
    xy = jnp.stack([x, jnp.full_like(x, y)], axis=-1)
    return height_at(terrain, xy)


def _speed_profile(drive: DriveConfig, t):
    ramp = jnp.clip((t - drive.standstill) / max(drive.accel_time, 1e-9), 0.0, 1.0)
    return drive.speed * ramp


def _position(drive: DriveConfig, t):
    """Distance travelled at time ``t`` (closed form of the ramp profile)."""
    ta = max(drive.accel_time, 1e-9)
    tt = jnp.clip(t - drive.standstill, 0.0, None)
    in_ramp = 0.5 * drive.speed * tt ** 2 / ta
    after = 0.5 * drive.speed * ta + drive.speed * (tt - ta)
    return drive.x_start + jnp.where(tt < ta, in_ramp, after)


def _rear_contact(terrain, vehicle, x_f, y, iters=5):
    b = vehicle.wheel_dist
    z_f = ground_height_along(terrain, x_f, y)
    x_r = x_f - b
    for _ in range(iters):
        z_r = ground_height_along(terrain, x_r, y)
        sa = jnp.clip((z_r - z_f) / b, -0.99, 0.99)
        x_r = x_f - b * jnp.sqrt(1.0 - sa ** 2)
    z_r = ground_height_along(terrain, x_r, y)
    alpha = jnp.arcsin(jnp.clip((z_r - z_f) / b, -0.99, 0.99))
    return x_r, z_r, z_f, alpha


def _laser_world(vehicle, x_f, z_f, alpha, theta_r, i):
    """Exact rigid-body laser position (world x, z) and beam depression angle."""
    b = vehicle.wheel_dist
    mount = np.asarray(vehicle.laser_mount)[i]
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    ct, st = jnp.cos(theta_r), jnp.sin(theta_r)
    # pivot at mid-wheelbase on the wheel line: F + R(alpha) [-b/2, 0, 0]
    px = x_f - 0.5 * b * ca
    pz = z_f + 0.5 * b * sa
    vx, vz = 0.5 * b + mount[0], mount[1]  # laser relative to the pivot, body frame
    lx = px + ct * vx + st * vz
    lz = pz - st * vx + ct * vz
    beta = theta_r + float(np.asarray(vehicle.laser_tilt)[i])
    return lx, lz, beta


def simulate_drive(key: Array, terrain: Terrain, vehicle: Vehicle,
                   drive: DriveConfig = DriveConfig(), noise: SensorNoise = SensorNoise(),
                   *, n_steps_ray: int = 192) -> tuple[VerticalTruth, FilterInputs]:
    """Simulate one drive; returns the truth and the filter's inputs (jit/vmap over ``key``).

    Args:
        key: ``jax.random`` key (everything random derives from it).
        terrain: the ground.
        vehicle: geometry and suspension (shared with the filter).
        drive: speed profile and path.
        noise: sensor noise and the body disturbance.
        n_steps_ray: ray-march steps per beam (static).
    """
    T = drive.n_steps
    dt = drive.dt
    nl = vehicle.n_lasers
    k_body, k_bias, k_imu, k_gyro, k_rng, k_odo = jax.random.split(key, 6)
    t = dt * jnp.arange(-1, T)  # step -1 is the initial rest state
    x_f = _position(drive, t)
    x_r, z_r, z_f, alpha = _rear_contact(terrain, vehicle, x_f, drive.y)
    alpha_rate = jnp.concatenate([jnp.zeros(1), jnp.diff(alpha) / dt])

    K, C = vehicle.spring, vehicle.damping
    w = noise.body * jnp.sqrt(dt) * jax.random.normal(k_body, (T,))

    def body(carry, inp):
        th_r, om_r, a_prev, ad_prev = carry
        a, ad, wk = inp
        th_s, om_s = th_r - a_prev, om_r - ad_prev
        om_r2 = om_r + dt * (-K * th_s - C * om_s) + wk
        th_r2 = th_r + dt * om_r2
        return (th_r2, om_r2, a, ad), (th_r2, om_r2, th_r2 - a, om_r2 - ad)

    carry0 = (alpha[0], jnp.zeros(()), alpha[0], jnp.zeros(()))
    _, (th_r, om_r, th_s, om_s) = jax.lax.scan(body, carry0, (alpha[1:], alpha_rate[1:], w))

    xs, zs_f, a_now = x_f[1:], z_f[1:], alpha[1:]
    origins, dirs, betas = [], [], []
    for i in range(nl):
        lx, lz, beta = _laser_world(vehicle, xs, zs_f, a_now, th_r, i)
        origins.append(jnp.stack([lx, jnp.full_like(lx, drive.y), lz], axis=-1))
        dirs.append(jnp.stack([jnp.cos(beta), jnp.zeros_like(beta), -jnp.sin(beta)], axis=-1))
        betas.append(beta)
    o = jnp.stack(origins, axis=1).reshape(T * nl, 3)
    d = jnp.stack(dirs, axis=1).reshape(T * nl, 3)
    rng_true = raycast(terrain, o, d, noise.max_range, n_steps=n_steps_ray).reshape(T, nl)
    hit = jnp.isfinite(rng_true)
    r0 = jnp.where(hit, rng_true, 0.0)
    o3 = o.reshape(T, nl, 3)
    d3 = d.reshape(T, nl, 3)
    hit_x = o3[..., 0] + r0 * d3[..., 0]
    hit_z = o3[..., 2] + r0 * d3[..., 2]
    hit_xy = jnp.stack([hit_x, jnp.full_like(hit_x, drive.y)], axis=-1)
    hit_slope = height_gradient(terrain, hit_xy)[..., 0]

    bias = noise.imu_bias * jax.random.normal(k_bias, ())
    dx_true = jnp.diff(x_f)
    moving = dx_true > 0
    imu_sigma = jnp.where(moving, noise.imu, noise.imu_rest)
    imu = th_r + bias + imu_sigma * jax.random.normal(k_imu, (T,))
    gyro = om_r + noise.gyro * jax.random.normal(k_gyro, (T,))
    ranges = rng_true + noise.range * jax.random.normal(k_rng, (T, nl))
    dx = dx_true + jnp.where(moving, noise.odometry * jnp.sqrt(dt), 0.0) * jax.random.normal(
        k_odo, (T,))

    truth = VerticalTruth(t=t[1:], x_front=xs, z_front=zs_f, x_rear=x_r[1:], z_rear=z_r[1:],
                          alpha=a_now, theta_r=th_r, omega_r=om_r, theta_s=th_s, omega_s=om_s,
                          bias=bias, hit_x=hit_x, hit_z=hit_z, hit_slope=hit_slope,
                          ranges=rng_true, x_init=x_f[0])
    inputs = FilterInputs(dx=dx, ranges=ranges, imu_pitch=imu, gyro_rate=gyro,
                          dt=jnp.asarray(dt))
    return truth, inputs


def truth_states(truth: VerticalTruth) -> Float[Array, "T n"]:
    """The true filter state per step, in the order of ``jaxsam.vertical.state_names``.

    Ground states are where the true beam meets the ground, relative to the true
    front-wheel contact (``h``) and along x from it (``d``); NaN (undefined) at the steps
    where the beam meets nothing within range, which the filter's NEES leaves out
    (``FilterOutput.nees_dof``). (They were the laser's own position there: on rough ground,
    where 0.3% of the ground states have no return, that put the CLI's ANEES at 255 instead of
    78, 200 runs.)
    """
    T, nl = truth.hit_x.shape
    cols = [truth.theta_r, truth.omega_r, truth.theta_s, truth.omega_s,
            jnp.broadcast_to(truth.bias, (T,))]
    for i in range(nl):
        hit = jnp.isfinite(truth.ranges[:, i])
        cols += [jnp.where(hit, c, jnp.nan) for c in
                 (truth.hit_x[:, i] - truth.x_front, truth.hit_z[:, i] - truth.z_front,
                  truth.hit_slope[:, i])]
    return jnp.stack(cols, axis=1)


SCENARIOS = ("corridor", "curb", "rough")


def scenario_terrain(scenario: str, key: Array, *, terrain_sigma: float = 0.03,
                     terrain_length: float = 0.3):
    """The terrain of a named scenario and the lateral path ``y`` (m) the vehicle drives.

    ``corridor``: paper Fig. 14-17; ``curb``: a road with a curb and gravel (Fig. 18-19)
    on a gentle grade; ``rough``: a Gaussian height field of std ``terrain_sigma`` (m) and
    correlation length ``terrain_length`` (m) (:func:`jaxsam.simulation.terrain.rough`;
    jit- and vmap-able over ``key``, one terrain per run).
    """
    from . import terrain as T
    if scenario == "corridor":
        return T.corridor(), 0.0
    if scenario == "curb":
        k1, k2 = jax.random.split(key)
        extent = (-2.0, 38.0, -5.0, 5.0)
        road = T.curb_road(k1, extent=extent)
        xs, _ = T.node_coordinates(road)
        grade = T.corridor_profile(xs, start=8.0, up_length=6.0, up_slope_deg=1.5,
                                   plateau_length=5.0, steep_length=4.0, steep_slope_deg=-2.5,
                                   blend=1.0)
        grade_t = T.Terrain(jnp.broadcast_to(grade[:, None], road.heights.shape),
                            road.origin, road.resolution)
        texture = T.rough(k2, extent=extent, sigma=0.002, correlation_length=0.3)
        return T.combine(road, grade_t, texture), 0.0
    if scenario == "rough":
        return T.rough(key, extent=(-2.0, 38.0, -1.0, 1.0), sigma=terrain_sigma,
                       correlation_length=terrain_length), 0.0
    raise ValueError(f"unknown scenario {scenario!r}; choose from {SCENARIOS}")
