"""Vehicle geometry, noise parameters and the EKF's process and measurement models.

Frames: the vertical problem lives in the vertical plane through the driving direction.
``x`` is forward (the along-track distance from wheel odometry), ``z`` up, metres.
Angles in radians, **positive pitch = nose down** (paper Fig. 16: "a negative angle means
upwards slope"); ``R_p`` is the paper's pitch rotation (eq. 19), which turns the forward
axis ``[1, 0, 0]`` into ``[cos t, 0, -sin t]``.

State (``STATE_NAMES``, ``n = 5 + 3 * n_lasers``; index helpers below)::

    theta_r, omega_r    body pitch (rad) and rate (rad/s)
    theta_s, omega_s    suspension angle (rad, body relative to the wheel line) and rate
    bias                IMU pitch bias (rad)                                  [our addition]
    d_i, h_i, s_i       per laser i: horizontal distance (m) from the front-wheel contact to
                        the point where the centre beam meets the ground, the ground height
                        there relative to the front-wheel contact (m), and the ground slope
                        dz/dx there (rise over run)

The wheel-line pitch is ``alpha = theta_r - theta_s`` (eq. 23).

Choices made where the paper (and MODEL.md) is vague, in one place:

1. **Heights are relative to the front-wheel contact** ``z_f``. The absolute vehicle height
   is unobservable (no sensor measures it); it is dead-reckoned outside the state from
   the grid heights under the front wheel (the wheel stands on the ground the lasers
   mapped; per step, the secant of the grid heights it rolls over). Where the wheel crosses
   from one cell to the next, that secant is the difference of two cells written at
   different times, often by different lasers: both cells' height variances and the
   dead-reckoning variance accrued between the two writes are process noise of that step,
   on ``z_f`` and on every ``h_i`` (which are relative to it). Grid heights are stored
   absolute and, when read back, are assumed to share the current ``z_f`` error (common
   mode), so they only inform relative states; the ``z_f`` error accumulated since the
   write is added to their variance. This keeps the filter consistent with an unobservable,
   drifting absolute height.
2. **The hit distance d_i is a state.** Eq. 15-22 with ``D = [d_i, 0, h_i]`` then hold
   exactly for the true state, so both the range row (``l_x = range``) and the zero
   z-component pseudo-measurement (``l_z = 0``, eq. 22) are informative and consistent.
   With ``d_i`` fixed at a grid cell instead, the model is wrong to first order in the
   pitch error (centimetres for a shallow beam). Slope enters only the prediction: the
   element point moves to where the predicted beam meets the element's ground line.
3. **IMU bias state.** The IMU's static error (~0.5 deg) is modelled as a slowly walking
   bias; its dynamic error (~2 deg, taken as 2 sigma) as white noise while moving (a much
   smaller ``imu_rest`` at rest). The bias is observable only at rest on the known level
   start patch (see ``Prior``); while moving it is indistinguishable from a ground slope,
   so by default the filter keeps it as a Schmidt "consider" state there
   (``FilterConfig.schmidt_bias``).
4. **Suspension** (eq. 17): a torsion spring and damper at mid-wheelbase between the body
   and a massless wheel frame that follows the ground: ``I th_r'' = -k th_s - c th_s'``
   with ``th_s = th_r - alpha``; the wheel-line rate ``alpha'`` is predicted from the grid
   slopes under the two wheels. Semi-implicit Euler, the same discretisation as the
   simulator. The laser mount uses eq. 17 (first order in ``theta_s``).
5. **Grid values carry their bias error.** A height or slope stored in the grid was
   computed with the bias estimate of its time, and the bias is constant, so its error is
   correlated with the current state. Each cell stores the regression coefficient of its
   error on the bias error (``P_hb / P_bb``) and the bias estimate at write time; when read
   back, the measurement model includes ``-coef * bias`` and the noise is the residual
   variance (a Schmidt-style "consider" correction). Without it the rear-wheel and grid
   rows feed the filter's own bias error back as information, and it becomes overconfident.
   The front wheel's dead-reckoned height has such a coefficient too, and it grows with the
   distance driven: the lasers write the ground with the filter's pitch, so the whole map
   tilts with the pitch error (``FilterConfig.map_tilt``).
6. **Rear wheel** (eq. 23): the rear-wheel height predicted from the front one,
   ``z_f + b sin(theta_r - theta_s)``, is compared with the grid height under the rear
   wheel (written earlier by the lasers).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

DEG = np.pi / 180.0

ROBOT_NAMES = ("theta_r", "omega_r", "theta_s", "omega_s", "bias")
N_ROBOT = len(ROBOT_NAMES)
I_THETA_R, I_OMEGA_R, I_THETA_S, I_OMEGA_S, I_BIAS = range(N_ROBOT)


def state_size(n_lasers: int) -> int:
    return N_ROBOT + 3 * n_lasers


def i_d(i):
    """Index of laser ``i``'s hit distance in the state."""
    return N_ROBOT + 3 * i


