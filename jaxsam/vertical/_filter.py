"""The vertical EKF (paper section IV.B-C, Fig. 12) as one ``jax.lax.scan`` over time.

Per step (Fig. 12): fetch the ground under the wheels and at the laser hits from the grid
carried through the scan, predict (odometry, grid slopes), update with both lasers'
centre-beam ranges and eq. 22 pseudo-measurements, the IMU pitch, the gyro rate, the
rear-wheel height of eq. 23 and the grid heights at the hit points, gate every measurement
group on its normalised innovation squared (NIS), and store the filtered ground states back
into the grid.

Gating (paper: "if the innovation is too large, increase the uncertainty and redo the
prediction"): when a laser or grid group fails its chi-square gate, the predicted ground
covariance of that laser's element is inflated by ``FilterConfig.irregularity_*`` and the
update is redone; the step is flagged as a surface irregularity for that laser. An IMU,
gyro or rear-wheel gate inflates the robot angles and rates instead (a bump), so good
sensors are not locked out. Groups that still fail the gate after the redo are skipped
(flagged). Inputs that are NaN, not positive, or whose beam cannot meet the ground, are
skipped and flagged as invalid. A laser whose element is lost (rejected several steps in a
row, or its predicted beam misses the element's ground line) is re-initialised from its
range (``FilterConfig.reacquire_after``), flagged as irregular.

The innovation negative log-likelihood ``sum_k 0.5 (nu' S^-1 nu + log det 2 pi S)`` over
the used rows is returned with the estimates; it is a smooth function of the noise
parameters for fixed gating decisions, so ``jax.grad`` of it is what the tuning code needs.

The grid is one-dimensional along the driven path (cells of ``grid_resolution`` m in the
odometry coordinate): the filter estimate for a scan line applies to the whole line
(paper section IV.B); the 2D traversability grid is built from the scans elsewhere.
"""

from __future__ import annotations

import math
import statistics
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _model as M
from ._model import DEG, NoiseParams, StepInput, Vehicle


def chi2_gate(p: float, dof: int) -> float:
    """Chi-square quantile for 1 or 2 degrees of freedom, closed form (Python floats)."""
    if dof == 1:
        z = statistics.NormalDist().inv_cdf(0.5 * (1.0 + p))
        return z * z
    if dof == 2:
        return -2.0 * math.log1p(-p)
    raise ValueError(f"chi2_gate: only 1 or 2 dof, got {dof}")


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
    """Initial state at step -1 (before the first measurement) and the known start patch.

    Attributes:
        mean: ``(n,)`` state mean.
        cov: ``(n, n)`` state covariance.
        x_front: along-track position of the front-wheel contact (m).
        z_front: its absolute height (m), the height datum of the run.
        patch_sigma: std of the known level patch under the vehicle (m), written into the
            grid from the rear wheel to the front wheel; this is what makes the IMU bias
            observable at the start.
    """

    mean: Float[Array, "n"]
    cov: Float[Array, "n n"]
    x_front: Float[Array, ""]
    z_front: Float[Array, ""]
    patch_sigma: Float[Array, ""]


def default_prior(vehicle: Vehicle, *, x_front: float = 0.0, z_front: float = 0.0,
                  sigma_suspension: float = 0.5 * DEG, sigma_alpha: float = 0.02 * DEG,
                  sigma_rate: float = 0.2 * DEG, sigma_bias: float = 0.5 * DEG,
                  sigma_d: float = 0.05, sigma_h: float = 0.02, sigma_slope: float = 0.5 * DEG,
                  patch_sigma: float = 0.002) -> Prior:
    """A vehicle at rest on level ground: zero pitch, nominal hit distances, flat ground.

    ``theta_r = alpha + theta_s`` with independent ``alpha`` (wheel line, small: the start is
    level) and ``theta_s``, so ``theta_r`` and ``theta_s`` are correlated.
    """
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
    for i, d in enumerate(vehicle.nominal_hit_distance()):
        mean[M.i_d(i)] = d
        cov[M.i_d(i), M.i_d(i)] = sigma_d ** 2
        cov[M.i_h(i), M.i_h(i)] = sigma_h ** 2
        cov[M.i_s(i), M.i_s(i)] = sigma_slope ** 2
    return Prior(jnp.asarray(mean), jnp.asarray(cov), jnp.asarray(float(x_front)),
                 jnp.asarray(float(z_front)), jnp.asarray(float(patch_sigma)))


