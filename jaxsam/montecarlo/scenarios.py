"""Single-vehicle SLAM scenarios in one form for the EKF, the FEJ-EKF and SAM.

Every scenario is reduced to *observation epochs* ``k = 0..K-1`` (one pose each) with:

- a measured body-frame increment ``z_k`` from epoch ``k`` to ``k+1`` (the controls of the
  interval composed with the scenario's own vehicle model, starting from the identity) and
  its body-frame covariance ``Sigma_k = J diag(sigma_u^2) J^T``, ``J`` the Jacobian of the
  composed increment w.r.t. all the controls of the interval;
- Cartesian landmark observations ``z = [r cos b, r sin b]`` in the body frame with the
  covariance of paper eq. 11 at the measured range and bearing (the C-SAM observation model).

Why increments: the vehicle models here (Bailey's bicycle, the unicycle, the constant-turn
model of eq. 4) are invariant under SE(2), so the increment depends on the controls only,
and the EKF prediction ``x' = x (+) z_k`` with ``F = d(x (+) z)/dx`` and noise
``R3(psi) Sigma_k R3(psi)^T`` is *exactly* the EKF run control period by control period
(no update happens in between; the chain rule composes the per-period Jacobians along the
predicted means). SAM uses the same ``(z_k, Sigma_k)`` as a between factor whose
covariance is ``R3(z_psi)^T Sigma_k R3(z_psi)`` (as :func:`jaxsam.horizontal.motion.motion_edge`).
So all three estimators see the same models and noise.

Truth: Bailey and Huang drive noise-free controls (same truth in every trial, as in
Bailey's simulator); the C-SAM scenario (vehicle P or Q of
:mod:`jaxsam.simulation.two_vehicles`, in its own frame) perturbs the truth per trial instead. Association is known; visibility is static.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..horizontal.motion import body_increment, motion_covariance_body
from ..horizontal.observation import cartesian_observation, observation_covariance
from ..simulation import bailey as _bailey
from ..simulation import huang as _huang

__all__ = ["SlamLayout", "SlamTrial", "SlamScenario", "make_layout", "composite_increment",
           "bailey_scenario", "huang_scenario", "csam_scenario", "make_scenario", "SCENARIOS"]


class SlamLayout(NamedTuple):
    """Static structure of a scenario (the same in every trial).

    Attributes:
        x0: ``(3,)`` true first pose (known to every estimator).
        landmarks: ``(M, 2)`` true landmark positions (m), only those ever observed.
        obs_pose, obs_landmark: ``(n_obs,)`` numpy: epoch and landmark of each observation,
            sorted by epoch.
        slot_obs: ``(K, V)`` numpy: the observations of each epoch, padded (``V`` = most
            observations at one epoch).
        slot_mask: ``(K, V)`` numpy bool: real slots.
        slot_first: ``(K, V)`` numpy bool: the slot holds the first observation of its
            landmark (exactly one slot per landmark; a landmark seen again in the same epoch
            is updated with those other slots, see :func:`jaxsam.montecarlo.ekf.repeat_slots`).
        first_seen: ``(M,)`` numpy: epoch of each landmark's first observation.
        dt: seconds between epochs.
    """

    x0: jax.Array
    landmarks: jax.Array
    obs_pose: np.ndarray
    obs_landmark: np.ndarray
    slot_obs: np.ndarray
    slot_mask: np.ndarray
    slot_first: np.ndarray
    first_seen: np.ndarray
    dt: float

    @property
    def num_epochs(self) -> int:
        return self.slot_obs.shape[0]

    @property
    def num_landmarks(self) -> int:
        return self.landmarks.shape[0]


class SlamTrial(NamedTuple):
    """One simulated trial in epoch form.

    Attributes:
        truth: ``(K, 3)`` true poses.
        increments: ``(K-1, 3)`` measured body increments ``z_k`` (m, m, rad).
        increment_cov: ``(K-1, 3, 3)`` their body-frame covariance ``Sigma_k``.
        obs_z: ``(n_obs, 2)`` Cartesian observations in the body frame (m).
        obs_cov: ``(n_obs, 2, 2)`` eq. 11 covariances (m^2).
    """

    truth: jax.Array
    increments: jax.Array
    increment_cov: jax.Array
    obs_z: jax.Array
    obs_cov: jax.Array


class SlamScenario(NamedTuple):
    """A scenario: its static layout, ``simulate(key) -> SlamTrial`` and a description."""

    name: str
    layout: SlamLayout
    simulate: Callable
    info: dict


def make_layout(x0, landmarks, obs_pose, obs_landmark, num_epochs: int, dt: float) -> SlamLayout:
    """Build a :class:`SlamLayout`, keeping only observed landmarks (renumbered 0..M-1)."""
    obs_pose = np.asarray(obs_pose, dtype=np.int64)
    obs_landmark = np.asarray(obs_landmark, dtype=np.int64)
    if obs_pose.shape != obs_landmark.shape or obs_pose.ndim != 1:
        raise ValueError("make_layout: obs_pose and obs_landmark must be 1-D of one length")
    if obs_pose.size == 0:
        raise ValueError("make_layout: no observations: nothing to map")
    if np.any(np.diff(obs_pose) < 0):
        raise ValueError("make_layout: observations must be sorted by epoch")
    if obs_pose.min() < 1 or obs_pose.max() >= num_epochs:
        raise ValueError(f"make_layout: observation epochs must be in 1..{num_epochs - 1}")
    ids, lm = np.unique(obs_landmark, return_inverse=True)
    landmarks = jnp.asarray(landmarks)[ids]
    M = ids.size
    counts = np.bincount(obs_pose, minlength=num_epochs)
    V = int(counts.max())
    slot_obs = np.zeros((num_epochs, V), np.int32)
    slot_mask = np.zeros((num_epochs, V), bool)
    start = np.concatenate([[0], np.cumsum(counts)])
    for k in range(num_epochs):  # one-off set-up
        n = counts[k]
        slot_obs[k, :n] = np.arange(start[k], start[k] + n)
        slot_mask[k, :n] = True
    first_seen = np.full(M, num_epochs, np.int64)
    np.minimum.at(first_seen, lm, obs_pose)
    # the first sighting is ONE observation per landmark (its first row; rows are sorted by
    # epoch): further sightings in the same epoch are updates, not initialisations
    _, first_row = np.unique(lm, return_index=True)
    first_obs = np.zeros(obs_pose.size, bool)
    first_obs[first_row] = True
    slot_first = slot_mask & first_obs[slot_obs]
    return SlamLayout(jnp.asarray(x0, dtype=jnp.float64), landmarks, obs_pose.astype(np.int32),
                      lm.astype(np.int32), slot_obs, slot_mask, slot_first, first_seen, float(dt))


def composite_increment(model, controls, dt, sigmas):
    """Compose ``S`` control periods from the identity: ``(z (3,), Sigma (3, 3))``.

    ``model(x, u, dt) -> x'``; ``controls`` ``(S, c)``; ``sigmas`` ``(c,)`` white noise per
    control and period. ``Sigma = J diag(sigma^2) J^T``, ``J = dz/d controls``.
    """
    def compose_all(u):
        def step(x, ui):
            return model(x, ui, dt), None
        x, _ = jax.lax.scan(step, jnp.zeros(3), u)
        return x

    z = compose_all(controls)
    J = jax.jacfwd(compose_all)(controls).reshape(3, -1)
    var = jnp.broadcast_to(jnp.asarray(sigmas) ** 2, controls.shape).reshape(-1)
    return z, (J * var[None, :]) @ J.T


def _observations(ranges, bearings, sigma_r, sigma_b):
    return cartesian_observation(ranges, bearings), observation_covariance(ranges, bearings, sigma_r, sigma_b)


def _simulator_scenario(name: str, sim, cfg, model, dt_control: float, control_sigmas, extra_info=None):
    """A fixed-layout simulator (``sim``: :mod:`jaxsam.simulation.bailey` or ``huang``) in
    epoch form: per epoch the controls composed through ``model`` into one increment and its
    covariance (:func:`composite_increment`), the observations in Cartesian form."""
    L = sim.make_layout(cfg)
    K = L.truth.shape[0]
    layout = make_layout(L.truth[0], L.landmarks, L.obs_pose, L.obs_landmark, K, cfg.dt_observe)
    sig = jnp.asarray(control_sigmas)

    def simulate(key):
        d = sim.simulate(key, cfg, L)
        z, S = jax.vmap(lambda u: composite_increment(model, u, dt_control, sig))(d.controls)
        oz, oc = _observations(d.ranges, d.bearings, cfg.sigma_r, cfg.sigma_b)
        return SlamTrial(L.truth, z, S, oz, oc)

    info = dict(config=cfg._asdict(), num_epochs=K, num_landmarks=layout.num_landmarks,
                num_observations=int(layout.obs_pose.size), **(extra_info(L) if extra_info else {}),
                truth=np.asarray(L.truth), landmarks=np.asarray(layout.landmarks))
    return SlamScenario(name, layout, simulate, info)


def bailey_scenario(cfg: _bailey.BaileyConfig | None = None) -> SlamScenario:
    """Bailey's simulator set-up (:mod:`jaxsam.simulation.bailey`) in epoch form."""
    cfg = _bailey.BaileyConfig() if cfg is None else cfg
    return _simulator_scenario("bailey", _bailey, cfg, lambda x, u, dt: _bailey.vehicle_model(x, u, dt, cfg.wheelbase),
                               cfg.dt_control, [cfg.sigma_v, cfg.sigma_g],
                               lambda L: {"waypoints": np.asarray(L.waypoints)})