def i_h(i):
    """Index of laser ``i``'s relative ground height in the state."""
    return N_ROBOT + 3 * i + 1


def i_s(i):
    """Index of laser ``i``'s ground slope in the state."""
    return N_ROBOT + 3 * i + 2


def state_names(n_lasers: int) -> tuple[str, ...]:
    out = list(ROBOT_NAMES)
    for i in range(n_lasers):
        out += [f"d_{i}", f"h_{i}", f"s_{i}"]
    return tuple(out)


def rot_pitch(t: Float[Array, ""]) -> Float[Array, "3 3"]:
    """Paper eq. 19: ``R_p(t) = [[cos t, 0, sin t], [0, 1, 0], [-sin t, 0, cos t]]``."""
    c, s = jnp.cos(t), jnp.sin(t)
    z, o = jnp.zeros_like(t), jnp.ones_like(t)
    return jnp.stack([jnp.stack([c, z, s]), jnp.stack([z, o, z]), jnp.stack([-s, z, c])])


class Vehicle(eqx.Module):
    """Vehicle geometry and suspension (defaults: a wheel-chair-sized platform, paper Fig. 1).

    Attributes:
        wheel_dist: wheel base ``b`` (m), front to rear contact.
        laser_mount: ``(n_lasers, 2)`` laser position ``[x, z]`` relative to the front-wheel
            contact when level (``L_h`` of eq. 17), m. Laser 0 should be the nearest-looking.
        laser_tilt: ``(n_lasers,)`` downward tilt ``theta_l`` of each laser (rad, > 0).
        spring: torsion-spring stiffness over body inertia ``k / I`` (1/s^2).
        damping: damper over inertia ``c / I`` (1/s).
    """

    wheel_dist: float = 0.6
    laser_mount: Float[Array, "n 2"] = eqx.field(
        default_factory=lambda: np.array([[0.10, 0.60], [0.10, 0.70]]), converter=np.asarray)
    laser_tilt: Float[Array, "n"] = eqx.field(
        default_factory=lambda: np.array([25.0, 15.0]) * DEG, converter=np.asarray)
    spring: float = (2 * np.pi * 1.2) ** 2
    damping: float = 2 * 0.15 * (2 * np.pi * 1.2)

    def __check_init__(self):
        mount = np.asarray(self.laser_mount)
        tilt = np.asarray(self.laser_tilt)
        if mount.ndim != 2 or mount.shape[1] != 2:
            raise ValueError(f"Vehicle.laser_mount must have shape (n_lasers, 2), got {mount.shape}")
        if tilt.shape != (mount.shape[0],):
            raise ValueError(f"Vehicle.laser_tilt must have shape ({mount.shape[0]},) to match "
                             f"laser_mount, got {tilt.shape}")
        if not np.all(np.isfinite(mount)) or not np.all(np.isfinite(tilt)):
            raise ValueError("Vehicle laser_mount / laser_tilt contain NaN or inf")
        if np.any(tilt <= 0) or np.any(tilt >= np.pi / 2):
            raise ValueError(f"Vehicle.laser_tilt must be in (0, pi/2) rad (pointing down, so "
                             f"the centre beam meets level ground); got {tilt.tolist()}")
        if np.any(mount[:, 1] <= 0):
            raise ValueError(f"Vehicle laser heights (laser_mount[:, 1]) must be > 0 m, "
                             f"got {mount[:, 1].tolist()}")
        if not (self.wheel_dist > 0 and self.spring > 0 and self.damping >= 0):
            raise ValueError(f"Vehicle needs wheel_dist > 0, spring > 0, damping >= 0; got "
                             f"{self.wheel_dist}, {self.spring}, {self.damping}")

    @property
    def n_lasers(self) -> int:
        return int(self.laser_mount.shape[0])

    def nominal_hit_distance(self) -> np.ndarray:
        """Hit distances (m) on level ground with the vehicle level, per laser."""
        m = np.asarray(self.laser_mount)
        return m[:, 0] + m[:, 1] / np.tan(np.asarray(self.laser_tilt))


