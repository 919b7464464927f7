"""Two vehicles P and Q exploring a world of point landmarks (paper section III.D, Fig. 5-8).

The world frame is P's frame: P starts at the identity. Q starts at ``start_Q`` and keeps
its data in its own frame (its first pose is its origin). Both drive a waypoint circuit
with the constant-turn model (eq. 4); the *nominal* controls (what odometry and gyro
report, ``vlat = 0``) come from a steering law on the noise-free trajectory, and the true
motion adds the process noise of eq. 7, ``w ~ N(0, diag(sigma_v^2, sigma_vlat^2,
sigma_omega^2))``, with an optional late bad-slip episode (lateral slip far beyond
``sigma_vlat``, unmodelled by the estimator). As in the paper, the episode is on **P** by
default (Fig. 7: P's map is the bad one) and Q is calm (Fig. 8).

Which landmark each pose sees, and when the vehicles see each other (rendezvous: within
range and each inside the other's field of view, mutual), is decided on the nominal
trajectory. So every trial of one :class:`Scenario` has the same factor graph (static
shapes: one compile for a Monte Carlo batch) while the truth and the measurements vary with
the trial key.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import compose, inverse, wrap_angle
from ..horizontal.motion import predict
from ..horizontal.observation import range_bearing

MIN_RANGE = 0.3  # m: nothing closer is detected (the vehicle body; a paper roll is ~0.2 m wide)

__all__ = ["Scenario", "Layout", "TwoVehicleData", "make_layout", "simulate", "default_scenario", "motion_noise"]


class Scenario(NamedTuple):
    """Configuration (SI units, radians). Defaults: Roomba-scale robots, paper Fig. 5 size."""

    num_steps: int = 100            # poses per vehicle
    dt: float = 1.0                 # s between poses
    speed: float = 0.3              # m/s
    num_landmarks: int = 24
    area: tuple = (-3.0, -3.0, 9.0, 7.0)   # xmin, ymin, xmax, ymax of the landmark field (m)
    sigma_v: float = 0.03           # m/s
    sigma_vlat: float = 0.01        # m/s
    sigma_omega: float = 0.02       # rad/s
    sigma_r: float = 0.05           # m
    sigma_beta: float = float(np.deg2rad(2.0))   # rad
    max_range: float = 3.5          # m
    fov: float = float(np.deg2rad(240.0))        # full field of view (rad), Hokuyo-like
    rendezvous_range: float = 4.5   # m
    max_rendezvous: int = 5         # mutual pairs kept (spread over the run)
    start_Q: tuple = (6.0, 4.0, float(np.pi))    # Q's first pose in P's frame
    slip_vehicle: int = 0           # which vehicle slips badly (0 = P as in paper Fig. 7, 1 = Q, -1 none)
    slip_window: tuple = (0.75, 0.85)            # fraction of the run
    slip_sigma: float = 0.15        # m/s lateral slip std during the episode (unmodelled)
    seed: int = 0                   # layout seed (landmarks)

    @property
    def motion_sigmas(self):
        return jnp.array([self.sigma_v, self.sigma_vlat, self.sigma_omega])


def default_scenario(**kw) -> Scenario:
    return Scenario(**kw)


class Layout(NamedTuple):
    """Static part of a scenario: nominal controls, landmarks and the visibility graph.

    Attributes:
        controls: ``(2, T-1, 3)`` nominal ``[v, 0, omega]`` of P and Q.
        nominal: ``(2, T, 3)`` noise-free trajectories in the world (P) frame.
        landmarks: ``(M, 2)`` true landmark positions, world frame.
        obs_pose, obs_landmark: per vehicle, ``(K_v,)`` int arrays: which pose saw which
            landmark (numpy, static).
        rdv_time: ``(R,)`` time indices of mutual rendezvous; each gives two measurements,
            P -> Q and Q -> P.
        slip_mask: ``(2, T-1)`` 1 where the bad-slip episode is on.
    """

    controls: jax.Array
    nominal: jax.Array
    landmarks: jax.Array
    obs_pose: tuple
    obs_landmark: tuple
    rdv_time: np.ndarray
    slip_mask: jax.Array


def _circuit(scenario: Scenario, vehicle: int):
    xmin, ymin, xmax, ymax = scenario.area
    cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
    if vehicle == 0:  # P: counter-clockwise loop over the left/bottom part
        pts = [(4.0, 0.0), (5.0, 3.5), (1.5, 5.0), (-1.0, 2.5), (0.5, -1.0), (4.0, -1.5)]
    else:             # Q: clockwise loop over the right/top part
        pts = [(2.5, 4.5), (0.0, 3.0), (2.0, 0.5), (6.0, 0.0), (7.5, 3.0), (5.5, 5.5)]
    del cx, cy
    return jnp.array(pts, dtype=jnp.float64)


@partial(jax.jit, static_argnums=2)
def _steer(x0, waypoints, scenario: Scenario):
    """Nominal controls of a pure-pursuit waypoint loop (a ``lax.scan``)."""
    n_wp = waypoints.shape[0]
    gain, wmax = 1.2, 0.6

    def step(carry, _):
        x, k = carry
        wp = waypoints[k % n_wp]
        d = wp - x[:2]
        k = jnp.where(jnp.hypot(d[0], d[1]) < 0.6, k + 1, k)
        wp = waypoints[k % n_wp]
        d = wp - x[:2]
        err = wrap_angle(jnp.arctan2(d[1], d[0]) - x[2])
        w = jnp.clip(gain * err, -wmax, wmax)
        u = jnp.array([scenario.speed, 0.0, w])
        return (predict(x, u, scenario.dt), k), (u, x)

    (_, _), (us, xs) = jax.lax.scan(step, (x0, jnp.asarray(0)), None, length=scenario.num_steps - 1)
    x_last = predict(xs[-1], us[-1], scenario.dt)
    return us, jnp.concatenate([xs, x_last[None]], 0)


def _visible(pose, point, max_range, fov):
    r, b = range_bearing(pose, point)
    return (r <= max_range) & (jnp.abs(b) <= 0.5 * fov) & (r > MIN_RANGE)


@partial(jax.jit, static_argnums=(1, 2))
def _layout_draws(key, num_cells: int, m: int):
    """The landmark grid's random cell order and ``(m, 2)`` jitter in ``[-1, 1)``, one
    compiled call (the same draws as eager ``split`` / ``permutation`` / ``uniform``, which
    compile one program each)."""
    k1, k2 = jax.random.split(key)
    return jax.random.permutation(k1, num_cells), jax.random.uniform(k2, (m, 2), minval=-1, maxval=1)


@partial(jax.jit, static_argnums=2)
def _visibility(nominal, landmarks, scenario: Scenario):
    """``(2, T, M)`` landmark visibility from each nominal pose, and the two ``(T,)`` masks of
    P seeing Q and Q seeing P (rendezvous range), one compiled call."""
    lm = jnp.stack([jax.vmap(lambda x: _visible(x, landmarks, scenario.max_range, scenario.fov))(nominal[v])
                    for v in range(2)])
    a = jax.vmap(lambda x, y: _visible(x, y[:2], scenario.rendezvous_range, scenario.fov))(nominal[0], nominal[1])
    b = jax.vmap(lambda x, y: _visible(x, y[:2], scenario.rendezvous_range, scenario.fov))(nominal[1], nominal[0])
    return lm, a, b


def make_layout(scenario: Scenario) -> Layout:
    """Landmarks (seeded by ``scenario.seed``), nominal runs and the visibility graph."""
    key = jax.random.PRNGKey(scenario.seed)
    xmin, ymin, xmax, ymax = scenario.area
    # landmarks on a jittered grid: spread out, never two on top of each other
    m = scenario.num_landmarks
    nx = int(np.ceil(np.sqrt(m * (xmax - xmin) / (ymax - ymin))))
    ny = int(np.ceil(m / nx))
    gx, gy = np.meshgrid(np.linspace(xmin, xmax, nx), np.linspace(ymin, ymax, ny))
    cells = np.stack([gx.ravel(), gy.ravel()], 1)
    perm, unif = _layout_draws(key, cells.shape[0], m)
    pick = np.asarray(perm)[:m]
    jitter = 0.3 * np.asarray(unif) * \
        np.array([(xmax - xmin) / max(nx - 1, 1), (ymax - ymin) / max(ny - 1, 1)])
    landmarks = jnp.asarray(cells[pick] + jitter)

    starts = [jnp.zeros(3), jnp.asarray(scenario.start_Q, dtype=jnp.float64)]
    controls, nominal = [], []
    for v in range(2):
        us, xs = _steer(starts[v], _circuit(scenario, v), scenario)
        controls.append(us)
        nominal.append(xs)
    controls = jnp.stack(controls)
    nominal = jnp.stack(nominal)

    vis_lm, a, b = (np.asarray(x) for x in _visibility(nominal, landmarks, scenario))
    obs_pose, obs_lm = [], []
    for v in range(2):
        p, l = np.nonzero(vis_lm[v])
        obs_pose.append(p.astype(np.int32))
        obs_lm.append(l.astype(np.int32))

    # mutual rendezvous: both in range and in the other's field of view
    times = np.nonzero(a & b)[0]
    times = times[times > 0]
    if times.size > scenario.max_rendezvous:
        times = times[np.round(np.linspace(0, times.size - 1, scenario.max_rendezvous)).astype(int)]
    t = np.arange(scenario.num_steps - 1) / max(scenario.num_steps - 2, 1)
    on = (t >= scenario.slip_window[0]) & (t < scenario.slip_window[1])
    slip = np.zeros((2, scenario.num_steps - 1))
    if scenario.slip_vehicle in (0, 1):
        slip[scenario.slip_vehicle] = on
    return Layout(controls, nominal, landmarks, tuple(obs_pose), tuple(obs_lm),
                  times.astype(np.int32), jnp.asarray(slip))


class TwoVehicleData(NamedTuple):
    """One simulated trial: measurements (each vehicle in its own frame) and ground truth.

    Attributes:
        controls: ``(2, T-1, 3)`` measured ``[v, 0, omega]`` (odometry and gyro).
        obs_range, obs_bearing: per vehicle ``(K_v,)`` landmark measurements (m, rad).
        rdv_range, rdv_bearing: ``(2, R)``: row 0 is P measuring Q, row 1 Q measuring P, at
            ``layout.rdv_time``.
        truth_world: ``(2, T, 3)`` true poses in the world (P) frame.
        truth_local: ``(2, T, 3)`` true poses in each vehicle's own frame.
        start_Q: ``(3,)`` Q's true first pose in the world frame (the true anchor of Q).
    """

    controls: jax.Array
    obs_range: tuple
    obs_bearing: tuple
    rdv_range: jax.Array
    rdv_bearing: jax.Array
    truth_world: jax.Array
    truth_local: jax.Array
    start_Q: jax.Array


def _fold_negative(r, b):
    """A (very unlikely) negative noisy range ``-r`` at ``b`` is the same point as ``r`` at ``b + pi``."""
    neg = r < 0
    return jnp.abs(r), wrap_angle(jnp.where(neg, b + jnp.pi, b))


def simulate(key, scenario: Scenario, layout: Layout | None = None) -> TwoVehicleData:
    """Simulate one trial (jit- and vmap-able over ``key`` once ``layout`` is made)."""
    layout = make_layout(scenario) if layout is None else layout
    arrays = layout._replace(obs_pose=tuple(jnp.asarray(a) for a in layout.obs_pose),
                             obs_landmark=tuple(jnp.asarray(a) for a in layout.obs_landmark),
                             rdv_time=jnp.asarray(layout.rdv_time))
    return _simulate(key, scenario, arrays)


def motion_noise(key, scenario: Scenario, slip_mask) -> jax.Array:
    """``(2, T-1, 3)`` true minus nominal controls: the process noise of eq. 7, with the
    lateral component replaced by the bad-slip draw (std ``slip_sigma``) where ``slip_mask``.

    ``key`` is the trial's motion key; the process noise and the slip draws come from two
    independent sub-keys (``jax.random.split(key)``), never from one key reused.
    """
    k_w, k_slip = jax.random.split(key)
    sig = scenario.motion_sigmas
    T = scenario.num_steps
    w = jax.random.normal(k_w, (2, T - 1, 3)) * sig[None, None, :]
    slip = jax.random.normal(k_slip, (2, T - 1)) * scenario.slip_sigma
    return w.at[..., 1].set(jnp.where(slip_mask > 0, slip, w[..., 1]))


@partial(jax.jit, static_argnums=1)
def _simulate(key, scenario: Scenario, layout: Layout) -> TwoVehicleData:
    k_motion, k_obs, k_rdv = jax.random.split(key, 3)
    true_u = layout.controls + motion_noise(k_motion, scenario, layout.slip_mask)
    x0 = layout.nominal[:, 0]

    def run(x0v, uv):
        def step(x, u):
            xn = predict(x, u, scenario.dt)
            return xn, xn
        _, xs = jax.lax.scan(step, x0v, uv)
        return jnp.concatenate([x0v[None], xs], 0)

    truth = jax.vmap(run)(x0, true_u)
    local = jax.vmap(lambda x0v, xs: compose(inverse(x0v)[None], xs))(x0, truth)

    rngs, bears = [], []
    keys = jax.random.split(k_obs, 2)
    for v in range(2):
        r, b = range_bearing(truth[v][layout.obs_pose[v]], layout.landmarks[layout.obs_landmark[v]])
        kr, kb = jax.random.split(keys[v])
        r, b = _fold_negative(r + scenario.sigma_r * jax.random.normal(kr, r.shape),
                              b + scenario.sigma_beta * jax.random.normal(kb, b.shape))
        rngs.append(r)
        bears.append(b)
    t = layout.rdv_time
    rp, bp = range_bearing(truth[0][t], truth[1][t][:, :2])
    rq, bq = range_bearing(truth[1][t], truth[0][t][:, :2])
    kr, kb = jax.random.split(k_rdv)
    rr, bb = _fold_negative(jnp.stack([rp, rq]) + scenario.sigma_r * jax.random.normal(kr, (2, t.shape[0])),
                            jnp.stack([bp, bq]) + scenario.sigma_beta * jax.random.normal(kb, (2, t.shape[0])))
    return TwoVehicleData(layout.controls, tuple(rngs), tuple(bears), rr, bb, truth, local, x0[1])