def huang_scenario(cfg: _huang.HuangConfig | None = None) -> SlamScenario:
    """Huang et al.'s circle (:mod:`jaxsam.simulation.huang`) in epoch form."""
    cfg = _huang.HuangConfig() if cfg is None else cfg
    return _simulator_scenario("huang", _huang, cfg, _huang.unicycle_model, cfg.dt_odometry,
                               [cfg.sigma_v, cfg.sigma_omega])


def csam_scenario(scenario=None, vehicle: int = 0) -> SlamScenario:
    """One vehicle of the two-vehicle C-SAM scenario (constant-turn model, eq. 4-7 and 11).

    The single-vehicle problem (no rendezvous, no anchors): the filters have no
    counterpart of the team's anchor variables, so the comparison is per vehicle.
    Everything is in the vehicle's own frame (its first pose is the identity): the truth
    (``truth_local``) and the landmarks, moved from the world (P) frame into the vehicle's
    frame through its true first pose (fixed, the nominal start, in every trial).

    ``scenario=None`` is :class:`jaxsam.simulation.two_vehicles.Scenario` without the
    unmodelled slip episode (``slip_vehicle=-1``): a consistency study wants the model to
    match the simulator. Pass a scenario with ``slip_vehicle`` set to study the slip.
    """
    from ..geometry import compose, inverse, transform_point
    from ..simulation import two_vehicles as tv

    sc = tv.Scenario(slip_vehicle=-1) if scenario is None else scenario
    L = tv.make_layout(sc)
    T = sc.num_steps
    start = L.nominal[vehicle, 0]  # the true first pose (the simulator starts on the nominal one)
    landmarks_local = transform_point(inverse(start), L.landmarks)
    keep = np.asarray(L.obs_pose[vehicle]) > 0  # the filters start after the first pose
    layout = make_layout(jnp.zeros(3), landmarks_local, np.asarray(L.obs_pose[vehicle])[keep],
                         np.asarray(L.obs_landmark[vehicle])[keep], T, sc.dt)
    sig = sc.motion_sigmas

    def simulate(key):
        d = tv.simulate(key, sc, L)
        u = d.controls[vehicle]
        z = body_increment(u, sc.dt)
        S = jax.vmap(lambda ui: motion_covariance_body(ui, sc.dt, sig))(u)
        oz, oc = _observations(d.obs_range[vehicle][keep], d.obs_bearing[vehicle][keep], sc.sigma_r, sc.sigma_beta)
        return SlamTrial(d.truth_local[vehicle], z, S, oz, oc)

    info = dict(config={k: v for k, v in sc._asdict().items()}, num_epochs=T,
                num_landmarks=layout.num_landmarks, num_observations=int(layout.obs_pose.size),
                vehicle=int(vehicle),
                truth=np.asarray(compose(inverse(start)[None], L.nominal[vehicle])),
                landmarks=np.asarray(layout.landmarks))
    return SlamScenario("csam", layout, simulate, info)


SCENARIOS = {"bailey": bailey_scenario, "huang": huang_scenario, "csam": csam_scenario}


def make_scenario(name: str, **overrides) -> SlamScenario:
    """``make_scenario("bailey" | "huang" | "csam", **config overrides)``."""
    if name not in SCENARIOS:
        raise ValueError(f"make_scenario: unknown scenario {name!r}; choose from {sorted(SCENARIOS)}")
    if name == "bailey":
        return bailey_scenario(_bailey.BaileyConfig(**overrides))
    if name == "huang":
        return huang_scenario(_huang.HuangConfig(**overrides))
    from ..simulation import two_vehicles as tv
    vehicle = overrides.pop("vehicle", 0)
    overrides.setdefault("slip_vehicle", -1)   # matched model unless the slip is asked for
    return csam_scenario(tv.Scenario(**overrides), vehicle=vehicle)