class NoiseParams(NamedTuple):
    """Filter noise parameters: standard deviations (SI units, radians), all > 0.

    Use ``NoiseParams.from_log`` / ``.log()`` to optimise ``log sigma`` (unconstrained).

    Attributes:
        range: laser range noise (m); SICK LMS200 ~ 0.01.
        pseudo: the zero z-component pseudo-measurement of eq. 22 (m): beam width and
            the ground not being a line over the footprint.
        imu: IMU pitch white noise while moving (rad), the dynamic error.
        imu_rest: IMU pitch white noise at rest (rad); the static error is the bias.
        gyro: gyro pitch-rate noise (rad/s).
        wheel: rear-wheel contact model error of eq. 23 (m), added to the grid variance.
        grid: floor added to the variance of any grid height read back (m), for the
            correlations the grid does not store.
        body: white angular-acceleration noise on the body (rad/s^2/sqrt(Hz)).
        alpha_rate: error of the wheel-line rate predicted from the grid (rad/s).
        slope: ground-slope random walk (1/sqrt(m)) along the ground. 0.02 is the slope
            change per metre of the corridor (paper Fig. 14-17): its variogram
            ``E[(s(x + D) - s(x))^2] / D`` is 0.018^2-0.021^2 at lags ``D`` of 0.3-1 m (beyond its
            kinks' 0.3 m blend: two 2 deg and two 5 deg changes over 38 m); the curb's is
            0.014^2-0.019^2. Before issue 15's eleventh pass it was 0.1, set for the kinks
            alone: 25x the variance the corridor has, and the slopes' NEES was 0.5-0.6. Rough
            ground matches it to its field instead (:func:`roughness_noise`).
        height: ground-height random walk beyond the line model (m/sqrt(m)).
        bias: IMU-bias random walk (rad/sqrt(s)).
    """

    range: float | Array = 0.01
    pseudo: float | Array = 0.003
    imu: float | Array = 1.0 * DEG
    imu_rest: float | Array = 0.05 * DEG
    gyro: float | Array = 0.5 * DEG
    wheel: float | Array = 0.003
    grid: float | Array = 0.002
    body: float | Array = 0.1
    alpha_rate: float | Array = 0.03
    slope: float | Array = 0.02
    height: float | Array = 0.002
    bias: float | Array = 0.01 * DEG

    @classmethod
    def from_log(cls, log_params: "NoiseParams") -> "NoiseParams":
        return cls(*[jnp.exp(v) for v in log_params])

    def log(self) -> "NoiseParams":
        return NoiseParams(*[jnp.log(jnp.asarray(v, dtype=float)) for v in self])

    def check(self) -> "NoiseParams":
        """Raise ``ValueError`` naming any non-positive or non-finite sigma (concrete values)."""
        for name, v in zip(self._fields, self):
            if isinstance(v, jax.core.Tracer):
                continue
            a = np.asarray(v, dtype=float)
            if not np.all(np.isfinite(a)) or np.any(a <= 0):
                raise ValueError(f"NoiseParams.{name} must be finite and > 0, got {a}")
        return self


# --------------------------------------------------------------------------- geometry


def laser_origin(vehicle: Vehicle, theta_r, theta_s, i: int) -> Float[Array, "3"]:
    """Laser ``i`` position relative to the front-wheel contact, world axes (eq. 17-18)."""
    mount = jnp.asarray(vehicle.laser_mount)[i]
    lh = jnp.stack([mount[0], 0.0 * mount[0], mount[1] - 0.5 * vehicle.wheel_dist * theta_s])
    return rot_pitch(theta_r) @ lh


def laser_vector(vehicle: Vehicle, theta_r, theta_s, d, h, i: int) -> Float[Array, "3"]:
    """Eq. 22: the hit point in the frame of laser ``i``, ``l = R_p(-(th_l + th_r)) (D - L_m)``.

    ``D = [d, 0, h]`` is the hit point relative to the front-wheel contact (eq. 15). For the
    true state ``l = [range, 0, 0]``: ``l[0]`` is the predicted range, ``l[2]`` must be zero.
    """
    tilt = jnp.asarray(vehicle.laser_tilt)[i]
    D = jnp.stack([d, 0.0 * d, h])
    return rot_pitch(-(tilt + theta_r)) @ (D - laser_origin(vehicle, theta_r, theta_s, i))


#: smallest angle (rad) between a centre beam and the ground line that the filter accepts
MIN_INCIDENCE = 6.0 * DEG


def incidence(vehicle: Vehicle, theta_r, slope, i: int):
    """Angle (rad) between laser ``i``'s centre beam and a ground line of ``slope`` (dz/dx)
    it meets: ``theta_r + theta_l + atan(slope)`` (beam depression plus the ground's rise)."""
    return theta_r + jnp.asarray(vehicle.laser_tilt)[i] + jnp.arctan(slope)