class FilterConfig(eqx.Module):
    """Static settings of the filter (grid layout, gates, irregularity inflation).

    Attributes:
        grid_origin: along-track position of cell 0's lower edge (m).
        grid_resolution: cell length (m).
        n_cells: number of cells (static: one compile serves runs of one size).
        gate_prob: chi-square gate probability per measurement group.
        irregularity_height / irregularity_slope / irregularity_distance: std (m, -, m)
            added to the predicted element height / slope / hit distance when its gate
            fires (paper Fig. 12: a step, a crest or an object moved the hit).
        irregularity_angle: std (rad) added to the predicted body pitch and suspension
            angle (and that over 0.2 s to their rates) when the IMU, gyro or rear-wheel gate
            fires (a bump under the wheels), so that these sensors are not locked out.
        slope_fallback: slope std used under a wheel whose cell the lasers never filled.
        keep_covariance: also return the full ``(T, n, n)`` covariances.
        grid_correlation: length (m) over which the errors of consecutive grid cells are
            correlated (they come from one smoothly filtered ground element): the variance
            of every grid reading is multiplied by ``grid_correlation / grid_resolution``
            (at least 1), so the run of readings is not counted as independent. A cell is
            read at most once in a row by each group (a wheel at rest re-reads nothing).
        schmidt_bias: estimate the IMU bias only while the vehicle stands still; while it
            moves, keep the bias as a Schmidt "consider" parameter (zero gain, covariances
            kept exact by the Joseph update). Moving, a bias is indistinguishable from a
            ground slope change, and updating it there lets slope-model errors at kinks
            pull it away (and the ground heights drift with it).
        reacquire_after: a laser whose valid range has been rejected this many steps in a
            row, or whose predicted beam no longer meets its element's ground line, has its
            element re-initialised from the range (like a new landmark in EKF SLAM: mean
            from the measurement and the predicted pitch, covariance through the Jacobian,
            slope reset with ``irregularity_slope``); that range is then not used again.
        disabled: measurement groups to ignore (names from ``group_labels``, or
            ``"grid"`` for all grid rows), for ablations.
    """

    grid_origin: float = eqx.field(default=-2.0, static=True)
    grid_resolution: float = eqx.field(default=0.05, static=True)
    n_cells: int = eqx.field(default=900, static=True)
    gate_prob: float = eqx.field(default=0.999, static=True)
    irregularity_height: float = eqx.field(default=0.05, static=True)
    irregularity_slope: float = eqx.field(default=0.3, static=True)
    irregularity_distance: float = eqx.field(default=0.05, static=True)
    irregularity_angle: float = eqx.field(default=0.5 * DEG, static=True)
    slope_fallback: float = eqx.field(default=0.05, static=True)
    keep_covariance: bool = eqx.field(default=False, static=True)
    disabled: tuple = eqx.field(default=(), static=True)
    grid_correlation: float = eqx.field(default=0.3, static=True)
    schmidt_bias: bool = eqx.field(default=True, static=True)
    reacquire_after: int = eqx.field(default=4, static=True)

    def __check_init__(self):
        if not (self.grid_resolution > 0 and self.n_cells >= 2):
            raise ValueError(f"FilterConfig needs grid_resolution > 0 and n_cells >= 2, got "
                             f"{self.grid_resolution}, {self.n_cells}")
        if not 0.5 < self.gate_prob < 1.0:
            raise ValueError(f"FilterConfig.gate_prob must be in (0.5, 1), got {self.gate_prob}")

    @property
    def gates(self) -> tuple[float, float]:
        """Chi-square thresholds for 1 and 2 degrees of freedom."""
        return chi2_gate(self.gate_prob, 1), chi2_gate(self.gate_prob, 2)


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


