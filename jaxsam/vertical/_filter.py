"""The vertical EKF (paper section IV.B-C, Fig. 12) as one ``jax.lax.scan`` over time.

The scan body is four pure functions on a named :class:`FilterState` carry (dynamax's
shape), then a store into the ground grid (:mod:`._grid`):

1. :func:`predict`: fetch the ground under the wheels from the grid, propagate the state
   (odometry, grid slopes; :func:`jaxsam.vertical._model.predict_state`) and its covariance.
2. :func:`reacquire`: a laser whose predicted beam meets its element at a grazing angle
   (below ``FilterConfig.min_incidence``) or not at all, whose range jumped (the hit point
   moved more than ``FilterConfig.jump_distance`` from the predicted one: the beam passed a
   crest), or that was rejected several steps in a row, gets its ground element
   re-initialised from the range like a new landmark in EKF SLAM: mean from the range and
   the predicted pitch, covariance through the Jacobian (pitch, suspension and range
   errors, the beam footprint; slope reset). That range is then *not* used as a
   measurement: the update is rejected.
3. :func:`gate`: the measurement groups' normalised innovation squared (NIS). A laser or
   grid group beyond its chi-square gate inflates its element's predicted covariance (paper:
   "increase the uncertainty and redo the prediction": a surface irregularity); an IMU,
   gyro or rear-wheel one inflates the robot angles (a bump). Then every group still beyond
   the gate has its noise inflated until its NIS equals the gate ("inflate to the gate", a
   Huber-like robust kernel: bounded influence, Gaussian inside the gate). **Nothing is
   skipped**: the IMU and gyro always observe the attitude. Both steps use C1 weights of
   the NIS over the gate (a cubic step and a Huber-like ramp of width
   ``FilterConfig.gate_softness``), so the filter output and its NLL are continuously
   differentiable in the noise parameters across a gate: no jumps for ``jax.grad`` to miss.
   (The geometric decisions of step 2 remain discrete; on the corridor they do not move
   with the noise parameters.)
4. :func:`update`: one Joseph-form Kalman update (:func:`jaxsam.filters.kalman.condition`,
   shared with EKF SLAM) with the IMU bias a Schmidt consider state while moving.

Lost track: when the IMU's NIS stays beyond its gate for ``FilterConfig.reinit_after``
seconds the filter has lost its pitch; it re-initialises the robot block from the IMU
and gyro, forces every element to be reacquired, and flags the step (``Flags.reinit``).
The truth-based detector for experiments is :func:`jaxsam.vertical.lost_track`.

The innovation negative log-likelihood ``sum_k 0.5 (nu' S^-1 nu + log det 2 pi S)`` over
the used rows (``S`` with the robust inflation) is returned with the estimates.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..filters.kalman import condition
from ..montecarlo.chi2 import chi2_quantile
from . import _grid
from . import _model as M
from ._grid import Grid, initial_grid
from ._model import DEG, NoiseParams, StepInput, Vehicle


@functools.lru_cache(maxsize=None)
def _gates(p: float) -> tuple[float, float]:
    with jax.ensure_compile_time_eval():
        q = chi2_quantile(p, jnp.array([1.0, 2.0]))
        return float(q[0]), float(q[1])


class FilterInputs(NamedTuple):
    """Measurements of one run, ``T`` steps (build with :func:`make_inputs` for checks).

    Attributes:
        dx: ``(T,)`` front-wheel advance since the previous step, from wheel odometry (m).
        ranges: ``(T, n_lasers)`` centre-beam ranges (m); NaN / inf / <= 0 = no return.
        imu_pitch: ``(T,)`` IMU pitch (rad, nose down positive); NaN = missing.
        gyro_rate: ``(T,)`` gyro pitch rate (rad/s); NaN = missing.
        dt: ``()`` time step (s).
    """

    dx: Float[Array, "T"]
    ranges: Float[Array, "T n"]
    imu_pitch: Float[Array, "T"]
    gyro_rate: Float[Array, "T"]
    dt: Float[Array, ""]


def make_inputs(dx, ranges, imu_pitch, gyro_rate, dt, n_lasers: int | None = None) -> FilterInputs:
    """Check and pack the measurements; raises ``ValueError`` naming the problem."""
    dx = jnp.asarray(dx, dtype=float)
    ranges = jnp.asarray(ranges, dtype=float)
    imu = jnp.asarray(imu_pitch, dtype=float)
    gyro = jnp.asarray(gyro_rate, dtype=float)
    if dx.ndim != 1:
        raise ValueError(f"dx must have shape (T,), got {dx.shape}")
    T = dx.shape[0]
    if ranges.ndim != 2 or ranges.shape[0] != T:
        raise ValueError(f"ranges must have shape (T={T}, n_lasers), got {ranges.shape}: "
                         "mismatched lengths")
    if n_lasers is not None and ranges.shape[1] != n_lasers:
        raise ValueError(f"ranges has {ranges.shape[1]} lasers, the vehicle has {n_lasers}")
    for name, a in (("imu_pitch", imu), ("gyro_rate", gyro)):
        if a.shape != (T,):
            raise ValueError(f"{name} must have shape (T={T},), got {a.shape}: mismatched lengths")
    if not bool(jnp.all(jnp.isfinite(dx))):
        raise ValueError("dx (odometry) contains NaN or inf; odometry drives the prediction "
                         "and cannot be skipped")
    dt = float(dt)
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be a finite time step > 0 s, got {dt}")
    return FilterInputs(dx, ranges, imu, gyro, jnp.asarray(dt))


class Prior(NamedTuple):
    """Initial state at step -1 (before the first measurement) and the start patch.

    Attributes:
        mean: ``(n,)`` state mean.
        cov: ``(n, n)`` state covariance.
        x_front: along-track position of the front-wheel contact (m).
        z_front: its absolute height (m), the height datum of the run.
        patch_sigma: std of the start patch's height relative to the front wheel (m),
            written into the grid from the rear wheel to the front wheel; small on a known
            level start (this is what makes the IMU bias observable at rest).
        patch_slope_sigma: std of the patch's slope.
    """

    mean: Float[Array, "n"]
    cov: Float[Array, "n n"]
    x_front: Float[Array, ""]
    z_front: Float[Array, ""]
    patch_sigma: Float[Array, ""]
    patch_slope_sigma: Float[Array, ""] = 0.1 * DEG


def default_prior(vehicle: Vehicle, *, x_front: float = 0.0, z_front: float = 0.0,
                  sigma_suspension: float = 0.5 * DEG, sigma_alpha: float | None = None,
                  sigma_rate: float = 0.2 * DEG, sigma_bias: float = 0.5 * DEG,
                  sigma_d: float = 0.05, sigma_h: float = 0.02, sigma_slope: float = 0.5 * DEG,
                  patch_sigma: float = 0.002, patch_slope_sigma: float = 0.1 * DEG,
                  ground_follows_patch: bool = True) -> Prior:
    """A vehicle at rest: zero pitch, nominal hit distances, level ground, with the sigmas
    given (defaults: a known level start; on rough ground use
    :func:`jaxsam.vertical.roughness_prior_sigmas`, which widens them to cover the terrain).

    ``theta_r = alpha + theta_s`` with independent ``alpha`` (wheel line) and ``theta_s``,
    so ``theta_r`` and ``theta_s`` are correlated. ``sigma_alpha`` (rad) defaults to what
    the start patch allows: its rear- and front-wheel heights independent with std
    ``patch_sigma``, ``atan(sqrt(2) patch_sigma / wheel_dist)`` (0.27 deg for 2 mm). (It
    was 0.02 deg, tighter than the patch; the wheel-line rate noise applied at rest hid
    that until it was removed: the curb start's 2 mm texture then lost 2 of 20 runs.)

    With ``ground_follows_patch`` (the default) the ground under each beam continues the
    start patch's plane: its relative height is ``-d_i tan(alpha)`` and its slope
    ``-tan(alpha)`` (nose-down wheel line: the ground ahead falls), each plus an independent
    ``sigma_h`` / ``sigma_slope``, so ``h_i`` and ``s_i`` are correlated with the wheel
    line as a tilted start makes them. Independent of ``alpha`` instead (``False``: as
    before, and on rough ground, :func:`jaxsam.vertical.roughness_prior_sigmas`), the level
    ground ahead is information on the start pitch that the patch has already given: with
    the start drawn from the prior (``jaxsam vertical --start-tilt prior``) the bias NEES
    after the rest was 1.3 and the pitch's 1.8 (corridor, 200 runs).
    """
    if sigma_alpha is None:
        sigma_alpha = float(np.arctan(np.sqrt(2.0) * patch_sigma / vehicle.wheel_dist))
    n = M.state_size(vehicle.n_lasers)
    mean = np.zeros(n)
    cov = np.zeros((n, n))
    va, vs = sigma_alpha ** 2, sigma_suspension ** 2
    cov[M.I_THETA_R, M.I_THETA_R] = va + vs
    cov[M.I_THETA_S, M.I_THETA_S] = vs
    cov[M.I_THETA_R, M.I_THETA_S] = cov[M.I_THETA_S, M.I_THETA_R] = vs
    cov[M.I_OMEGA_R, M.I_OMEGA_R] = sigma_rate ** 2
    cov[M.I_OMEGA_S, M.I_OMEGA_S] = sigma_rate ** 2 + (0.1 * sigma_rate) ** 2
    cov[M.I_OMEGA_R, M.I_OMEGA_S] = cov[M.I_OMEGA_S, M.I_OMEGA_R] = sigma_rate ** 2
    cov[M.I_BIAS, M.I_BIAS] = sigma_bias ** 2
    dist = vehicle.nominal_hit_distance()
    for i, d in enumerate(dist):
        mean[M.i_d(i)] = d
        cov[M.i_d(i), M.i_d(i)] = sigma_d ** 2 + (sigma_alpha * d) ** 2
        cov[M.i_h(i), M.i_h(i)] = sigma_h ** 2 + (sigma_alpha * d) ** 2
        cov[M.i_s(i), M.i_s(i)] = sigma_slope ** 2
    if ground_follows_patch:
        # (h_i, s_i) = -(d_i, 1) alpha + independent (sigma_h, sigma_slope); alpha = theta_r -
        # theta_s with theta_s independent of alpha, so cov(., theta_r) = cov(., alpha)
        g, own = np.zeros(n), np.zeros(n)
        for i, d in enumerate(dist):
            g[M.i_h(i)], g[M.i_s(i)] = -d, -1.0
            own[M.i_h(i)], own[M.i_s(i)] = sigma_h ** 2, sigma_slope ** 2
        gi = np.flatnonzero(g)
        cov[np.ix_(gi, gi)] = np.diag(own[gi]) + va * np.outer(g[gi], g[gi])
        cov[gi, M.I_THETA_R] = cov[M.I_THETA_R, gi] = g[gi] * va
    f = lambda v: jnp.asarray(float(v))  # noqa: E731
    return Prior(jnp.asarray(mean), jnp.asarray(cov), f(x_front), f(z_front), f(patch_sigma),
                 f(patch_slope_sigma))


class FilterConfig(eqx.Module):
    """Static settings of the filter (grid layout, gates, robust handling).

    Attributes:
        grid_origin: along-track position of cell 0's lower edge (m).
        grid_resolution: cell length (m).
        n_cells: number of cells (static: one compile serves runs of one size).
        gate_prob: chi-square gate probability per measurement group.
        gate_softness: width ``tau`` of the smooth gate, relative to the gate: the element /
            robot inflation weight is ``smooth_step((NIS/gate - 1) / (2 tau))`` and the robust
            noise inflation ``1 + tau smooth_relu((NIS/gate - 1) / tau)`` (both C1, exactly
            0 / 1 below ``(1 - tau) gate``: a filter well inside its gates is an exact EKF).
        irregularity_height / irregularity_slope / irregularity_distance: std (m, -, m)
            added to the predicted element height / slope / hit distance when its gate
            fires (paper Fig. 12: a step, a crest or an object moved the hit).
        irregularity_angle: std (rad) added to the predicted body pitch and suspension
            angle (and that over 0.2 s to their rates) when the IMU, gyro or rear-wheel gate
            fires (a bump under the wheels).
        min_incidence: smallest beam-to-ground angle (rad) at which a range is used.
        jump_distance: a range whose hit point lies more than this (m, along x) beyond 3
            sigma of the predicted one is a jump to other ground: its element is reacquired.
            (A fixed 3 cm test without the 3 sigma, measured on 200 runs: rough ground
            lost-track 0.525 instead of 0.915, but the corridor's ground RMSE doubles,
            0.080 m against 0.047 m, as laser 1's ordinary prediction errors reacquire.)
        reacquire_after: a laser rejected (beyond its gate) this many steps in a row is
            reacquired too.
        reinit_after: seconds of the IMU beyond its gate before the filter declares its
            track lost and re-initialises the robot states.
        line_length: length (m) of ground over which a range's hit is modelled by its
            element's line: ``NoiseParams.height^2 * line_length / sin^2(incidence)`` is
            added to the range variance (the ground's departure from the line, seen along
            the beam). 0 on smooth ground; the terrain's correlation length on rough ground
            (:func:`jaxsam.vertical.roughness_config`).
        slope_fallback: slope std used under a wheel whose cell the lasers never filled.
        keep_covariance: also return the full ``(T, n, n)`` covariances.
        grid_correlation: length (m) over which the errors of consecutive grid cells are
            correlated: the variance of every grid reading is multiplied by
            ``grid_correlation / grid_resolution`` (at least 1). A cell is read at most once
            in a row by each group.
        schmidt_bias: estimate the IMU bias only at rest; while moving keep it as a Schmidt
            "consider" parameter (zero gain, covariances exact by the Joseph update).
        track_window: two grid cells written by one laser within this many seconds are
            consecutive writes of one element track: where the front wheel crosses from one
            to the other, their height errors are taken as equal up to the difference of
            their variances (not independent). 0.2 s: the hit sweeps a 5 cm cell in about
            2 steps of 0.05 s on level ground at 0.5 m/s, in up to 4 where it slows (uphill,
            a pitching body).
        disabled: measurement groups to ignore (names from ``group_labels``, or
            ``"grid"`` for all grid rows), for ablations.
        footprint: angular std (rad) of the beam's footprint: each step the element point
            moves along its ground line, off the centre beam, with std ``footprint * range /
            sin(incidence)`` (the spot's along-ground length per radian of beam). Until issue
            15's sixth pass it was ``NoiseParams.pseudo`` (3 mm a step, whatever the range
            and incidence). The range noise ``NoiseParams.range`` is the sensor's error
            against the centre-beam distance, its spot included, so 3 mm of fresh
            along-ground offset a step counted the spot a second time, in the direction each
            laser's pseudo row measures: on the corridor the NEES along those two directions
            was 0.09 and 0.14 (``benchmarks/vertical_nees/eig_nees.py``). A constant 0.3 mm
            fits laser 1 on level ground (1.3) but not laser 0 (0.06) nor laser 1 on the
            5 deg climb (9.3); scaled by range / sin(incidence) (10.4 m for laser 1 on level
            ground, 3.4 m for laser 0, about 23 m for laser 1 on the climb), 4e-5 rad gives
            1.37 / 0.15 on level ground and 1.88 / 0.28 on the climb. What the term stands
            for in the simulation (its beams are rays) is the filter's own model error in
            that direction, which scales the same way; the value is a calibration on the
            corridor, not a beam divergence (a real one is 1e-2 rad, inside the range noise).
            ``None``: the old constant ``NoiseParams.pseudo``.
        gap_cells: how many cells behind and ahead of a wheel the front-wheel height search
            for written cells around an unwritten one, to bridge the gap by the line between
            them (:func:`._grid.bridge`). 40 (2 m) covers the start gap between the start
            patch and the first laser hit (17-35 cells on rough ground) and the lee of the
            crests (1-2 cells). Before issue 15's seventh pass (0) the front wheel was
            dead-reckoned level over a gap and never re-aligned with the cell it entered:
            on rough ground the profile drifted by metres (ground RMSE 0.94 m, 200 runs).
            The start gap is bridged from the patch's slope prior and the first cell by
            their variances and, as before, not re-aligned on leaving it: re-aligned, a
            level start's first laser cell error costs pitch (corridor 0.174 -> 0.180 deg,
            curb one run of 200 lost).
        own_drift: take the dead-reckoning drift between two cells' writes (a crossing's
            process noise) from the accumulator of the steps' own terms, ``acc[3]``; False:
            from ``acc[0]``, as before issue 15's seventh pass, which holds the earlier
            crossings' drift terms again (exponential growth on rough ground, 3e8 m^2 in
            60 s; with the gaps bridged, NaN in some of 200 rough runs).
        map_tilt: the front wheel inherits the map's tilt. The lasers write the ground with
            the filter's pitch, whose error is ``beta_th = P_rb / P_bb`` (about -0.9) times the
            bias error ``e_b``; so the map is tilted by ``-beta_th e_b`` and the front wheel,
            dead-reckoned over it, gains ``-beta_th e_b dx`` of height error per step. That is
            the coefficient of the step's height change on the bias (``u.dz_bias``, and
            ``acc[2]``, which the grid and rear-wheel rows difference against each cell's
            value at its write). Before issue 15's tenth pass (False) the coefficient was the
            difference of the two cells' own stored coefficients (``beta_h``, their heights
            relative to the wheel at the write), which telescopes to the relative part only:
            ``acc[2]`` stayed at 0.1-0.4 where the truth's regression grows as ``x`` (28 at
            28 m), and with the start drawn from the prior the absolute pitch was 1.6x
            overconfident (theta_r NEES 1.59, 11% of 200 corridor runs lost). Summing the
            cells' whole coefficients instead (their ``acc[2]`` at the write included) follows
            the truth too, but jumps between cells written by different lasers or after a
            reacquisition, and those jumps lost level-start runs at kinks; the coefficient
            of the mode is smooth. The step's mean is unchanged (the cells' ``b_ref``
            correction, as before).
        alpha_rate_share: the share of the wheel-line rate's error (``NoiseParams.alpha_rate``
            and the grid slopes' variance under the wheels) that the suspension rate
            ``omega_s`` takes; the suspension angle ``theta_s`` integrates all of it. The error
            is that of the grid slopes the wheels roll over, which persists over metres of
            cells, so the angle it integrates to walks further than a white rate error of
            the same size would take it, while one step's rate error is smaller. With all of
            it on the rate (1.0, before issue 15's tenth pass) ``omega_s`` was
            underconfident, NEES 0.40 on the corridor (200 runs, start from the prior), with
            ``theta_s`` at 1.07. 0.5 is a calibration on that corridor with the slope walk
            ``NoiseParams.slope`` of 0.02: omega_s / theta_s NEES 0.84 / 1.09 (0.4: 1.18 / 1.08;
            0.45: 0.99 / 1.08; 0.6, the tenth pass's value for the walk of 0.1, 0.63 / 1.10).
            0.45 would fit better, but there the fit of ``jaxsam tune`` stalls at a jump of
            the innovation NLL (laser 0's grid row reads a cell or not by who wrote it, and
            its hit straddles a cell boundary) with the gyro sigma at 0.77 of the truth; at
            0.5 it converges (1.08).
    """

    grid_origin: float = eqx.field(default=-2.0, static=True)
    grid_resolution: float = eqx.field(default=0.05, static=True)
    n_cells: int = eqx.field(default=900, static=True)
    gate_prob: float = eqx.field(default=0.999, static=True)
    gate_softness: float = eqx.field(default=0.05, static=True)
    irregularity_height: float = eqx.field(default=0.05, static=True)
    irregularity_slope: float = eqx.field(default=0.3, static=True)
    irregularity_distance: float = eqx.field(default=0.05, static=True)
    irregularity_angle: float = eqx.field(default=0.5 * DEG, static=True)
    min_incidence: float = eqx.field(default=M.MIN_INCIDENCE, static=True)
    jump_distance: float = eqx.field(default=0.03, static=True)
    reacquire_after: int = eqx.field(default=4, static=True)
    reinit_after: float = eqx.field(default=1.0, static=True)
    line_length: float = eqx.field(default=0.0, static=True)
    slope_fallback: float = eqx.field(default=0.05, static=True)
    keep_covariance: bool = eqx.field(default=False, static=True)
    disabled: tuple = eqx.field(default=(), static=True)
    grid_correlation: float = eqx.field(default=0.3, static=True)
    schmidt_bias: bool = eqx.field(default=True, static=True)
    track_window: float = eqx.field(default=0.2, static=True)
    footprint: float | None = eqx.field(default=4e-5, static=True)
    gap_cells: int = eqx.field(default=40, static=True)
    own_drift: bool = eqx.field(default=True, static=True)
    map_tilt: bool = eqx.field(default=True, static=True)
    alpha_rate_share: float = eqx.field(default=0.5, static=True)

    def __check_init__(self):
        if not (self.grid_resolution > 0 and self.n_cells >= 2):
            raise ValueError(f"FilterConfig needs grid_resolution > 0 and n_cells >= 2, got "
                             f"{self.grid_resolution}, {self.n_cells}")
        if not 0.5 < self.gate_prob < 1.0:
            raise ValueError(f"FilterConfig.gate_prob must be in (0.5, 1), got {self.gate_prob}")
        if not self.gate_softness > 0:
            raise ValueError(f"FilterConfig.gate_softness must be > 0, got {self.gate_softness}")
        if not 0.0 < self.alpha_rate_share <= 1.0:
            raise ValueError(f"FilterConfig.alpha_rate_share must be in (0, 1], got "
                             f"{self.alpha_rate_share}")

    @property
    def gates(self) -> tuple[float, float]:
        """Chi-square thresholds for 1 and 2 degrees of freedom
        (:func:`jaxsam.montecarlo.chi2.chi2_quantile`, evaluated eagerly as Python floats,
        also while a caller is being traced)."""
        return _gates(self.gate_prob)


def config_for(inputs: FilterInputs, vehicle: Vehicle, prior: Prior | None = None,
               **kwargs) -> FilterConfig:
    """A :class:`FilterConfig` whose grid covers the run of ``inputs`` (concrete inputs)."""
    x0 = 0.0 if prior is None else float(prior.x_front)
    res = kwargs.pop("grid_resolution", 0.05)
    travel = float(jnp.sum(jnp.abs(inputs.dx)))
    ahead = float(np.max(vehicle.nominal_hit_distance())) * 2.0 + 1.0
    origin = x0 - vehicle.wheel_dist - 1.0
    n = int(math.ceil((x0 + travel + ahead - origin) / res)) + 1
    return FilterConfig(grid_origin=origin, grid_resolution=res, n_cells=n, **kwargs)


class Flags(NamedTuple):
    """Per-step flags; groups ``G`` are ``laser_i`` ..., ``imu``, ``gyro``, ``rear_wheel``,
    ``grid_i`` ... (``jaxsam.vertical.group_labels``).

    Attributes:
        used: ``(T, G)`` the group updated the state.
        invalid: ``(T, G)`` no usable input (NaN range, no ground under the beam, grazing
            or jumped range, wheel or hit cell never filled).
        gated: ``(T, G)`` the group was beyond its gate on the first pass.
        skipped: ``(T, G)`` a valid input that was not used: a laser range rejected as
            grazing or jumped (the IMU, gyro and grid rows are never skipped).
        inflated: ``(T, G)`` the group was still beyond its gate after the redo and its
            noise was inflated to the gate (robust kernel).
        irregular: ``(T, n_lasers)`` surface irregularity: a laser/grid gate fired and the
            element was inflated, or the element was reacquired.
        grazing: ``(T, n_lasers)`` the predicted beam meets its element below
            ``min_incidence`` (or not at all): the range is rejected, the element reacquired.
        jump: ``(T, n_lasers)`` the hit point jumped: rejected and reacquired.
        reinit: ``(T,)`` the filter declared its track lost and re-initialised.
    """

    used: Bool[Array, "T G"]
    invalid: Bool[Array, "T G"]
    gated: Bool[Array, "T G"]
    skipped: Bool[Array, "T G"]
    inflated: Bool[Array, "T G"]
    irregular: Bool[Array, "T n"]
    grazing: Bool[Array, "T n"]
    jump: Bool[Array, "T n"]
    reinit: Bool[Array, "T"]


class FilterOutput(NamedTuple):
    """What :func:`vertical_filter` returns.

    Attributes:
        mean: ``(T, n)`` filtered states (``jaxsam.vertical.state_names``).
        var: ``(T, n)`` their variances.
        cov: ``(T, n, n)`` full covariances if ``config.keep_covariance`` else ``None``.
        acc: ``(T, 4)`` the front-wheel height's dead-reckoning accumulators (:class:`Grid`;
            ``acc[:, 2]`` its coefficient on the bias error, m/rad).
        x_front: ``(T,)`` along-track front-wheel position (odometry, m).
        z_front: ``(T,)`` dead-reckoned absolute front-wheel height (m).
        ground_z: ``(T, n_lasers)`` absolute ground height at each hit (m).
        nll: ``()`` innovation negative log-likelihood of the run (all used rows).
        nll_steps: ``(T,)`` its per-step terms.
        nll_sensors: ``()`` the same restricted to the sensor rows (laser range and eq. 22
            pseudo, IMU, gyro): the marginal of each step's innovation density over those
            rows (the rear-wheel and grid rows re-read the filter's own map).
        nis: ``(T, G)`` NIS per group on the final pass, after the robust inflation
            (0 where unused).
        nees: ``(T,)`` NEES against ``truth`` if given, else ``None``: over the states whose
            truth is finite (a NaN truth is undefined, e.g. the ground element of a beam that
            meets nothing, :func:`jaxsam.simulation.vertical.truth_states`), the marginal
            ``e_S^T P_SS^-1 e_S``.
        nees_dof: ``(T,)`` how many states that NEES covers (``n`` with a full truth), or
            ``None``.
        flags: :class:`Flags`.
        grid: the final :class:`Grid` (the estimated ground profile).
    """

    mean: Array
    var: Array
    cov: Array | None
    x_front: Array
    z_front: Array
    ground_z: Array
    nll: Array
    nll_steps: Array
    nll_sensors: Array
    nis: Array
    nees: Array | None
    flags: Flags
    grid: Grid
    nees_dof: Array | None = None
    acc: Array | None = None


class FilterState(NamedTuple):
    """The scan's carry.

    Attributes:
        mean: ``(n,)`` state mean; cov: ``(n, n)`` its covariance.
        x_front: front-wheel along-track position (m, odometry).
        z_front: its dead-reckoned absolute height (m).
        acc: ``(4,)`` the ``z_front`` dead-reckoning accumulators (see :class:`Grid`).
        grid: ``(n_cells, F)`` the packed ground grid (:mod:`._grid`).
        last: ``(1 + n_lasers,)`` grid cell last read by the rear wheel and each grid row.
        misses: ``(n_lasers,)`` steps in a row each laser was beyond its gate.
        imu_run: steps in a row the IMU was beyond its gate (lost-track detector).
    """

    mean: Float[Array, "n"]
    cov: Float[Array, "n n"]
    x_front: Float[Array, ""]
    z_front: Float[Array, ""]
    acc: Float[Array, "4"]
    grid: Float[Array, "C F"]
    last: Int[Array, "m"]
    misses: Int[Array, "nl"]
    imu_run: Int[Array, ""]


class StepData(NamedTuple):
    """One step's inputs: index ``k``, odometry ``dx`` (m), ``ranges`` (m), ``imu`` (rad),
    ``gyro`` (rad/s), ``dt`` (s)."""

    k: Int[Array, ""]
    dx: Float[Array, ""]
    ranges: Float[Array, "nl"]
    imu: Float[Array, ""]
    gyro: Float[Array, ""]
    dt: Float[Array, ""]


class Observation(NamedTuple):
    """The stacked measurement of one step (rows: ``jaxsam.vertical.measurement_labels``):
    value ``y``, prediction ``h``, Jacobian ``H``, noise variances ``R``, validity, and the
    grid cells the rear-wheel and grid rows read."""

    y: Array
    h: Array
    H: Array
    R: Array
    valid: Array
    cells: Array


class Gate(NamedTuple):
    """The gate's outcome: inflated predicted covariance ``P``, inflated noise ``R``
    (``(q, q)``), group NIS on the first pass and before the robust inflation, the element
    irregularity weights ``(n_lasers,)`` and the robust inflation factors per group."""

    P: Array
    R: Array
    nis1: Array
    nis2: Array
    irregular: Array
    lam: Array


class _Layout(NamedTuple):
    """Static row and group layout for ``n_lasers`` (from :mod:`._model`), built once."""

    nl: int
    n: int
    nw: int
    row_group: np.ndarray      # (q,) group of each row
    first_row: np.ndarray      # (G,) first row of each group
    pairs: list                # row pairs of the 2-dof groups (the lasers), in group order
    singles: list              # rows of the 1-dof groups, in group order
    dof: np.ndarray            # (G,)
    imu: int                   # group ids
    gyro: int
    wheel: int
    grid: list
    same_group: np.ndarray     # (q, q) rows in one group
    sensor_row: np.ndarray     # (q,) laser, IMU, gyro rows
    n_sensor: int              # their number: they are the leading rows


def _layout(nl: int) -> _Layout:
    groups = M.measurement_groups(nl)
    G = int(groups.max()) + 1
    rows = [np.flatnonzero(groups == g) for g in range(G)]
    pairs = [tuple(r) for r in rows if len(r) == 2]
    singles = [int(r[0]) for r in rows if len(r) == 1]
    assert [g for g in range(G) if len(rows[g]) == 2] == list(range(len(pairs)))
    ns = int(np.sum(groups < nl + 2))
    assert np.all(groups[:ns] < nl + 2) and np.all(groups[ns:] >= nl + 2)  # sensor rows lead
    return _Layout(nl=nl, n=M.state_size(nl), nw=M.process_noise_size(nl), row_group=groups,
                   first_row=np.asarray([r[0] for r in rows]), pairs=pairs, singles=singles,
                   dof=np.array([len(r) for r in rows]), imu=nl, gyro=nl + 1, wheel=nl + 2,
                   grid=[nl + 3 + i for i in range(nl)],
                   same_group=(groups[:, None] == groups[None, :]).astype(float),
                   sensor_row=groups < nl + 2, n_sensor=int(np.sum(groups < nl + 2)))


def _nis_groups(nu, S, lay: _Layout):
    """NIS per group, closed form: 2x2 blocks at row pairs, then 1x1 rows."""
    out = []
    if lay.pairs:
        i0 = np.asarray([p[0] for p in lay.pairs])
        i1 = np.asarray([p[1] for p in lay.pairs])
        a, bb, c = S[i0, i0], S[i0, i1], S[i1, i1]
        p, q = nu[i0], nu[i1]
        out.append((c * p * p - 2 * bb * p * q + a * q * q) / (a * c - bb * bb))
    if lay.singles:
        i = np.asarray(lay.singles)
        out.append(nu[i] ** 2 / S[i, i])
    return jnp.concatenate(out)


def smooth_step(u):
    """C1 step with compact support: 0 for ``u <= -1``, 1 for ``u >= 1``, cubic between."""
    t = jnp.clip(0.5 * (u + 1.0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def smooth_relu(u):
    """C1 ramp with compact support: 0 for ``u <= -1``, ``u`` for ``u >= 1``,
    ``(u + 1)^2 / 4`` between (the integral of a linear step; Huber-like)."""
    return jnp.where(u >= 1.0, u, 0.25 * jnp.clip(u + 1.0, 0.0, None) ** 2)


# --------------------------------------------------------------------------- the four steps


def predict(state: FilterState, d: StepData, params: NoiseParams, vehicle: Vehicle,
            cfg: FilterConfig) -> tuple[FilterState, Array]:
    """Fetch the slopes under the wheels, propagate ``(mean, cov)`` one step and dead-reckon
    the front wheel. Returns the predicted state and, per laser, whether its predicted beam
    meets its element's ground line at ``min_incidence`` or more."""
    lay = _layout(vehicle.n_lasers)
    n, nl, b = lay.n, lay.nl, vehicle.wheel_dist
    x, P, xf, dx, dt, grid = state.mean, state.cov, state.x_front, d.dx, d.dt, state.grid
    xf2 = xf + dx
    sig_fb2 = cfg.slope_fallback ** 2
    alpha = x[M.I_THETA_R] - x[M.I_THETA_S]
    cos_a = jnp.cos(alpha)

    def slope_under(xq):
        v = _grid.read(cfg, grid, xq)
        w = v["written"]
        s, vs, bs = (jnp.where(w, v[k], f) for k, f in (("s", 0.0), ("var_s", sig_fb2),
                                                        ("beta_s", 0.0)))
        return s - bs * v["b_ref"], vs, bs, s, v["b_ref"]   # bias-considered slope

    def pair_var(va, vb, wa, wb, ka, kb):
        # the variance of the difference of two cells' height errors (see below)
        track = (wa == wb) & (wa < nl) & (wa >= 0) \
            & (jnp.abs(kb - ka) * dt <= cfg.track_window + 1e-9)
        return jnp.where(track, jnp.abs(va - vb), va + vb)

    sc_f, vs_f, bs_f, s_f, bref_f = slope_under(xf + 0.5 * dx)
    sc_r, vs_r, bs_r, _, _ = slope_under(xf - b * cos_a + 0.5 * dx)
    # front-wheel height change: the secant of the grid heights under the front wheel; each
    # cell's error is beta_h (b_ref - bias) + residual, a known bias dependence. A cell the
    # lasers never wrote is bridged by the line between the written cells around it
    # (_grid.bridge, within cfg.gap_cells), so the secant telescopes across the gap.
    f1, f2 = (_grid.bridge(cfg, grid, xq, cfg.gap_cells) for xq in (xf, xf2))
    # leaving the start gap the front wheel is not re-aligned with the first cell
    both = f1["known"] & f2["known"] & ~(f1["patch_gap"] & ~f2["gap"])
    crossed = (f1["written"] & f2["written"] & (f1["cell"] != f2["cell"])).astype(float)
    dz_meas = jnp.where(both, f2["z"] - f1["z"], dx * s_f)
    a_inc = jnp.where(both, f2["a"] - f1["a"], dx * bs_f * bref_f)
    b_inc = jnp.where(both, f2["beta_h"] - f1["beta_h"], dx * bs_f)
    if cfg.map_tilt:
        # the map's tilt, not the cells' relative coefficients (FilterConfig.map_tilt); the
        # mean keeps the cells' b_ref correction: dz_front + dz_bias * bias is unchanged
        b_map = -dx * P[M.I_THETA_R, M.I_BIAS] / P[M.I_BIAS, M.I_BIAS]
        a_inc = a_inc + (b_map - b_inc) * x[M.I_BIAS]
        b_inc = b_map
    # Crossing into the next cell, the secant is the difference of two cells written at
    # different times (often by different lasers): their errors differ by both cells' own
    # height errors and by the dead-reckoning drift between the two writes. That difference
    # moves z_f, and with it every relative height h_i, so it is process noise here (taken
    # as independent: conservative, the two writes' errors are mostly positively
    # correlated). Leaving it out (as before issue 15's second pass) let a 2 cm step
    # between a laser-1 and a laser-0 cell move h_0, h_1 by 2 cm in one step while their
    # sigma shrank, and the pitch by 0.45 deg (curb, 3 of 20 runs lost; the NEES of theta_s,
    # h_i, s_i grew linearly with time on level ground).
    # Two cells written by one laser within cfg.track_window seconds are consecutive writes
    # of one element track: their height errors are that element's error at two nearby
    # times, nearly the same, so their difference has the variance |var_1 - var_2|, not
    # var_1 + var_2. (Independent errors there, as before, put twice a cell's variance on
    # every h_i at every crossing on smooth ground, and the gyro sigma fitted by the NLL
    # absorbed it: 0.57 of the truth; 0.82 with a 2-step window, 0.93 with 4 steps.)
    # The drift between the two writes is the difference of acc[3], the variance of the
    # crossings' own terms (cells, height walk), not of acc[0]: acc[0] holds every
    # crossing's drift term as well, and taking the drift from it counted the drift of
    # earlier crossings again at each one (exponential growth on rough ground, 3e8 m^2 in
    # 60 s; with the gaps bridged, NaN in 200 runs). acc[0] itself is unchanged: the
    # conservative variance the grid and rear-wheel rows use (cfg.own_drift False: the old).
    walk = params.height ** 2 * cfg.grid_resolution
    own = crossed * (walk + pair_var(f1["var_h"], f2["var_h"], f1["writer"], f2["writer"],
                                     f1["step"], f2["step"]))
    dk = "acc3" if cfg.own_drift else "acc0"
    drift = crossed * jnp.abs(f2[dk] - f1[dk])
    # A step inside a bridged gap carries, in proportion to its length, the variance of one
    # crossing between the gap's end cells, plus the ground's departure from the line (the
    # height walk over the step); no crossing term at the gap's edges (the line is
    # continuous with both end cells).
    g = {k: jnp.where(f2["gap"], f2[k], f1[k]) for k in ("end_var_h", "end_" + dk, "end_writer",
                                                         "end_step", "gap_len")}
    in_gap = both & (f1["gap"] | f2["gap"])
    frac = jnp.where(in_gap, jnp.abs(dx) / g["gap_len"], 0.0)
    own = own + frac * pair_var(*g["end_var_h"], *g["end_writer"], *g["end_step"]) \
        + jnp.where(in_gap, params.height ** 2 * jnp.abs(dx), 0.0)
    drift = drift + frac * jnp.abs(g["end_" + dk][1] - g["end_" + dk][0])
    own_var = dx * dx * vs_f + jnp.where(both, own, 0.0)
    dz_var = own_var + jnp.where(both, drift, 0.0)
    scale = dx / (b * cos_a * dt)
    u = StepInput(dt=dt, dx=dx, dz_front=dz_meas - a_inc, alpha_rate=scale * (sc_r - sc_f),
                  dz_bias=b_inc, alpha_rate_bias=scale * (bs_r - bs_f),
                  rate_share=cfg.alpha_rate_share)
    alpha_var = scale * scale * (vs_r + vs_f)

    def f(xw):
        return M.predict_state(vehicle, xw[:n], u, xw[n:], cfg.min_incidence)

    xw = jnp.concatenate([x, jnp.zeros(lay.nw)])
    x_pred, beam_ok = f(xw)
    J = jax.jacfwd(lambda v: f(v)[0])(xw)
    moved = jnp.stack([x_pred[M.i_d(i)] + dx - x[M.i_d(i)] for i in range(nl)])
    # the footprint's along-ground length: range / sin(incidence) per radian of beam
    fp = None
    if cfg.footprint is not None:
        th2, ts2 = x_pred[M.I_THETA_R], x_pred[M.I_THETA_S]
        spot = []
        for i in range(nl):
            rng_i = M.laser_vector(vehicle, th2, ts2, x_pred[M.i_d(i)], x_pred[M.i_h(i)], i)[0]
            sin_i = jnp.maximum(jnp.sin(M.incidence(vehicle, th2, x_pred[M.i_s(i)], i)),
                                np.sin(cfg.min_incidence))
            spot.append(jnp.abs(rng_i) / sin_i)
        fp = cfg.footprint * jnp.stack(spot)
    Gs = J[:, n:] * M.process_noise_std(params, u, moved, dz_var, alpha_var, fp)[None, :]
    P_pred = J[:, :n] @ P @ J[:, :n].T + Gs @ Gs.T
    new = state._replace(mean=x_pred, cov=0.5 * (P_pred + P_pred.T), x_front=xf2,
                         z_front=state.z_front + dz_meas,
                         acc=state.acc + jnp.stack([dz_var, a_inc, b_inc, own_var]))
    return new, beam_ok


def _hit_of(vehicle, x, r, i):
    """Hit point ``[d, h]`` (m, relative to the front wheel) of range ``r`` from laser ``i``."""
    p = M.laser_origin(vehicle, x[M.I_THETA_R], x[M.I_THETA_S], i)
    beta = x[M.I_THETA_R] + jnp.asarray(vehicle.laser_tilt)[i]
    return jnp.stack([p[0] + r * jnp.cos(beta), p[2] - r * jnp.sin(beta)])


def reacquire(state: FilterState, ranges: Array, beam_ok: Array, params: NoiseParams,
              vehicle: Vehicle, cfg: FilterConfig) -> tuple[FilterState, Array, Array]:
    """Re-initialise the ground elements of lasers that are grazing (``~beam_ok``), jumped, or
    lost (see the module docstring). Returns ``(state, reinit, jump)`` (``(n_lasers,)``)."""
    x, P = state.mean, state.cov
    eye = jnp.eye(x.shape[0])
    rng_ok = jnp.isfinite(ranges) & (ranges > 0)
    jumps, reinits = [], []
    for i in range(vehicle.n_lasers):
        ri = jnp.where(rng_ok[i], ranges[i], 1.0)
        g0 = _hit_of(vehicle, x, ri, i)
        # a shift the element's own uncertainty does not explain (3 sigma) by more than
        # jump_distance
        thr = cfg.jump_distance + 3.0 * jnp.sqrt(P[M.i_d(i), M.i_d(i)])
        jump = rng_ok[i] & beam_ok[i] & (jnp.abs(g0[0] - x[M.i_d(i)]) > thr)
        reinit = rng_ok[i] & (~beam_ok[i] | jump | (state.misses[i] >= cfg.reacquire_after))
        Jx = jax.jacfwd(_hit_of, argnums=1)(vehicle, x, ri, i)
        Jr = jax.jacfwd(_hit_of, argnums=2)(vehicle, x, ri, i)
        Tm = eye.at[M.i_d(i)].set(Jx[0]).at[M.i_h(i)].set(Jx[1]).at[M.i_s(i)].set(0.0)
        x_r = x.at[M.i_d(i)].set(g0[0]).at[M.i_h(i)].set(g0[1]).at[M.i_s(i)].set(0.0)
        Rr = params.range ** 2 * jnp.outer(Jr, Jr) + jnp.diag(jnp.stack([params.pseudo ** 2, 0.0]))
        dh = np.array([M.i_d(i), M.i_h(i)])
        P_r = (Tm @ P @ Tm.T).at[dh[:, None], dh[None, :]].add(Rr)
        P_r = P_r.at[M.i_s(i), M.i_s(i)].set(cfg.irregularity_slope ** 2)
        x = jnp.where(reinit, x_r, x)
        P = jnp.where(reinit, P_r, P)
        jumps.append(jump)
        reinits.append(reinit)
    return state._replace(mean=x, cov=P), jnp.stack(reinits), jnp.stack(jumps)


def observe(state: FilterState, d: StepData, usable: Array, params: NoiseParams,
            vehicle: Vehicle, cfg: FilterConfig) -> Observation:
    """The step's measurement rows at the predicted state: both lasers' range and eq. 22
    pseudo rows (where ``usable``), IMU, gyro, the rear wheel (eq. 23) against the grid,
    and the grid height at each hit. Grid readings carry the bias regression and the
    dead-reckoning accumulators as a consider correction (see :mod:`._model`, point 5)."""
    lay = _layout(vehicle.n_lasers)
    nl, b, grid, x = lay.nl, vehicle.wheel_dist, state.grid, state.mean
    kappa = max(1.0, cfg.grid_correlation / cfg.grid_resolution)
    zf, acc = state.z_front, state.acc
    y, valid, R, hb = [], [], [], []
    for i in range(nl):
        y += [jnp.where(usable[i], d.ranges[i], 0.0), 0.0]
        valid += [usable[i], usable[i]]
        # the ground under the hit departs from the element's line (height random walk over
        # line_length), seen by the range through the incidence angle
        sin_inc = jnp.maximum(jnp.sin(M.incidence(vehicle, x[M.I_THETA_R], x[M.i_s(i)], i)),
                              np.sin(cfg.min_incidence))
        R += [params.range ** 2 + params.height ** 2 * cfg.line_length / sin_inc ** 2,
              params.pseudo ** 2]
        hb += [0.0, 0.0]
    imu_ok, gyro_ok = jnp.isfinite(d.imu), jnp.isfinite(d.gyro)
    y += [jnp.where(imu_ok, d.imu, 0.0), jnp.where(gyro_ok, d.gyro, 0.0)]
    valid += [imu_ok, gyro_ok]
    R += [jnp.where(d.dx != 0.0, params.imu, params.imu_rest) ** 2, params.gyro ** 2]
    hb += [0.0, 0.0]

    def grid_row(v, last, own):
        # grid value - z_f = relative truth + (A1 - A2) - (B1 - B2) bias + beta (b_ref - bias)
        y.append(v["z"] - zf - (v["acc1"] - acc[1]) - v["beta_h"] * v["b_ref"])
        hb.append(acc[2] - v["acc2"] - v["beta_h"])
        valid.append(v["written"] & (v["cell"] != last) & own)
        # plus the extrapolation from the cell's point: slope error and the ground's own
        # departure from a line (the height random walk of the process model)
        extra = v["var_s"] * v["dist"] ** 2 + params.height ** 2 * jnp.abs(v["dist"])
        R.append(kappa * (v["var_h"] + jnp.maximum(acc[0] - v["acc0"], 0.0) + params.grid ** 2)
                 + extra)
        return v["cell"]

    rear = _grid.read(cfg, grid, state.x_front - b * jnp.cos(x[M.I_THETA_R] - x[M.I_THETA_S]))
    cells = [grid_row(rear, state.last[0], True)]
    R[-1] = R[-1] + params.wheel ** 2
    for i in range(nl):
        hit = _grid.read(cfg, grid, state.x_front + x[M.i_d(i)])
        cells.append(grid_row(hit, state.last[1 + i], hit["writer"] != i))
    hb = jnp.stack([jnp.asarray(v, dtype=float) for v in hb])
    H = jax.jacfwd(lambda xx: M.measure(vehicle, xx))(x).at[:, M.I_BIAS].add(hb)
    off = [lab in cfg.disabled or (lab.startswith("grid_") and "grid" in cfg.disabled)
           for lab in M.group_labels(nl)]
    enabled = jnp.asarray(~np.asarray(off)[lay.row_group])
    return Observation(y=jnp.stack(y), h=M.measure(vehicle, x) + hb * x[M.I_BIAS], H=H,
                       R=jnp.stack(R), valid=jnp.stack(valid) & enabled, cells=jnp.stack(cells))


def gate(P: Array, obs: Observation, vehicle: Vehicle, cfg: FilterConfig) -> Gate:
    """Smooth two-pass gate (module docstring): inflate irregular elements and bumped robot
    angles, then inflate the noise of every group still beyond its gate to the gate."""
    lay = _layout(vehicle.n_lasers)
    nl, n = lay.nl, lay.n
    tau = cfg.gate_softness
    g1, g2 = cfg.gates
    k = jnp.asarray(np.where(lay.dof == 1, g1, g2))
    v = obs.valid
    Hv = jnp.where(v[:, None], obs.H, 0.0)
    nu = jnp.where(v, obs.y - obs.h, 0.0)
    Rv = jnp.where(v, obs.R, 1.0)
    gvalid = v[lay.first_row]
    nis1 = _nis_groups(nu, Hv @ P @ Hv.T + jnp.diag(Rv), lay)
    rho = jnp.where(gvalid, smooth_step((nis1 / k - 1.0) / (2.0 * tau)), 0.0)
    irr = 1.0 - (1.0 - rho[:nl]) * (1.0 - rho[jnp.asarray(lay.grid)])
    bump = 1.0 - (1.0 - rho[lay.imu]) * (1.0 - rho[lay.gyro]) * (1.0 - rho[lay.wheel])
    infl = jnp.zeros(n)
    for i in range(nl):
        infl = infl + irr[i] * jnp.zeros(n).at[M.i_d(i)].set(cfg.irregularity_distance ** 2) \
            .at[M.i_h(i)].set(cfg.irregularity_height ** 2).at[M.i_s(i)].set(cfg.irregularity_slope ** 2)
    a2 = cfg.irregularity_angle ** 2
    infl = infl + bump * jnp.zeros(n).at[jnp.array([M.I_THETA_R, M.I_THETA_S])].set(a2) \
        .at[jnp.array([M.I_OMEGA_R, M.I_OMEGA_S])].set(a2 / 0.04)
    P2 = P + jnp.diag(infl)
    S2 = Hv @ P2 @ Hv.T + jnp.diag(Rv)
    nis2 = _nis_groups(nu, S2, lay)
    lam = 1.0 + tau * smooth_relu((nis2 / k - 1.0) / tau)
    lam = jnp.where(gvalid, lam, 1.0)
    # noise inflated so that the group's S block is lam times larger: NIS -> NIS / lam
    R = jnp.diag(Rv) + lay.same_group * S2 * (lam[lay.row_group] - 1.0)[:, None]
    R = jnp.where(v[:, None] & v[None, :], R, jnp.diag(Rv) * 1.0)
    return Gate(P=P2, R=R, nis1=nis1, nis2=nis2, irregular=irr, lam=lam)


def update(state: FilterState, obs: Observation, g: Gate, d: StepData, vehicle: Vehicle,
           cfg: FilterConfig) -> tuple[FilterState, Array, Array]:
    """Joseph-form Kalman update with the gate's ``P`` and ``R`` (the IMU bias a consider
    state while moving). Returns the state and the step's NLL over all used rows and over
    the sensor rows."""
    lay = _layout(vehicle.n_lasers)
    v = obs.valid
    Hm = jnp.where(v[:, None], obs.H, 0.0)
    nu = jnp.where(v, obs.y - obs.h, 0.0)
    PHt = g.P @ Hm.T
    S = Hm @ PHt + g.R
    gain_mask = None
    if cfg.schmidt_bias:
        gain_mask = jnp.ones(lay.n).at[M.I_BIAS].set(jnp.where(d.dx != 0.0, 0.0, 1.0))
    up = condition(state.mean, g.P, PHt, S, nu, H=Hm, R=g.R, gain_mask=gain_mask)
    log2pi = jnp.log(2.0 * jnp.pi)
    nll = 0.5 * (up.nis + up.logdet + jnp.sum(v) * log2pi)
    # the sensor rows are the leading rows (static layout), and an unused row of S is an
    # identity row: the marginal density of the sensor rows is that of S's leading block,
    # whose Cholesky factor is the leading block of the update's (no second factorisation)
    ks = lay.n_sensor
    L = up.chol[:ks, :ks]
    ws = jax.scipy.linalg.solve_triangular(L, nu[:ks], lower=True)
    nll_s = 0.5 * (ws @ ws + 2.0 * jnp.sum(jnp.log(jnp.diag(L)))
                   + jnp.sum(v[:ks]) * log2pi)
    P = up.cov + 1e-12 * jnp.eye(lay.n)  # keeps P numerically positive definite
    return state._replace(mean=up.mean, cov=P), nll, nll_s


def reinitialise(state: FilterState, d: StepData, lost: Array, params: NoiseParams,
                 cfg: FilterConfig) -> FilterState:
    """Where ``lost``: restart the robot states from the IMU (minus the bias estimate) and the
    gyro with their sigmas (plus ``irregularity_angle`` for the suspension), decorrelated
    from the ground, and force every element to be reacquired at the next range."""
    x, P = state.mean, state.cov
    imu = jnp.where(jnp.isfinite(d.imu), d.imu, x[M.I_THETA_R] + x[M.I_BIAS])
    gyro = jnp.where(jnp.isfinite(d.gyro), d.gyro, x[M.I_OMEGA_R])
    x_r = x.at[M.I_THETA_R].set(imu - x[M.I_BIAS]).at[M.I_OMEGA_R].set(gyro) \
        .at[M.I_THETA_S].set(0.0).at[M.I_OMEGA_S].set(0.0)
    robot = jnp.array([M.I_THETA_R, M.I_OMEGA_R, M.I_THETA_S, M.I_OMEGA_S])
    keep = jnp.ones(x.shape[0]).at[robot].set(0.0)
    sig = jnp.stack([params.imu, params.gyro, 2 * params.imu, 2 * params.gyro])
    P_r = P * keep[:, None] * keep[None, :]
    P_r = P_r.at[robot, robot].set(sig ** 2 + jnp.stack([P[M.I_BIAS, M.I_BIAS], 0.0, 0.0, 0.0]))
    return state._replace(mean=jnp.where(lost, x_r, x), cov=jnp.where(lost, P_r, P),
                          misses=jnp.where(lost, cfg.reacquire_after, state.misses),
                          imu_run=jnp.where(lost, 0, state.imu_run))


def _store(state: FilterState, write: Array, k, vehicle: Vehicle, cfg: FilterConfig):
    """Store the filtered ground elements where ``write`` (near laser last: it wins a cell)."""
    x, P, grid = state.mean, state.cov, state.grid
    pbb = P[M.I_BIAS, M.I_BIAS]
    for i in reversed(range(vehicle.n_lasers)):
        bh, bs = P[M.i_h(i), M.I_BIAS] / pbb, P[M.i_s(i), M.I_BIAS] / pbb
        grid = _grid.write(cfg, grid, state.x_front + x[M.i_d(i)], write[i],
                           z=state.z_front + x[M.i_h(i)], s=x[M.i_s(i)],
                           var_h=jnp.maximum(P[M.i_h(i), M.i_h(i)] - bh * bh * pbb, 1e-12),
                           var_s=jnp.maximum(P[M.i_s(i), M.i_s(i)] - bs * bs * pbb, 1e-12),
                           acc0=state.acc[0], acc1=state.acc[1], acc2=state.acc[2],
                           acc3=state.acc[3],
                           beta_h=bh, beta_s=bs, b_ref=x[M.I_BIAS], writer=float(i),
                           step=k.astype(float))
    return state._replace(grid=grid)


def _nees(x, P, truth):
    """``e_S^T P_SS^-1 e_S`` over the states ``S`` whose ``truth`` is finite (all of them
    with a full truth; the others' rows and columns are replaced by the identity and their
    error by 0, which gives the marginal exactly), through the Cholesky factor of the correlation matrix
    ``D^-1 P D^-1`` (``D = sqrt(diag P)``; 1e-12 added to its unit diagonal). Where that
    factorisation fails, P is indefinite beyond round-off (seen once in 240000 steps: rough
    ground, 200 runs, run 68, step 1195) and 1e-3 is added instead, so one such step does
    not turn the time-mean ANEES into NaN.
    This was an eigen-decomposition (``eigh``, eigenvalues floored at 1e-14 of the
    largest), which took 40% of the filter's time on one core (200 runs x 15 s: 1.85 s
    against 1.15 s with the Cholesky factor) for the same ANEES to 5 digits; P is positive
    definite by construction (Joseph update, 1e-12 I added each step), and the
    normalisation keeps the factorisation well conditioned across the states' scales."""
    known = jnp.isfinite(truth)
    e = jnp.where(known, x - jnp.where(known, truth, 0.0), 0.0)
    dinv = 1.0 / jnp.sqrt(jnp.diag(P))
    eye = jnp.eye(P.shape[0])
    C = jnp.where(known[:, None] & known[None, :], P * dinv[:, None] * dinv[None, :], eye)

    def q(jitter):
        L = jnp.linalg.cholesky(C + jitter * eye)
        w = jax.scipy.linalg.solve_triangular(L, e * dinv, lower=True)
        return w @ w

    q1 = q(1e-12)
    return jnp.where(jnp.isfinite(q1), q1, q(1e-3))


def filter_step(params: NoiseParams, vehicle: Vehicle, cfg: FilterConfig, state: FilterState,
                d: StepData, truth=None):
    """One step of the filter: ``(state, d) -> (state', outputs)`` (the scan body)."""
    lay = _layout(vehicle.n_lasers)
    nl = lay.nl
    g1 = cfg.gates[0]
    state, beam_ok = predict(state, d, params, vehicle, cfg)
    state, reinit, jump = reacquire(state, d.ranges, beam_ok, params, vehicle, cfg)
    rng_ok = jnp.isfinite(d.ranges) & (d.ranges > 0)
    obs = observe(state, d, rng_ok & beam_ok & ~reinit, params, vehicle, cfg)
    g = gate(state.cov, obs, vehicle, cfg)
    state, nll, nll_s = update(state, obs, g, d, vehicle, cfg)
    gvalid = obs.valid[lay.first_row]
    k1, k2 = cfg.gates
    k = jnp.asarray(np.where(lay.dof == 1, k1, k2))
    beyond = gvalid & (g.nis2 > k)
    state = _store(state, (gvalid[:nl] | reinit) & rng_ok, d.k, vehicle, cfg)
    imu_bad = gvalid[lay.imu] & (g.nis2[lay.imu] > g1)
    run = jnp.where(imu_bad, state.imu_run + 1, jnp.where(gvalid[lay.imu], 0, state.imu_run))
    lost = run.astype(float) * d.dt > cfg.reinit_after
    grid_used = jnp.concatenate([gvalid[lay.wheel][None], gvalid[jnp.asarray(lay.grid)]])
    state = state._replace(
        misses=jnp.where(gvalid[:nl] & beyond[:nl], state.misses + 1, 0),
        last=jnp.where(grid_used, obs.cells, state.last), imu_run=run)
    state = reinitialise(state, d, lost, params, cfg)
    skipped = jnp.zeros_like(gvalid).at[:nl].set(rng_ok & ~gvalid[:nl])
    out = dict(mean=state.mean, var=jnp.diag(state.cov), x_front=state.x_front, acc=state.acc,
               z_front=state.z_front, ground_z=state.z_front + state.mean[M.i_h(np.arange(nl))],
               nll=nll, nll_s=nll_s, nis=jnp.where(gvalid, g.nis2 / g.lam, 0.0),
               nees=None if truth is None else _nees(state.mean, state.cov, truth),
               nees_dof=None if truth is None else jnp.sum(jnp.isfinite(truth)),
               used=gvalid, invalid=~gvalid & ~skipped, gated=gvalid & (g.nis1 > k),
               skipped=skipped, inflated=beyond, irregular=(g.irregular > 0.5) | reinit,
               grazing=rng_ok & ~beam_ok, jump=jump, reinit=lost)
    if cfg.keep_covariance:
        out["cov"] = state.cov
    return state, out


def init_state(prior: Prior, vehicle: Vehicle, cfg: FilterConfig) -> FilterState:
    """The carry at step -1: the prior and the grid with its start patch."""
    nl = vehicle.n_lasers
    return FilterState(mean=prior.mean, cov=prior.cov, x_front=prior.x_front,
                       z_front=prior.z_front, acc=jnp.zeros(4),
                       grid=_grid.pack(initial_grid(cfg, vehicle, prior)),
                       last=jnp.full(1 + nl, -1, dtype=jnp.int32),
                       misses=jnp.zeros(nl, dtype=jnp.int32), imu_run=jnp.zeros((), jnp.int32))


def vertical_filter(params: NoiseParams, inputs: FilterInputs, vehicle: Vehicle,
                    prior: Prior | None = None, config: FilterConfig | None = None,
                    truth: Float[Array, "T n"] | None = None) -> FilterOutput:
    """Run the vertical EKF over a whole run: one ``lax.scan`` (jit- and vmap-able).

    Args:
        params: noise standard deviations (differentiate the returned ``nll`` with respect to
            them, e.g. through ``NoiseParams.from_log``).
        inputs: the run's measurements (:func:`make_inputs`).
        vehicle: geometry and suspension.
        prior: initial state (default :func:`default_prior`).
        config: grid layout and gates (default :func:`config_for` the inputs; pass one
            explicitly under ``jit``/``vmap`` so the grid size is static).
        truth: optional ``(T, n)`` true states; then ``nees`` is returned.

    Returns:
        :class:`FilterOutput`.
    """
    if prior is None:
        prior = default_prior(vehicle)
    if config is None:
        config = config_for(inputs, vehicle, prior)
    nl = vehicle.n_lasers
    n = M.state_size(nl)
    T = inputs.dx.shape[0]
    if inputs.ranges.shape != (T, nl):
        raise ValueError(f"inputs.ranges has shape {inputs.ranges.shape}, expected (T={T}, {nl})")
    if prior.mean.shape != (n,) or prior.cov.shape != (n, n):
        raise ValueError(f"prior mean/cov must have shapes ({n},)/({n}, {n}), got "
                         f"{prior.mean.shape}/{prior.cov.shape}")
    if truth is not None and truth.shape != (T, n):
        raise ValueError(f"truth must have shape (T={T}, {n}), got {truth.shape}")
    glabels = M.group_labels(nl)
    for name in config.disabled:
        if name not in glabels and name != "grid":
            raise ValueError(f"FilterConfig.disabled: unknown group {name!r}; known: {glabels}")
    params = NoiseParams(*[jnp.asarray(v, dtype=float) for v in params]).check()
    prior = prior._replace(patch_slope_sigma=jnp.asarray(prior.patch_slope_sigma, dtype=float))

    def body(state, xs):
        d, tr = xs
        return filter_step(params, vehicle, config, state, d, tr)

    data = StepData(jnp.arange(T, dtype=jnp.int32), inputs.dx, inputs.ranges, inputs.imu_pitch,
                    inputs.gyro_rate, jnp.broadcast_to(inputs.dt, (T,)))
    final, out = jax.lax.scan(body, init_state(prior, vehicle, config), (data, truth))
    flags = Flags(*(out[f] for f in Flags._fields))
    return FilterOutput(mean=out["mean"], var=out["var"], cov=out.get("cov"),
                        x_front=out["x_front"], z_front=out["z_front"], ground_z=out["ground_z"],
                        nll=jnp.sum(out["nll"]), nll_steps=out["nll"],
                        nll_sensors=jnp.sum(out["nll_s"]), nis=out["nis"],
                        nees=out["nees"], flags=flags, grid=_grid.unpack(final.grid),
                        nees_dof=out["nees_dof"], acc=out["acc"])


def innovation_nll(params: NoiseParams, inputs: FilterInputs, vehicle: Vehicle,
                   prior: Prior | None = None, config: FilterConfig | None = None) -> Array:
    """The filter's innovation negative log-likelihood (a scalar), for tuning by gradient."""
    return vertical_filter(params, inputs, vehicle, prior, config).nll