def beam_ground_intersection(vehicle: Vehicle, theta_r, theta_s, qx, qz, slope, i: int,
                             min_incidence: float = MIN_INCIDENCE):
    """Where laser ``i``'s centre beam meets the ground line through ``(qx, qz)`` of ``slope``.

    Coordinates relative to the front-wheel contact (m). Returns ``(d, h, rng, ok)``: hit
    distance, hit height, range along the beam, and whether the beam meets the line ahead
    at an incidence of at least ``min_incidence`` (rad). The denominator
    ``sin(beta) + s cos(beta) = sqrt(1 + s^2) sin(incidence)``: a grazing beam (a few
    degrees) turns centimetres of ground-model error into metres of hit shift, so it is
    refused here rather than accepted down to a vanishing denominator.
    """
    p = laser_origin(vehicle, theta_r, theta_s, i)
    beta = theta_r + jnp.asarray(vehicle.laser_tilt)[i]
    denom = jnp.sin(beta) + slope * jnp.cos(beta)
    num = p[2] - qz - slope * (p[0] - qx)
    ok = (denom > np.sin(min_incidence) * jnp.sqrt(1.0 + slope * slope)) & (num > 0)
    rng = num / jnp.where(ok, denom, 1.0)
    d = p[0] + rng * jnp.cos(beta)
    h = p[2] - rng * jnp.sin(beta)
    return d, h, rng, ok


def rear_wheel_height(vehicle: Vehicle, theta_r, theta_s):
    """Eq. 23: rear-wheel contact height relative to the front one, ``b sin(th_r - th_s)``."""
    return vehicle.wheel_dist * jnp.sin(theta_r - theta_s)


# --------------------------------------------------------------------------- process model


class StepInput(NamedTuple):
    """Per-step inputs of the prediction (computed by the filter from odometry and grid)."""

    dt: Array          # s
    dx: Array          # front-wheel advance (m), odometry
    dz_front: Array    # front-wheel height change (m), from the grid slope under it
    alpha_rate: Array  # wheel-line pitch rate (rad/s), from the grid slopes under the wheels
    dz_bias: Array = 0.0          # d dz_front / d bias (m/rad): grid slopes' bias regression
    alpha_rate_bias: Array = 0.0  # d alpha_rate / d bias (1/s)
    rate_share: Array = 1.0       # share of the alpha_rate error the suspension rate sees


N_NOISE_ROBOT = 4  # body, alpha_rate, dz_front, bias


def process_noise_size(n_lasers: int) -> int:
    return N_NOISE_ROBOT + 3 * n_lasers


def predict_state(vehicle: Vehicle, x: Array, u: StepInput, w: Array,
                  min_incidence: float = MIN_INCIDENCE) -> tuple[Array, Array]:
    """One prediction step ``x' = f(x, u, w)`` (see the module docstring).

    ``w`` (``process_noise_size``) holds unit-free noise *samples* already scaled:
    ``[body accel * dt, alpha_rate error, dz_front error, bias step, (slope step,
    height step) per laser, footprint shift per laser]``. Returns ``(x', ok)`` with ``ok[i]``
    False where laser ``i``'s predicted beam does not meet its ground line at
    ``min_incidence`` (rad) or more (the element is then only carried along with the
    vehicle, and the filter reacquires it).
    """
    n = vehicle.n_lasers
    k, c = vehicle.spring, vehicle.damping
    th_r, om_r, th_s, om_s, bias = (x[j] for j in range(N_ROBOT))
    om_r2 = om_r + u.dt * (-k * th_s - c * om_s) + w[0]
    th_r2 = th_r + u.dt * om_r2
    # the wheel-line rate error w[1] moves the suspension angle by all of it, its rate by
    # the share rate_share (FilterConfig.alpha_rate_share)
    om_s2 = om_r2 - (u.alpha_rate + u.alpha_rate_bias * bias + u.rate_share * w[1])
    th_s2 = th_s + u.dt * (om_s2 - (1.0 - u.rate_share) * w[1])
    bias2 = bias + w[3]
    dz = u.dz_front + u.dz_bias * bias + w[2]
    out = [th_r2, om_r2, th_s2, om_s2, bias2]
    oks = []
    for i in range(n):
        d, h, s = x[i_d(i)], x[i_h(i)], x[i_s(i)]
        # the ground deviates from the element's line by a height and a slope change
        # before the beam meets it, so the predicted hit stays on the predicted beam
        qx = d - u.dx
        qz = h - dz + w[N_NOISE_ROBOT + 2 * i + 1]
        s2 = s + w[N_NOISE_ROBOT + 2 * i]
        d2, h2, _, ok = beam_ground_intersection(vehicle, th_r2, th_s2, qx, qz, s2, i,
                                                 min_incidence)
        d2 = jnp.where(ok, d2, qx)
        h2 = jnp.where(ok, h2, qz)
        # the beam footprint: the hit may lie a little off the centre line, along the ground
        wd = w[N_NOISE_ROBOT + 2 * n + i]
        out += [d2 + wd, h2 + s2 * wd, s2]
        oks.append(ok)
    return jnp.stack(out), jnp.stack(oks)