class Grid(NamedTuple):
    """The ground grid carried through the scan, one entry per along-track cell.

    Attributes (all ``(n_cells,)``):
        z: absolute ground height at ``x`` (m).
        s: slope there.
        var_h: variance of the height relative to the front wheel at write time (m^2).
        var_s: variance of the slope.
        acc: ``(C, 3)`` the dead-reckoning accumulators of the front-wheel height at write
            time: error variance, and the offset ``A`` and coefficient ``B`` of its bias
            dependence (``z_f error = A - B * bias + noise``).
        x: along-track position the values refer to (m).
        beta_h, beta_s: regression of the stored height / slope error on the bias error
            at write time (m/rad, 1/rad); ``var_h``, ``var_s`` are the residual variances.
        b_ref: bias estimate at write time (rad).
        writer: who wrote the cell: laser index, ``n_lasers`` for the start patch, -1 never.
        step: time step of the write (-1 for the start patch / never).
    """

    z: Float[Array, "C"]
    s: Float[Array, "C"]
    var_h: Float[Array, "C"]
    var_s: Float[Array, "C"]
    acc: Float[Array, "C 3"]
    x: Float[Array, "C"]
    beta_h: Float[Array, "C"]
    beta_s: Float[Array, "C"]
    b_ref: Float[Array, "C"]
    writer: Int[Array, "C"]
    step: Int[Array, "C"]


class Flags(NamedTuple):
    """Per-step flags; groups are ``laser_i`` ..., ``imu``, ``gyro``, ``rear_wheel``,
    ``grid_i`` ... (``jaxsam.vertical.group_labels``).

    Attributes:
        used: ``(T, G)`` the group updated the state.
        invalid: ``(T, G)`` the input was missing / unusable (NaN range, no ground under
            the beam, wheel or hit cell never filled): skipped.
        gated: ``(T, G)`` the group failed its gate on the first pass.
        skipped: ``(T, G)`` valid but rejected after the redo.
        irregular: ``(T, n_lasers)`` surface irregularity: a laser/grid gate fired and the
            ground covariance of that element was inflated.
    """

    used: Bool[Array, "T G"]
    invalid: Bool[Array, "T G"]
    gated: Bool[Array, "T G"]
    skipped: Bool[Array, "T G"]
    irregular: Bool[Array, "T n"]


