"""Two vehicles without identities: unlabelled detections, clutter, missed detections and
spurious rendezvous (the data-association problem the paper leaves open, section III.D).

Built on :mod:`jaxsam.simulation.two_vehicles` (same layout, truth and noise). What changes:

- Every detection is ``(pose, range, bearing, diameter)``: no landmark id. Each landmark
  has a diameter; a fraction are about the vehicle's diameter (``vehicle_like_fraction``),
  so the footprint test cannot tell them from the other vehicle. A detection is missed with
  probability ``p_miss``. Clutter (spurious small returns, ``clutter_per_scan`` per scan on
  average, at a fixed count per run for static shapes) is uniform in range and field of view.
- Rendezvous *candidates* are the detections whose measured diameter matches the other
  vehicle's footprint: the true sightings at the mutual rendezvous times (each side missed
  with ``p_miss``), vehicle-like landmarks mistaken for the other vehicle (one-sided), and
  true sightings stamped at the wrong time (both sides, shifted by ``wrong_time_shift``
  steps: mutual and range-consistent, but they imply a wrong alignment).
- ``outlier_rate`` fixes the share of spurious candidates among all candidates.

Truth labels (``det_truth``, ``cand_true``) are returned for evaluation only. Counts are
static per configuration, so :func:`simulate_association` is jit/vmap-able over the key.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import wrap_angle
from .two_vehicles import Layout, Scenario, TwoVehicleData, make_layout, simulate

__all__ = ["AssociationScenario", "AssociationLayout", "AssociationData", "make_association_layout",
           "simulate_association", "footprint_match"]


class AssociationScenario(NamedTuple):
    """Configuration (SI units). ``base``: the two-vehicle scenario underneath."""

    base: Scenario = Scenario(max_rendezvous=10, slip_vehicle=-1)  # slip: see demo / Fig. 7
    vehicle_diameter: float = 0.34        # m (Roomba)
    footprint_tol: float = 0.06           # m: |d - D| below this looks like the other vehicle
    sigma_d: float = 0.015                # m: diameter measurement noise
    small_diameter: tuple = (0.05, 0.15)  # m: ordinary landmarks (posts)
    vehicle_like_fraction: float = 0.2    # landmarks about the vehicle's size
    p_miss: float = 0.1                   # missed-detection probability
    clutter_per_scan: float = 0.3         # spurious returns per scan (mean)
    outlier_rate: float = 0.2             # spurious share among rendezvous candidates
    wrong_time_fraction: float = 0.5      # share of spurious candidates that are wrong-time pairs
    wrong_time_shift: tuple = (3, 8)      # steps (inclusive range, either sign)
    seed: int = 0                         # seeds the static choices (diameters)


class AssociationLayout(NamedTuple):
    """Static part: the base layout, landmark diameters and the candidate counts.

    Attributes:
        base: :class:`~jaxsam.simulation.two_vehicles.Layout`.
        diameters: ``(M,)`` true landmark diameters (m).
        vehicle_like: ``(M,)`` bool.
        confusable: per vehicle, indices into its visibility graph of detections of
            vehicle-like landmarks (numpy).
        num_clutter: clutter detections per vehicle (static).
        num_confusions: one-sided spurious candidates (landmarks mistaken for the vehicle).
        num_wrong_time: wrong-time pairs (two candidates each).
    """

    base: Layout
    diameters: np.ndarray
    vehicle_like: np.ndarray
    confusable: tuple
    num_clutter: int
    num_confusions: int
    num_wrong_time: int


class AssociationData(NamedTuple):
    """One trial without identities.

    Attributes:
        det_pose, det_range, det_bearing, det_diameter, det_valid: per vehicle
            ``(K_v + C_v,)``: landmark detections then clutter; ``det_valid`` false for missed
            ones (treat as absent).
        det_truth: per vehicle ``(K_v + C_v,)`` true landmark id, -1 for clutter (evaluation).
        cand_vehicle, cand_time, cand_range, cand_bearing, cand_diameter, cand_valid:
            ``(Nc,)`` rendezvous candidates (observer 0 = P sees "Q", 1 = Q sees "P").
        cand_true: ``(Nc,)`` bool: a true sighting of the other vehicle at ``cand_time``.
        base: the underlying :class:`TwoVehicleData` (truth, controls).
    """

    det_pose: tuple
    det_range: tuple
    det_bearing: tuple
    det_diameter: tuple
    det_valid: tuple
    det_truth: tuple
    cand_vehicle: jax.Array
    cand_time: jax.Array
    cand_range: jax.Array
    cand_bearing: jax.Array
    cand_diameter: jax.Array
    cand_valid: jax.Array
    cand_true: jax.Array
    base: TwoVehicleData


def make_association_layout(cfg: AssociationScenario) -> AssociationLayout:
    """Static choices: diameters (seeded), clutter and spurious-candidate counts."""
    if not (0.0 <= cfg.outlier_rate < 1.0):
        raise ValueError(f"AssociationScenario: outlier_rate must be in [0, 1), got {cfg.outlier_rate}")
    if not (0.0 <= cfg.p_miss < 1.0) or cfg.clutter_per_scan < 0:
        raise ValueError("AssociationScenario: p_miss must be in [0, 1) and clutter_per_scan >= 0")
    base = make_layout(cfg.base)
    M = cfg.base.num_landmarks
    rng = np.random.default_rng(cfg.seed + 7919)
    nvl = int(round(cfg.vehicle_like_fraction * M))
    vl = np.zeros(M, bool)
    vl[rng.choice(M, nvl, replace=False)] = True
    dia = np.where(vl, cfg.vehicle_diameter + rng.uniform(-0.02, 0.02, M),
                   rng.uniform(*cfg.small_diameter, M))
    conf = tuple(np.nonzero(vl[base.obs_landmark[v]])[0].astype(np.int32) for v in range(2))
    R = base.rdv_time.size
    S = int(round(cfg.outlier_rate / (1.0 - cfg.outlier_rate) * 2 * R))
    nwt = int(round(cfg.wrong_time_fraction * S / 2)) if R else 0
    ncf = S - 2 * nwt
    if ncf > 0 and min(c.size for c in conf) == 0:
        raise ValueError("make_association_layout: no vehicle-like landmark is ever seen; "
                         "raise vehicle_like_fraction or lower outlier_rate")
    nclut = int(round(cfg.clutter_per_scan * cfg.base.num_steps))
    return AssociationLayout(base, dia, vl, conf, nclut, ncf, nwt)


def footprint_match(diameter, cfg: AssociationScenario):
    """True where a measured diameter looks like the other vehicle's footprint."""
    return jnp.abs(diameter - cfg.vehicle_diameter) < cfg.footprint_tol