def process_noise_std(params: NoiseParams, u: StepInput, moved: Array, dz_var: Array,
                      alpha_var: Array, footprint: float | Array | None = None) -> Array:
    """Standard deviations of the entries of ``w`` for one step.

    ``moved`` (``(n_lasers,)``, m) is how far each element point moved along the ground
    (slope and height random walks scale with it); ``dz_var`` and ``alpha_var`` are the
    variances of the grid-derived inputs; ``footprint`` (m, scalar or ``(n_lasers,)``) the
    std of the hit's offset along the ground from the centre beam per step (``None``:
    ``params.pseudo``, as before issue 15's sixth pass; the filter passes
    ``FilterConfig.footprint`` times each beam's range / sin(incidence)).
    """
    moved = jnp.abs(moved) + 0.005  # floor: the beam footprint is never a point on a line
    robot = jnp.stack([
        params.body * jnp.sqrt(u.dt),
        # the wheel-line rate is predicted from the grid slopes times the speed: at rest it
        # is exactly zero (the wheels stand still), so its error is only applied while moving
        jnp.where(u.dx != 0.0, jnp.sqrt(params.alpha_rate ** 2 + alpha_var), 0.0),
        jnp.sqrt(dz_var + 1e-12),
        params.bias * jnp.sqrt(u.dt),
    ])
    ground = jnp.stack([params.slope * jnp.sqrt(moved), params.height * jnp.sqrt(moved)],
                       axis=-1).reshape(-1)
    fp = params.pseudo if footprint is None else footprint
    return jnp.concatenate([robot, ground, jnp.broadcast_to(fp, moved.shape)])


# --------------------------------------------------------------------------- measurements

#: Measurement rows: per laser (range, pseudo) then IMU, gyro, rear wheel, grid per laser.


def measurement_size(n_lasers: int) -> int:
    return 2 * n_lasers + 3 + n_lasers


def measure(vehicle: Vehicle, x: Array) -> Array:
    """Predicted measurement vector ``h(x)`` (rows as in ``measurement_labels``).

    Per laser ``l_x`` (range, m) and ``l_z`` (eq. 22, m, measured as 0); IMU pitch
    ``theta_r + bias`` (rad); gyro ``omega_r`` (rad/s); rear-wheel relative height (eq. 23,
    m); per laser the element's relative height ``h_i`` (m), compared with the grid.
    """
    n = vehicle.n_lasers
    th_r, om_r, th_s = x[I_THETA_R], x[I_OMEGA_R], x[I_THETA_S]
    rows = []
    for i in range(n):
        l = laser_vector(vehicle, th_r, th_s, x[i_d(i)], x[i_h(i)], i)
        rows += [l[0], l[2]]
    rows += [th_r + x[I_BIAS], om_r, rear_wheel_height(vehicle, th_r, th_s)]
    rows += [x[i_h(i)] for i in range(n)]
    return jnp.stack(rows)


def measurement_labels(n_lasers: int) -> tuple[str, ...]:
    out = []
    for i in range(n_lasers):
        out += [f"range_{i}", f"pseudo_{i}"]
    out += ["imu", "gyro", "rear_wheel"]
    out += [f"grid_{i}" for i in range(n_lasers)]
    return tuple(out)


def measurement_groups(n_lasers: int) -> np.ndarray:
    """Group id of each measurement row (gating is per group): laser i -> i, then IMU,
    gyro, wheel, grid i."""
    g = []
    for i in range(n_lasers):
        g += [i, i]
    g += [n_lasers, n_lasers + 1, n_lasers + 2]
    g += [n_lasers + 3 + i for i in range(n_lasers)]
    return np.asarray(g)


def group_labels(n_lasers: int) -> tuple[str, ...]:
    return tuple([f"laser_{i}" for i in range(n_lasers)] + ["imu", "gyro", "rear_wheel"]
                 + [f"grid_{i}" for i in range(n_lasers)])