class FilterOutput(NamedTuple):
    """What :func:`vertical_filter` returns.

    Attributes:
        mean: ``(T, n)`` filtered states (``jaxsam.vertical.state_names``).
        var: ``(T, n)`` their variances.
        cov: ``(T, n, n)`` full covariances if ``config.keep_covariance`` else ``None``.
        x_front: ``(T,)`` along-track front-wheel position (odometry, m).
        z_front: ``(T,)`` dead-reckoned absolute front-wheel height (m).
        ground_z: ``(T, n_lasers)`` absolute ground height at each hit (m).
        nll: ``()`` innovation negative log-likelihood of the run (all used rows).
        nll_steps: ``(T,)`` its per-step terms.
        nll_sensors: ``()`` the same restricted to the sensor rows (laser range and eq. 22
            pseudo, IMU, gyro): the marginal of each step's innovation density over those
            rows. The rear-wheel and grid rows re-read the filter's own map, built from
            earlier ranges, so they are not new data; this is the likelihood to tune by.
        nis: ``(T, G)`` NIS per group on the final pass (0 where unused).
        nees: ``(T,)`` NEES against ``truth`` if given, else ``None``.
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


# --------------------------------------------------------------------------- grid helpers
# Inside the scan the grid is one packed (n_cells, len(_F)) array: one gather per read and
# one scatter per write (much cheaper under vmap than a dozen separate arrays).

_F = ("z", "s", "var_h", "var_s", "acc0", "acc1", "acc2", "x", "beta_h", "beta_s", "b_ref",
      "writer", "step")
_FI = {name: j for j, name in enumerate(_F)}


def _pack(grid: Grid) -> Array:
    cols = [grid.z, grid.s, grid.var_h, grid.var_s, grid.acc[:, 0], grid.acc[:, 1],
            grid.acc[:, 2], grid.x, grid.beta_h, grid.beta_s, grid.b_ref,
            grid.writer.astype(float), grid.step.astype(float)]
    return jnp.stack(cols, axis=1)


def _unpack(a: Array) -> Grid:
    c = {name: a[..., j] for j, name in enumerate(_F)}
    acc = jnp.stack([c["acc0"], c["acc1"], c["acc2"]], axis=-1)
    return Grid(z=c["z"], s=c["s"], var_h=c["var_h"], var_s=c["var_s"], acc=acc, x=c["x"],
                beta_h=c["beta_h"], beta_s=c["beta_s"], b_ref=c["b_ref"],
                writer=jnp.round(c["writer"]).astype(jnp.int32),
                step=jnp.round(c["step"]).astype(jnp.int32))


def _cell(cfg: FilterConfig, x):
    c = jnp.floor((x - cfg.grid_origin) / cfg.grid_resolution).astype(jnp.int32)
    inside = (c >= 0) & (c < cfg.n_cells)
    return jnp.clip(c, 0, cfg.n_cells - 1), inside


def _read(cfg: FilterConfig, packed: Array, x):
    """Grid values at along-track ``x``: height extrapolated with the stored slope."""
    c, inside = _cell(cfg, x)
    row = packed[c]
    v = {name: row[j] for j, name in enumerate(_F)}
    v["written"] = inside & (v["writer"] >= 0)
    v["z"] = v["z"] + v["s"] * (x - v["x"])
    v["cell"] = c
    return v


def _write(cfg: FilterConfig, packed: Array, x, ok, **values):
    """Write ``values`` (names of ``_F``; missing ones are 0) at along-track ``x`` if ``ok``."""
    c, inside = _cell(cfg, x)
    ok = ok & inside
    values = dict(values, x=x)
    row = jnp.stack([jnp.asarray(values.get(name, 0.0), dtype=float) for name in _F])
    return packed.at[c].set(jnp.where(ok, row, packed[c]))


def initial_grid(cfg: FilterConfig, vehicle: Vehicle, prior: Prior) -> Grid:
    """Empty grid with the known level start patch (rear wheel to front wheel) written."""
    C = cfg.n_cells
    xc = cfg.grid_origin + cfg.grid_resolution * (jnp.arange(C) + 0.5)
    patch = (xc >= prior.x_front - vehicle.wheel_dist - 0.1) & (xc <= prior.x_front + 0.1)
    return Grid(
        z=jnp.where(patch, prior.z_front, 0.0),
        s=jnp.zeros(C),
        var_h=jnp.where(patch, prior.patch_sigma ** 2, 1.0),
        var_s=jnp.where(patch, (0.1 * DEG) ** 2, 1.0),
        acc=jnp.zeros((C, 3)),
        x=xc,
        beta_h=jnp.zeros(C),
        beta_s=jnp.zeros(C),
        b_ref=jnp.zeros(C),
        writer=jnp.where(patch, vehicle.n_lasers, -1).astype(jnp.int32),
        step=jnp.full(C, -1, dtype=jnp.int32),
    )


# --------------------------------------------------------------------------- the filter


def _nis_groups(nu, S, pairs, singles):
    """NIS per group, closed form: 2x2 blocks at row pairs, then 1x1 rows."""
    out = []
    if pairs:
        i0 = np.asarray([p[0] for p in pairs])
        i1 = np.asarray([p[1] for p in pairs])
        a, bb, c = S[i0, i0], S[i0, i1], S[i1, i1]
        p, q = nu[i0], nu[i1]
        out.append((c * p * p - 2 * bb * p * q + a * q * q) / (a * c - bb * bb))
    if singles:
        i = np.asarray(singles)
        out.append(nu[i] ** 2 / S[i, i])
    return jnp.concatenate(out)


def _step_fn(params: NoiseParams, vehicle: Vehicle, cfg: FilterConfig):
    nl = vehicle.n_lasers
    n = M.state_size(nl)
    nw = M.process_noise_size(nl)
    groups = M.measurement_groups(nl)
    G = int(groups.max()) + 1
    groups_rows = [np.flatnonzero(groups == g) for g in range(G)]
    pairs = [tuple(r) for r in groups_rows if len(r) == 2]
    singles = [int(r[0]) for r in groups_rows if len(r) == 1]
    # _nis_groups returns pairs first, then singles: that is the group order here
    assert [g for g in range(G) if len(groups_rows[g]) == 2] == list(range(len(pairs)))
    group_dof = np.array([len(r) for r in groups_rows])
    g1, g2 = cfg.gates
    gate = jnp.asarray(np.where(group_dof == 1, g1, g2))
    row_group = np.asarray(groups)
    sensor_row = jnp.asarray(row_group < nl + 2)  # laser i, IMU, gyro (measurement_groups)
    first_row = np.asarray([r[0] for r in groups_rows])
    b = vehicle.wheel_dist
    sig_fb2 = cfg.slope_fallback ** 2
    grid_group = [nl + 3 + i for i in range(nl)]
    wheel_group = nl + 2
    glabels = M.group_labels(nl)
    for name in cfg.disabled:
        if name not in glabels and name != "grid":
            raise ValueError(f"FilterConfig.disabled: unknown group {name!r}; known: {glabels}")
    off = [lab in cfg.disabled or (lab.startswith("grid_") and "grid" in cfg.disabled)
           for lab in glabels]
    enabled = jnp.asarray(~np.asarray(off)[groups])
    kappa = max(1.0, cfg.grid_correlation / cfg.grid_resolution)
    # inflation of an irregular element (its d, h, s)
    infl_i = np.zeros((nl, n))
    for i in range(nl):
        infl_i[i, M.i_d(i)] = cfg.irregularity_distance ** 2
        infl_i[i, M.i_h(i)] = cfg.irregularity_height ** 2
        infl_i[i, M.i_s(i)] = cfg.irregularity_slope ** 2
    infl_i = jnp.asarray(infl_i)
    # a robot-sensor gate (IMU, gyro, rear wheel) inflates the robot angles and rates
    infl_robot = np.zeros(n)
    infl_robot[[M.I_THETA_R, M.I_THETA_S]] = cfg.irregularity_angle ** 2
    infl_robot[[M.I_OMEGA_R, M.I_OMEGA_S]] = (cfg.irregularity_angle / 0.2) ** 2
    infl_robot = jnp.asarray(infl_robot)
    robot_groups = [nl, nl + 1, nl + 2]
    eye = jnp.eye(n)

    def f_joint(xw, u):
        return M.predict_state(vehicle, xw[:n], u, xw[n:])

    def step(carry, data):
        x, P, zf, acc, xf, grid, last, misses = carry
        k, dx, rng, imu, gyro, dt, truth = data
        xf2 = xf + dx

        # ---- fetch: slopes under the wheels (inputs of the prediction)
        alpha = x[M.I_THETA_R] - x[M.I_THETA_S]
        cos_a = jnp.cos(alpha)
        xr = xf - b * cos_a
        front = _read(cfg, grid, xf + 0.5 * dx)
        rear = _read(cfg, grid, xr + 0.5 * dx)
        s_f = jnp.where(front["written"], front["s"], 0.0)
        vs_f = jnp.where(front["written"], front["var_s"], sig_fb2)
        bs_f = jnp.where(front["written"], front["beta_s"], 0.0)
        s_r = jnp.where(rear["written"], rear["s"], 0.0)
        vs_r = jnp.where(rear["written"], rear["var_s"], sig_fb2)
        bs_r = jnp.where(rear["written"], rear["beta_s"], 0.0)
        # grid slope = true slope + beta_s (b_ref - bias) + residual: consider the bias
        sc_f = s_f - bs_f * front["b_ref"]
        sc_r = s_r - bs_r * rear["b_ref"]
        # front-wheel height change: the secant of the grid heights under the front wheel
        # (telescopes to "the wheel stands on the mapped ground"); each cell's error is
        # beta_h (b_ref - bias) + residual, so the change carries a known bias dependence.
        f1 = _read(cfg, grid, xf)
        f2 = _read(cfg, grid, xf2)
        both = f1["written"] & f2["written"]
        dz_grid = f2["z"] - f1["z"]
        a_inc = f2["beta_h"] * f2["b_ref"] - f1["beta_h"] * f1["b_ref"]
        b_inc = f2["beta_h"] - f1["beta_h"]
        crossed = (f1["cell"] != f2["cell"]).astype(float)
        dz_meas = jnp.where(both, dz_grid, dx * s_f)
        a_inc = jnp.where(both, a_inc, dx * bs_f * front["b_ref"])
        b_inc = jnp.where(both, b_inc, dx * bs_f)
        dz_var = dx * dx * vs_f + jnp.where(both, crossed * params.height ** 2
                                            * cfg.grid_resolution, 0.0)
        scale = dx / (b * cos_a * dt)
        u = StepInput(dt=dt, dx=dx, dz_front=dz_meas - a_inc, alpha_rate=scale * (sc_r - sc_f),
                      dz_bias=b_inc, alpha_rate_bias=scale * (bs_r - bs_f))
        alpha_var = scale * scale * (vs_r + vs_f)

        # ---- predict (one forward-mode pass for d f / d [x, w])
        xw = jnp.concatenate([x, jnp.zeros(nw)])
        x_pred, beam_ok = f_joint(xw, u)
        J = jax.jacfwd(lambda v: f_joint(v, u)[0])(xw)
        F, Gw = J[:, :n], J[:, n:]
        moved = jnp.stack([x_pred[M.i_d(i)] + dx - x[M.i_d(i)] for i in range(nl)])
        wstd = M.process_noise_std(params, u, moved, dz_var, alpha_var)
        Gs = Gw * wstd[None, :]
        P_pred = F @ P @ F.T + Gs @ Gs.T
        zf2 = zf + dz_meas
        acc2 = acc + jnp.stack([dz_var, a_inc, b_inc])

        # ---- re-acquire lost elements from their range (flagged as irregular)
        rng_ok = jnp.isfinite(rng) & (rng > 0)
        reinit = rng_ok & (~beam_ok | (misses >= cfg.reacquire_after))
        for i in range(nl):
            ri = jnp.where(rng_ok[i], rng[i], 1.0)

            def hit_of(xx, rr, i=i):
                p = M.laser_origin(vehicle, xx[M.I_THETA_R], xx[M.I_THETA_S], i)
                beta = xx[M.I_THETA_R] + jnp.asarray(vehicle.laser_tilt)[i]
                return jnp.stack([p[0] + rr * jnp.cos(beta), p[2] - rr * jnp.sin(beta)])

            g0 = hit_of(x_pred, ri)
            Jx = jax.jacfwd(hit_of)(x_pred, ri)
            Jr = jax.jacfwd(hit_of, argnums=1)(x_pred, ri)
            Tm = eye.at[M.i_d(i)].set(Jx[0]).at[M.i_h(i)].set(Jx[1]).at[M.i_s(i)].set(0.0)
            xr_ = x_pred.at[M.i_d(i)].set(g0[0]).at[M.i_h(i)].set(g0[1]).at[M.i_s(i)].set(0.0)
            Pr_ = Tm @ P_pred @ Tm.T
            Pr_ = Pr_.at[M.i_d(i), M.i_d(i)].add(Jr[0] ** 2 * params.range ** 2)
            Pr_ = Pr_.at[M.i_h(i), M.i_h(i)].add(Jr[1] ** 2 * params.range ** 2)
            Pr_ = Pr_.at[M.i_d(i), M.i_h(i)].add(Jr[0] * Jr[1] * params.range ** 2)
            Pr_ = Pr_.at[M.i_h(i), M.i_d(i)].add(Jr[0] * Jr[1] * params.range ** 2)
            Pr_ = Pr_.at[M.i_d(i), M.i_d(i)].add(params.pseudo ** 2)  # the beam footprint
            Pr_ = Pr_.at[M.i_s(i), M.i_s(i)].set(cfg.irregularity_slope ** 2)
            x_pred = jnp.where(reinit[i], xr_, x_pred)
            P_pred = jnp.where(reinit[i], Pr_, P_pred)
        beam_ok = beam_ok & ~reinit

        # ---- measurements: values, validity, noise
        xr2 = xf2 - b * jnp.cos(x_pred[M.I_THETA_R] - x_pred[M.I_THETA_S])
        rear2 = _read(cfg, grid, xr2)
        y, valid, R, hb = [], [], [], []
        for i in range(nl):
            r = rng[i]
            ok = jnp.isfinite(r) & (r > 0) & beam_ok[i]
            y += [jnp.where(ok, r, 0.0), 0.0 * r]
            valid += [ok, ok]
            R += [params.range ** 2, params.pseudo ** 2]
            hb += [0.0, 0.0]
        imu_ok, gyro_ok = jnp.isfinite(imu), jnp.isfinite(gyro)
        y += [jnp.where(imu_ok, imu, 0.0), jnp.where(gyro_ok, gyro, 0.0)]
        valid += [imu_ok, gyro_ok]
        R += [jnp.where(dx != 0.0, params.imu, params.imu_rest) ** 2, params.gyro ** 2]
        hb += [0.0, 0.0]
        # grid value - z_f = relative truth + (A1 - A2) - (B1 - B2) bias + beta (b_ref - bias)
        y.append(rear2["z"] - zf2 - (rear2["acc1"] - acc2[1]) - rear2["beta_h"] * rear2["b_ref"])
        hb.append(acc2[2] - rear2["acc2"] - rear2["beta_h"])
        valid.append(rear2["written"] & (rear2["cell"] != last[0]))
        R.append(kappa * (rear2["var_h"] + jnp.maximum(acc2[0] - rear2["acc0"], 0.0)
                          + params.grid ** 2) + params.wheel ** 2)
        cells = [rear2["cell"]]
        for i in range(nl):
            hit = _read(cfg, grid, xf2 + x_pred[M.i_d(i)])
            y.append(hit["z"] - zf2 - (hit["acc1"] - acc2[1]) - hit["beta_h"] * hit["b_ref"])
            hb.append(acc2[2] - hit["acc2"] - hit["beta_h"])
            valid.append(hit["written"] & (hit["writer"] != i) & (hit["cell"] != last[1 + i]))
            R.append(kappa * (hit["var_h"] + jnp.maximum(acc2[0] - hit["acc0"], 0.0)
                              + params.grid ** 2))
            cells.append(hit["cell"])
        y = jnp.stack(y)
        valid = jnp.stack(valid) & enabled
        R = jnp.stack(R)
        hb = jnp.stack([jnp.asarray(v, dtype=float) for v in hb])
        h_pred = M.measure(vehicle, x_pred) + hb * x_pred[M.I_BIAS]
        H = jax.jacfwd(lambda xx: M.measure(vehicle, xx))(x_pred)
        H = H.at[:, M.I_BIAS].add(hb)

        # ---- pass 1: gates (rows of invalid inputs are cut out of S)
        nu_all = y - h_pred
        Hv = jnp.where(valid[:, None], H, 0.0)
        nu1 = jnp.where(valid, nu_all, 0.0)
        Rv = jnp.where(valid, R, 1.0)
        HP = Hv @ P_pred
        S1 = HP @ Hv.T + jnp.diag(Rv)
        nis1 = _nis_groups(nu1, S1, pairs, singles)
        gvalid = valid[first_row]
        gated = gvalid & (nis1 > gate)
        irregular = jnp.stack([gated[i] | gated[grid_group[i]] for i in range(nl)])

        # ---- pass 2: inflate the irregular elements, redo, skip what still fails
        bump = gated[robot_groups[0]] | gated[robot_groups[1]] | gated[robot_groups[2]]
        infl = jnp.sum(jnp.where(irregular[:, None], infl_i, 0.0), axis=0)
        infl = infl + jnp.where(bump, infl_robot, 0.0)
        P_pred2 = P_pred + jnp.diag(infl)
        HI = Hv * infl[None, :]
        S2 = S1 + HI @ Hv.T
        nis2 = _nis_groups(nu1, S2, pairs, singles)
        used = gvalid & (nis2 <= gate)
        mask = used[row_group]
        mm = mask[:, None] & mask[None, :]
        S = jnp.where(mm, S2, 0.0) + jnp.diag(jnp.where(mask, 0.0, 1.0))
        nu = jnp.where(mask, nu_all, 0.0)
        Hm = jnp.where(mask[:, None], H, 0.0)

        # ---- update (Joseph form)
        HPm = jnp.where(mask[:, None], HP + HI, 0.0)   # = Hm @ P_pred2
        cho = jax.scipy.linalg.cho_factor(S, lower=True)
        K = jax.scipy.linalg.cho_solve(cho, HPm).T
        if cfg.schmidt_bias:
            # while moving the bias is a "consider" parameter (Schmidt-Kalman): no gain
            K = K.at[M.I_BIAS].multiply(jnp.where(dx != 0.0, 0.0, 1.0))
        x_new = x_pred + K @ nu
        IKH = eye - K @ Hm
        Rm = jnp.where(mask, R, 0.0)
        Ks = K * jnp.sqrt(Rm)[None, :]
        P_new = IKH @ P_pred2 @ IKH.T + Ks @ Ks.T
        P_new = 0.5 * (P_new + P_new.T) + 1e-12 * eye  # keeps P numerically positive definite
        logdet = 2.0 * jnp.sum(jnp.log(jnp.diag(cho[0])))
        maha = nu @ jax.scipy.linalg.cho_solve(cho, nu)
        nll_k = 0.5 * (maha + logdet + jnp.sum(mask) * jnp.log(2.0 * jnp.pi))
        # the sensor rows' marginal (see FilterOutput.nll_sensors)
        mask_s = mask & sensor_row
        ms = mask_s[:, None] & mask_s[None, :]
        cho_s = jax.scipy.linalg.cho_factor(jnp.where(ms, S2, 0.0)
                                            + jnp.diag(jnp.where(mask_s, 0.0, 1.0)), lower=True)
        nu_s = jnp.where(mask_s, nu_all, 0.0)
        nll_s = 0.5 * (nu_s @ jax.scipy.linalg.cho_solve(cho_s, nu_s)
                       + 2.0 * jnp.sum(jnp.log(jnp.diag(cho_s[0])))
                       + jnp.sum(mask_s) * jnp.log(2.0 * jnp.pi))

        # ---- store the filtered ground states (near laser last, so it wins a shared cell)
        pbb = P_new[M.I_BIAS, M.I_BIAS]
        for i in reversed(range(nl)):
            bh = P_new[M.i_h(i), M.I_BIAS] / pbb
            bs = P_new[M.i_s(i), M.I_BIAS] / pbb
            grid = _write(cfg, grid, xf2 + x_new[M.i_d(i)], used[i],
                          z=zf2 + x_new[M.i_h(i)], s=x_new[M.i_s(i)],
                          var_h=jnp.maximum(P_new[M.i_h(i), M.i_h(i)] - bh * bh * pbb, 1e-12),
                          var_s=jnp.maximum(P_new[M.i_s(i), M.i_s(i)] - bs * bs * pbb, 1e-12),
                          acc0=acc2[0], acc1=acc2[1], acc2=acc2[2], beta_h=bh, beta_s=bs,
                          b_ref=x_new[M.I_BIAS], writer=float(i), step=k.astype(float))
        ground_z = jnp.stack([zf2 + x_new[M.i_h(i)] for i in range(nl)])
        misses = jnp.where(rng_ok & ~used[:nl] & ~reinit, misses + 1, 0)
        grid_used = jnp.stack([used[wheel_group]] + [used[g] for g in grid_group])
        last = jnp.where(grid_used, jnp.stack(cells), last)

        gnis = jnp.where(used, nis2, 0.0)
        if truth is None:
            nees = None
        else:
            e = x_new - truth
            # eigen-decomposition, so a round-off negative eigenvalue cannot flip the sign
            wv, U = jnp.linalg.eigh(P_new)
            wv = jnp.maximum(wv, 1e-14 * jnp.max(wv))
            nees = jnp.sum((U.T @ e) ** 2 / wv)
        out = dict(mean=x_new, var=jnp.diag(P_new), x_front=xf2, z_front=zf2, ground_z=ground_z,
                   nll=nll_k, nll_s=nll_s, nis=gnis, nees=nees,
                   used=used, invalid=~gvalid, gated=gated, skipped=gvalid & ~used,
                   irregular=irregular | reinit)
        if cfg.keep_covariance:
            out["cov"] = P_new
        return (x_new, P_new, zf2, acc2, xf2, grid, last, misses), out

    return step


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
    params = NoiseParams(*[jnp.asarray(v, dtype=float) for v in params]).check()

    step = _step_fn(params, vehicle, config)
    grid0 = _pack(initial_grid(config, vehicle, prior))
    last0 = jnp.full(1 + nl, -1, dtype=jnp.int32)
    carry0 = (prior.mean, prior.cov, prior.z_front, jnp.zeros(3), prior.x_front, grid0, last0,
              jnp.zeros(nl, dtype=jnp.int32))
    ks = jnp.arange(T, dtype=jnp.int32)
    dts = jnp.broadcast_to(inputs.dt, (T,))
    data = (ks, inputs.dx, inputs.ranges, inputs.imu_pitch, inputs.gyro_rate, dts, truth)
    (_, _, _, _, _, grid, _, _), out = jax.lax.scan(step, carry0, data)
    grid = _unpack(grid)
    flags = Flags(out["used"], out["invalid"], out["gated"], out["skipped"], out["irregular"])
    return FilterOutput(mean=out["mean"], var=out["var"], cov=out.get("cov"),
                        x_front=out["x_front"], z_front=out["z_front"], ground_z=out["ground_z"],
                        nll=jnp.sum(out["nll"]), nll_steps=out["nll"],
                        nll_sensors=jnp.sum(out["nll_s"]), nis=out["nis"],
                        nees=out["nees"], flags=flags, grid=grid)


def innovation_nll(params: NoiseParams, inputs: FilterInputs, vehicle: Vehicle,
                   prior: Prior | None = None, config: FilterConfig | None = None) -> Array:
    """The filter's innovation negative log-likelihood (a scalar), for tuning by gradient."""
    return vertical_filter(params, inputs, vehicle, prior, config).nll