def simulate_association(key, cfg: AssociationScenario, layout: AssociationLayout) -> AssociationData:
    """Simulate one trial (jit/vmap-able over ``key`` given ``layout``)."""
    sc, L = cfg.base, layout.base
    k_base, k_miss, k_clut, k_dia, k_cand = jax.random.split(key, 5)
    d = simulate(k_base, sc, L)
    T = sc.num_steps
    dia = jnp.asarray(layout.diameters)
    out = {n: [] for n in ("pose", "range", "bearing", "diameter", "valid", "truth")}
    km = jax.random.split(k_miss, 2)
    kc = jax.random.split(k_clut, 2)
    kd = jax.random.split(k_dia, 2)
    C = layout.num_clutter
    for v in range(2):
        K = L.obs_pose[v].size
        kc1, kc2, kc3, kc4 = jax.random.split(kc[v], 4)
        cp = jax.random.randint(kc1, (C,), 0, T)
        cr = jax.random.uniform(kc2, (C,), minval=0.3, maxval=sc.max_range)
        cb = jax.random.uniform(kc3, (C,), minval=-0.5 * sc.fov, maxval=0.5 * sc.fov)
        cd = jax.random.uniform(kc4, (C,), minval=0.02, maxval=0.2)
        lm = L.obs_landmark[v]
        out["pose"].append(jnp.concatenate([jnp.asarray(L.obs_pose[v]), cp]))
        out["range"].append(jnp.concatenate([d.obs_range[v], cr]))
        out["bearing"].append(jnp.concatenate([d.obs_bearing[v], cb]))
        out["diameter"].append(jnp.concatenate([dia[lm], cd]) + cfg.sigma_d * jax.random.normal(kd[v], (K + C,)))
        out["valid"].append(jnp.concatenate([jax.random.uniform(km[v], (K,)) >= cfg.p_miss, jnp.ones(C, bool)]))
        out["truth"].append(jnp.concatenate([jnp.asarray(lm), -jnp.ones(C, jnp.int32)]))

    # rendezvous candidates: true sightings (both sides) ...
    t = jnp.asarray(L.rdv_time)
    R = L.rdv_time.size
    k1, k2, k3, k4, k5, k6 = jax.random.split(k_cand, 6)
    veh = [jnp.repeat(jnp.arange(2), R)]
    tim = [jnp.concatenate([t, t])]
    rng = [d.rdv_range.reshape(-1)]
    brg = [d.rdv_bearing.reshape(-1)]
    val = [jax.random.uniform(k1, (2 * R,)) >= cfg.p_miss]
    tru = [jnp.ones(2 * R, bool)]
    # ... wrong-time pairs: a true mutual pair stamped at another time ...
    nwt = layout.num_wrong_time
    if nwt:
        src = jax.random.choice(k2, R, (nwt,), replace=nwt > R)
        lo, hi = cfg.wrong_time_shift
        sh = jax.random.randint(k3, (nwt,), lo, hi + 1) * jnp.where(jax.random.bernoulli(k4, 0.5, (nwt,)), 1, -1)
        tw = t[src] + sh
        tw = jnp.where((tw < 1) | (tw > T - 1), t[src] - sh, tw)
        veh.append(jnp.repeat(jnp.arange(2), nwt))
        tim.append(jnp.concatenate([tw, tw]))
        rng.append(jnp.concatenate([d.rdv_range[0, src], d.rdv_range[1, src]]))
        brg.append(jnp.concatenate([d.rdv_bearing[0, src], d.rdv_bearing[1, src]]))
        val.append(jnp.ones(2 * nwt, bool))
        tru.append(jnp.zeros(2 * nwt, bool))
    # ... and vehicle-like landmarks mistaken for the other vehicle (one-sided)
    ncf = layout.num_confusions
    if ncf:
        side = jax.random.bernoulli(k5, 0.5, (ncf,)).astype(jnp.int32)
        kk = jax.random.split(k6, 2)
        picks = [jnp.asarray(layout.confusable[v])[jax.random.randint(kk[v], (ncf,), 0, layout.confusable[v].size)]
                 for v in range(2)]
        pose = jnp.where(side == 0, jnp.asarray(L.obs_pose[0])[picks[0]], jnp.asarray(L.obs_pose[1])[picks[1]])
        rr = jnp.where(side == 0, d.obs_range[0][picks[0]], d.obs_range[1][picks[1]])
        bb = jnp.where(side == 0, d.obs_bearing[0][picks[0]], d.obs_bearing[1][picks[1]])
        veh.append(side)
        tim.append(pose)
        rng.append(rr)
        brg.append(bb)
        val.append(jnp.ones(ncf, bool))
        tru.append(jnp.zeros(ncf, bool))
    Nc = sum(x.shape[0] for x in veh)
    kd2 = jax.random.fold_in(k_cand, 1)
    cand_d = cfg.vehicle_diameter + 0.5 * cfg.footprint_tol * jax.random.uniform(kd2, (Nc,), minval=-1, maxval=1)
    return AssociationData(
        tuple(out["pose"]), tuple(out["range"]), tuple(out["bearing"]), tuple(out["diameter"]),
        tuple(out["valid"]), tuple(out["truth"]),
        jnp.concatenate(veh).astype(jnp.int32), jnp.concatenate(tim).astype(jnp.int32),
        jnp.concatenate(rng), wrap_angle(jnp.concatenate(brg)), cand_d,
        jnp.concatenate(val), jnp.concatenate(tru), d)
