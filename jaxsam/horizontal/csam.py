"""C-SAM problems of a two-vehicle team (paper section III; Andersson & Nygards, ICRA 2008).

Each vehicle maps in its own frame (its first pose is its origin, held fixed). In the
joint problem each frame is tied to the common frame by an anchor pose: P's anchor is
fixed to the identity (the common frame is P's), Q's anchor is estimated, with its
covariance, from the rendezvous measurements. Sub-maps stay intact; the alignment is a
variable. Landmarks of the joint problem live in the common frame; Q observes them through
its anchor (``anchored_point`` factors).

Variable layout of :func:`joint_problem`: poses ``[P_0..P_{T-1}, Q_0..Q_{T-1}, anchor_P,
anchor_Q]``; points: the landmarks seen by either vehicle, in ``landmark_ids`` order.

Association here is the simulator's (known ids); :mod:`jaxsam.association` (when present)
finds it from the data.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import compose, inverse, transform_point
from ..horizontal import factors as F
from ..horizontal.motion import predict
from ..horizontal.observation import cartesian_observation
from ..horizontal.problem import Problem, Values, make_problem

__all__ = ["NoiseParams", "dead_reckoning", "vehicle_problem", "joint_problem", "CsamProblem",
           "anchor_from_rendezvous"]


class NoiseParams(NamedTuple):
    """Noise standard deviations used by the estimator (m/s, m/s, rad/s, m, rad)."""

    sigma_v: jax.Array
    sigma_vlat: jax.Array
    sigma_omega: jax.Array
    sigma_r: jax.Array
    sigma_beta: jax.Array

    @classmethod
    def from_scenario(cls, s) -> "NoiseParams":
        return cls(*(jnp.asarray(x, dtype=jnp.float64) for x in
                     (s.sigma_v, s.sigma_vlat, s.sigma_omega, s.sigma_r, s.sigma_beta)))

    @property
    def motion(self):
        return jnp.stack([self.sigma_v, self.sigma_vlat, self.sigma_omega])


class CsamProblem(NamedTuple):
    """A problem with its initial values and the map back to simulated ids.

    Attributes:
        problem, init: the :class:`Problem` and initial :class:`Values`.
        landmark_ids: ``(M',)`` simulator ids of the problem's points (numpy).
        pose_slices: per vehicle, the ``slice`` of its poses in ``problem`` (numpy).
        anchors: pose ids of the anchors (empty for a single vehicle).
    """

    problem: Problem
    init: Values
    landmark_ids: np.ndarray
    pose_slices: tuple
    anchors: tuple


def dead_reckoning(controls, dt, x0=None):
    """Integrate controls ``(T-1, 3)`` with eq. 4 from ``x0`` (default identity): ``(T, 3)``."""
    x0 = jnp.zeros(3) if x0 is None else jnp.asarray(x0, dtype=jnp.float64)
    return _dead_reckoning(jnp.asarray(controls), jnp.asarray(dt, dtype=jnp.float64), x0)


@jax.jit
def _dead_reckoning(controls, dt, x0):
    def step(x, u):
        xn = predict(x, u, dt)
        return xn, xn

    _, xs = jax.lax.scan(step, x0, controls)
    return jnp.concatenate([x0[None], xs], 0)


def _first_sighting(pose_ids, lm_local, points_seen):
    """For each point id in ``points_seen`` the index of its first observation (numpy)."""
    first = np.full(len(points_seen), -1)
    for k in range(len(pose_ids) - 1, -1, -1):
        first[lm_local[k]] = k
    return first


def vehicle_problem(scenario, layout, data, v: int, noise: NoiseParams | None = None) -> CsamProblem:
    """One vehicle's own SAM problem (its frame, pose 0 fixed), from trial ``data``."""
    noise = NoiseParams.from_scenario(scenario) if noise is None else noise
    T = scenario.num_steps
    ids, lm_local = np.unique(layout.obs_landmark[v], return_inverse=True)
    pose_ids = layout.obs_pose[v]
    groups = [
        F.motion_factors(np.arange(T - 1), np.arange(1, T), data.controls[v], scenario.dt, noise.motion),
        F.range_bearing_factors(pose_ids, lm_local, data.obs_range[v], data.obs_bearing[v],
                                noise.sigma_r, noise.sigma_beta),
    ]
    problem = make_problem(T, len(ids), groups, fixed_poses=[0])
    poses0 = dead_reckoning(data.controls[v], scenario.dt)
    first = _first_sighting(pose_ids, lm_local, ids)
    z = cartesian_observation(data.obs_range[v][first], data.obs_bearing[v][first])
    points0 = transform_point(poses0[pose_ids[first]], z)
    return CsamProblem(problem, Values(poses0, points0), ids, (slice(0, T),), ())


def anchor_from_rendezvous(x_p, x_q, z_pq, z_qp):
    """Q's anchor (its frame's origin in P's frame) from one mutual rendezvous.

    ``x_p``, ``x_q``: the two poses in their own frames; ``z_pq``: Q's centre in P's body
    frame; ``z_qp``: P's centre in Q's body frame. Q's heading relative to P follows from
    the two bearings: ``psi = atan2(-z_pq) - atan2(z_qp)``.
    """
    psi = jnp.arctan2(-z_pq[1], -z_pq[0]) - jnp.arctan2(z_qp[1], z_qp[0])
    rel = jnp.array([z_pq[0], z_pq[1], psi])  # Q's pose in P's body frame
    return compose(compose(x_p, rel), inverse(x_q))


def joint_problem(scenario, layout, data, noise: NoiseParams | None = None) -> CsamProblem:
    """The joint C-SAM problem of P and Q with anchors and rendezvous (known association).

    Raises:
        ValueError: the layout has no rendezvous, so the frames cannot be aligned and the
            sub-maps must stay separate.
    """
    if layout.rdv_time.size == 0:
        raise ValueError("joint_problem: no rendezvous between the vehicles: the frames cannot "
                         "be aligned, the sub-maps stay separate (solve each with vehicle_problem)")
    noise = NoiseParams.from_scenario(scenario) if noise is None else noise
    T = scenario.num_steps
    aP, aQ = 2 * T, 2 * T + 1
    ids, inv = np.unique(np.concatenate(layout.obs_landmark), return_inverse=True)
    lmP, lmQ = inv[:len(layout.obs_landmark[0])], inv[len(layout.obs_landmark[0]):]
    pP, pQ = layout.obs_pose[0], layout.obs_pose[1] + T
    t = layout.rdv_time
    R = t.size
    groups = [
        F.motion_factors(np.concatenate([np.arange(T - 1), T + np.arange(T - 1)]),
                         np.concatenate([np.arange(1, T), T + np.arange(1, T)]),
                         jnp.concatenate([data.controls[0], data.controls[1]]), scenario.dt, noise.motion),
        F.range_bearing_factors(pP, lmP, data.obs_range[0], data.obs_bearing[0], noise.sigma_r, noise.sigma_beta),
        F.anchored_range_bearing_factors(pQ, np.full(pQ.shape, aQ), lmQ, data.obs_range[1],
                                         data.obs_bearing[1], noise.sigma_r, noise.sigma_beta),
        F.rendezvous_factors(np.concatenate([t, T + t]), np.concatenate([np.full(R, aP), np.full(R, aQ)]),
                             np.concatenate([T + t, t]), np.concatenate([np.full(R, aQ), np.full(R, aP)]),
                             data.rdv_range.reshape(-1), data.rdv_bearing.reshape(-1),
                             noise.sigma_r, noise.sigma_beta),
    ]
    problem = make_problem(2 * T + 2, len(ids), groups, fixed_poses=[0, T, aP])
    xP = dead_reckoning(data.controls[0], scenario.dt)
    xQ = dead_reckoning(data.controls[1], scenario.dt)
    z_pq = cartesian_observation(data.rdv_range[0, 0], data.rdv_bearing[0, 0])
    z_qp = cartesian_observation(data.rdv_range[1, 0], data.rdv_bearing[1, 0])
    anchor_q = anchor_from_rendezvous(xP[t[0]], xQ[t[0]], z_pq, z_qp)
    xQw = compose(anchor_q[None], xQ)
    # initial landmark: first sighting by P if any, else by Q (through the anchor)
    all_pose_w = jnp.concatenate([xP[pP], xQw[layout.obs_pose[1]]])
    all_z = cartesian_observation(jnp.concatenate([data.obs_range[0], data.obs_range[1]]),
                                  jnp.concatenate([data.obs_bearing[0], data.obs_bearing[1]]))
    first = _first_sighting(np.arange(inv.size), inv, ids)
    points0 = transform_point(all_pose_w[first], all_z[first])
    poses0 = jnp.concatenate([xP, xQ, jnp.zeros((1, 3)), anchor_q[None]])
    return CsamProblem(problem, Values(poses0, points0), ids, (slice(0, T), slice(T, 2 * T)), (aP, aQ))
