"""Fits of the noise sigmas on simulated batches, their checks and their statistical errors.

The library side of ``jaxsam tune`` (:mod:`jaxsam.experiments.tune` parses the arguments,
draws ``params.png`` and writes ``metrics.json``):

- :func:`csam_setup`, :func:`fit_csam`: loss (b), the C-SAM Laplace NLL, on a batch of
  simulated two-vehicle runs without the bad slip (the model is then correctly specified),
  every sigma 3x off at the start (x3 / x1/3 alternately); :func:`check_csam_gradients`:
  the implicit gradient against central differences (losses a and b) and against the
  unrolled Gauss-Newton solve, and one value-and-gradient timed against one plain solve;
- :func:`ekf_setup`, :func:`fit_ekf`: loss (c), the vertical EKF's innovation NLL, on
  simulated corridor drives;
- helpers: :func:`fd_check` (central differences), :func:`time_call` (wall and CPU time
  after compile), :func:`standard_errors` (inverse observed information).

Sigmas are fitted as ``log sigma``; every ``log`` argument is a ``print``-like callable.
"""

from __future__ import annotations

import os
import time
from typing import Any, Callable, NamedTuple

import numpy as np

__all__ = ["SAM_FACTORS", "SIGMA_NAMES", "CsamSetup", "csam_setup", "check_csam_gradients", "fit_csam",
           "ekf_setup", "fit_ekf", "fd_check", "time_call", "standard_errors"]

#: Start of the C-SAM fit: every sigma times these factors (x3 / x1/3 alternately).
SAM_FACTORS = (3.0, 1.0 / 3.0, 3.0, 1.0 / 3.0, 3.0)
#: The C-SAM noise parameters, in :class:`jaxsam.horizontal.csam.NoiseParams` order.
SIGMA_NAMES = ("sigma_v", "sigma_vlat", "sigma_omega", "sigma_r", "sigma_beta")


def _flat(p) -> np.ndarray:
    import jax
    return np.array([float(x) for x in jax.tree.leaves(p)])


def _shifted(leaves, tree, i, h):
    import jax
    return jax.tree.unflatten(tree, [x + (h if j == i else 0.0) for j, x in enumerate(leaves)])


def fd_check(f: Callable, g, p, h: float):
    """``(max_rel_error, grad, fd)``: the largest ``|g - fd| / |fd|`` over the leaves of ``p``,
    ``fd`` the central difference of the scalar ``f`` at ``p`` with step ``h``."""
    import jax
    leaves, tree = jax.tree.flatten(p)
    gl = _flat(g)
    fd = np.array([(float(f(_shifted(leaves, tree, i, h))) - float(f(_shifted(leaves, tree, i, -h)))) / (2 * h)
                   for i in range(len(leaves))])
    rel = np.abs(gl - fd) / np.maximum(np.abs(fd), 1e-300)
    return float(np.max(rel)), gl, fd


def time_call(fn: Callable, reps: int) -> tuple[float, float]:
    """``(wall, cpu)`` seconds of one call of ``fn()`` after compile: the minimum over ``reps``
    calls of wall time and of process CPU time (all threads; less sensitive to load)."""
    import jax
    jax.block_until_ready(fn())
    ts, cs = [], []
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return float(np.min(ts)), float(np.min(cs))


def standard_errors(grad_fn: Callable, p, h: float, total_residuals: int) -> np.ndarray:
    """Expected standard errors of ``log sigma`` (~ relative errors of sigma) at ``p``: the
    inverse observed information of the total NLL ``total_residuals * mean loss``, its
    Hessian by central differences (step ``h``) of ``grad_fn`` (the mean loss's gradient)."""
    import jax
    leaves, tree = jax.tree.flatten(p)
    H = np.stack([(_flat(grad_fn(_shifted(leaves, tree, i, h))) - _flat(grad_fn(_shifted(leaves, tree, i, -h))))
                  / (2 * h) for i in range(len(leaves))], 1)
    H = 0.5 * (H + H.T) * total_residuals
    return np.sqrt(np.diag(np.linalg.inv(H)))


class CsamSetup(NamedTuple):
    """Loss (b)'s fit problem (:func:`csam_setup`): the scenario and its layout, the batch of
    runs ``data`` (leading axis: run) and its first run ``run0``, the true and the initial
    :class:`~jaxsam.horizontal.csam.NoiseParams`, ``p0 = log(init)``, losses (a) and (b) and
    the joint problem of ``run0`` at ``init``."""
    sc: Any
    layout: Any
    data: Any
    run0: Any
    true: Any
    init: Any
    p0: Any
    loss_a: Callable
    loss_b: Callable
    cp0: Any


def csam_setup(num_runs: int, num_steps: int = 100, num_landmarks: int = 24, seed: int = 0) -> CsamSetup:
    """``num_runs`` simulated two-vehicle runs of ``num_steps`` poses each (no bad slip), the
    true sigmas and the 3x-off start (:data:`SAM_FACTORS`)."""
    import jax

    from ..horizontal.csam import NoiseParams, joint_problem
    from ..simulation.two_vehicles import Scenario, make_layout, simulate
    from .losses import csam_laplace_loss, csam_supervised_loss, log_noise

    import equinox as eqx
    import jax.numpy as jnp

    sc = Scenario(num_steps=num_steps, num_landmarks=num_landmarks, slip_vehicle=-1, seed=seed)
    layout = make_layout(sc)
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), num_runs)
    data = jax.jit(jax.vmap(lambda k: simulate(k, sc, layout)))(keys)
    true = NoiseParams.from_scenario(sc)
    init = NoiseParams(*(s * f for s, f in zip(true, SAM_FACTORS)))
    run0 = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[0]), data)   # sliced on the host: no compile
    # one compiled call (eager, the problem's build compiles dozens of small programs: ~5 s)
    cp0 = eqx.filter_jit(lambda run, noise: joint_problem(sc, layout, run, noise))(run0, init)
    return CsamSetup(sc, layout, data, run0, true, init, log_noise(init), csam_supervised_loss(sc, layout),
                     csam_laplace_loss(sc, layout), cp0)


def check_csam_gradients(s: CsamSetup, *, fd_step: float = 1e-5, unrolled_iters: int = 30,
                         timing_reps: int = 5, log: Callable = print) -> dict:
    """On ``s.run0``: the gradients of losses (a) and (b) against central differences at the
    start; at the true sigmas the implicit gradient of the trajectory error against
    differentiation through ``unrolled_iters`` Gauss-Newton iterations (GN converges there;
    3x off it needs hundreds of steps); and, at both points, one value-and-gradient of loss
    (b) timed against one plain default solve (``grad_time_over_solve_time``: the larger
    ratio). Every timed function builds the problem from ``log sigma`` inside jit, as the
    loss does."""
    import jax

    from ..horizontal import DenseCholesky
    from ..horizontal.adjoint import newton_solver
    from ..horizontal.csam import joint_problem
    from ..horizontal.solver import LevenbergMarquardt, damped_loop, solve
    from .implicit import implicit_solve, unrolled_gauss_newton
    from .losses import default_solver, log_noise, noise_from_log, trajectory_error

    run0 = s.run0
    checks = {}
    for name, loss in (("laplace", s.loss_b), ("supervised", s.loss_a)):
        f = jax.jit(lambda p, loss=loss: loss(p, run0))
        g = jax.jit(jax.grad(lambda p, loss=loss: loss(p, run0)))(s.p0)
        err, gl, fd = fd_check(f, g, s.p0, fd_step)
        checks[name] = {"grad": gl.tolist(), "fd": fd.tolist(), "max_rel_error": err}
        log(f"tune: grad check loss {name}: max rel error vs central FD {err:.2e}")

    def prob(p):
        return joint_problem(s.sc, s.layout, run0, noise_from_log(p))

    def traj_implicit(p):
        cp = prob(p)
        return trajectory_error(cp, implicit_solve(cp.problem, cp.init).values, run0.truth_world)

    def traj_unrolled(p):
        cp = prob(p)
        return trajectory_error(cp, unrolled_gauss_newton(cp.problem, cp.init, unrolled_iters), run0.truth_world)

    pt = log_noise(s.true)
    gi, gu = _flat(jax.jit(jax.grad(traj_implicit))(pt)), _flat(jax.jit(jax.grad(traj_unrolled))(pt))
    unrolled_err = float(np.max(np.abs(gi - gu) / np.maximum(np.abs(gu), 1e-300)))
    log(f"tune: implicit vs unrolled ({unrolled_iters} GN iterations) gradient: max rel error {unrolled_err:.2e}")

    plain = jax.jit(lambda p: solve(prob(p).problem, prob(p).init, LevenbergMarquardt(linear_solver=DenseCholesky()),
                                    adjoint=None))
    first = jax.jit(lambda p: solve(prob(p).problem, prob(p).init, default_solver(), adjoint=None))
    newton = jax.jit(lambda p, v: damped_loop(prob(p).problem, v, newton_solver(100, 1e-7))[0].iterations)
    f_loss = jax.jit(lambda p: s.loss_b(p, run0))
    vg_loss = jax.jit(jax.value_and_grad(lambda p: s.loss_b(p, run0)))
    timing = {}
    for where, p in (("initial", s.p0), ("true", pt)):
        s_plain, s_first = plain(p), first(p)
        t = {"plain_solve_iterations": int(s_plain.iterations), "plain_solve_status": int(s_plain.status),
             "first_stage_iterations": int(s_first.iterations), "newton_steps": int(newton(p, s_first.values))}
        for key, fn in (("plain_solve", lambda: plain(p).values), ("first_stage", lambda: first(p).values),
                        ("newton_stage", lambda: newton(p, s_first.values)),
                        ("loss_forward", lambda: f_loss(p)), ("value_and_grad", lambda: vg_loss(p))):
            t[key + "_s"], t[key + "_cpu_s"] = time_call(fn, timing_reps)
        t["grad_over_plain_solve"] = t["value_and_grad_s"] / t["plain_solve_s"]
        t["grad_over_plain_solve_cpu"] = t["value_and_grad_cpu_s"] / t["plain_solve_cpu_s"]
        t["grad_over_loss_forward"] = t["value_and_grad_s"] / t["loss_forward_s"]
        timing[where] = t
        log(f"tune: timing at the {where} sigmas (load {os.getloadavg()[0]:.1f}): plain default solve "
            f"{t['plain_solve_s'] * 1e3:.0f} ms ({t['plain_solve_iterations']} LM iterations), first stage "
            f"{t['first_stage_s'] * 1e3:.0f} ms + Newton {t['newton_stage_s'] * 1e3:.0f} ms ({t['newton_steps']} "
            f"steps), loss (b) forward {t['loss_forward_s'] * 1e3:.0f} ms, value+gradient "
            f"{t['value_and_grad_s'] * 1e3:.0f} ms: gradient / plain solve {t['grad_over_plain_solve']:.2f} wall, "
            f"{t['grad_over_plain_solve_cpu']:.2f} CPU")
    return {"grad_checks": checks, "grad_vs_unrolled_max_rel_error": unrolled_err, "timing": timing,
            "grad_time_over_solve_time": max(t["grad_over_plain_solve"] for t in timing.values())}


def fit_csam(s: CsamSetup, *, max_steps: int = 60, full: bool = True, log: Callable = print):
    """Fit loss (b) on ``s.data`` from ``s.p0`` (BFGS, :func:`jaxsam.tuning.tune`).

    Returns ``(report, history)``: ``report`` holds the true, initial and fitted sigmas (dicts
    by :data:`SIGMA_NAMES`), relative errors, the loss history and, with ``full``, the
    expected standard errors at the fit (:func:`standard_errors`) and the number of runs
    whose implicit solve does not converge at the start and at the fit (their gradient is
    approximate); without ``full`` those are NaN / empty. ``history``: sigma / true at
    each iteration, shape ``(steps + 1, 5)``.
    """
    import jax
    import jax.numpy as jnp

    from ..horizontal.csam import joint_problem
    from .implicit import implicit_solve
    from .losses import noise_from_log
    from .tune import tune

    def status(p, run):
        cp = joint_problem(s.sc, s.layout, run, noise_from_log(p))
        return implicit_solve(cp.problem, cp.init).status

    statuses = jax.jit(jax.vmap(status, in_axes=(None, 0)))  # one compile for both calls
    n_runs = int(jax.tree.leaves(s.data)[0].shape[0])
    unconverged = {"initial": int(jnp.sum(statuses(s.p0, s.data) != 0))} if full else {}
    log(f"tune: fitting loss (b) on {n_runs} runs of {s.sc.num_steps} steps, start {SAM_FACTORS} x true")
    res = tune(s.loss_b, s.p0, s.data, max_steps=max_steps, print_fn=log, names=SIGMA_NAMES)
    fitted, true = _flat(noise_from_log(res.params)), _flat(s.true)
    if full:
        unconverged["fitted"] = int(jnp.sum(statuses(res.params, s.data) != 0))
        log(f"tune: runs whose implicit solve did not converge: {unconverged['initial']} of {n_runs} "
            f"at the start, {unconverged['fitted']} at the fit")
    rel = np.abs(fitted / true - 1.0)
    hist = np.exp(np.stack([_flat(h) for h in res.history])) / true[None]
    log(f"tune: fitted / true = {np.array2string(fitted / true, precision=4)}; max relative error {rel.max():.3f}")
    m_run = int(sum(int(np.sum(np.asarray(g.weight) > 0)) * g.dim for g in s.cp0.problem.groups))
    se = np.full(len(SIGMA_NAMES), np.nan)
    if full:
        # the fit's own compiled value-and-gradient: no second compile of the batch's gradient
        se = standard_errors(lambda p: res.value_and_grad(p)[1], res.params, 1e-3, n_runs * m_run)
        log(f"tune: expected standard error of log sigma (~ relative error) at the fit: "
            f"{np.array2string(se, precision=4)}; |fitted/true - 1| / SE = {np.array2string(rel / se, precision=2)}")
    named = lambda a: dict(zip(SIGMA_NAMES, np.asarray(a).tolist()))  # noqa: E731
    return {
        "true": named(true), "initial": named(_flat(s.init)), "fitted": named(fitted),
        "relative_error": named(rel), "max_relative_error": float(rel.max()),
        "loss_history": res.losses.tolist(),
        "num_steps": res.num_steps, "converged": bool(res.converged), "seconds": res.seconds,
        "expected_standard_error": named(se), "max_error_over_standard_error": float(np.max(rel / se)),
        "unconverged_runs": unconverged,
        "num_runs": n_runs, "num_poses_per_vehicle": s.sc.num_steps, "residuals_per_run": m_run,
    }, hist


def ekf_setup(num_runs: int, duration: float, seed: int = 0):
    """Loss (c)'s fit problem: ``(inputs, loss, true, init)`` for ``num_runs`` simulated
    corridor drives of ``duration`` s, the sensor-row NLL, the true sigmas of the fields with
    a simulated truth and the 3x-off start (x3 / x1/3 alternately)."""
    import jax
    import jax.numpy as jnp

    from .. import vertical as V
    from ..simulation import terrain as tr
    from ..simulation.vertical import DriveConfig, SensorNoise, simulate_drive
    from .ekf import VERTICAL_TRUE_FIELDS, vertical_nll_loss

    vehicle, terrain, drive, noise = V.Vehicle(), tr.corridor(), DriveConfig(duration=duration), SensorNoise()
    sim = jax.jit(jax.vmap(lambda k: simulate_drive(k, terrain, vehicle, drive, noise)[1]))
    inputs = sim(jax.random.split(jax.random.PRNGKey(seed + 7), num_runs))
    prior = V.default_prior(vehicle, x_front=drive.x_start,
                            z_front=float(tr.height_at(terrain, jnp.array([drive.x_start, drive.y]))))
    cfg = V.config_for(jax.tree.map(lambda x: x[0], inputs), vehicle, prior)
    true = {k: float(getattr(noise, k)) for k in VERTICAL_TRUE_FIELDS}
    factors = dict(zip(VERTICAL_TRUE_FIELDS, (3.0, 1.0 / 3.0, 3.0, 1.0 / 3.0)))
    init = {k: true[k] * factors[k] for k in VERTICAL_TRUE_FIELDS}
    return inputs, vertical_nll_loss(vehicle, prior, cfg), true, init


def fit_ekf(num_runs: int, duration: float, seed: int = 0, *, max_steps: int = 60, check_gradients: bool = False,
            fd_step: float = 1e-5, log: Callable = print):
    """Fit loss (c) on :func:`ekf_setup`'s drives. Returns ``(report, (history, names))``:
    true, initial and fitted sigmas, relative errors, the expected standard errors at the fit,
    with ``check_gradients`` the gradient of the first drive against central differences;
    ``history`` is sigma / true per iteration, columns in ``names`` (the dict leaf order)."""
    import jax
    import jax.numpy as jnp

    from .. import vertical as V
    from .ekf import VERTICAL_TRUE_FIELDS
    from .tune import tune

    inputs, loss, true, init = ekf_setup(num_runs, duration, seed)
    names = sorted(VERTICAL_TRUE_FIELDS)  # pytree (dict) leaf order
    p0 = {k: jnp.log(jnp.asarray(v)) for k, v in init.items()}
    run0 = jax.tree.map(lambda x: x[0], inputs)
    grad_check = None
    if check_gradients:
        g = jax.jit(jax.grad(lambda p: loss(p, run0)))(p0)
        err, gl, fd = fd_check(jax.jit(lambda p: loss(p, run0)), g, p0, fd_step)
        grad_check = {"grad": gl.tolist(), "fd": fd.tolist(), "max_rel_error": err, "order": names}
        log(f"tune: grad check loss (c) vertical EKF: max rel error vs central FD {err:.2e}")
    log(f"tune: fitting loss (c) on {num_runs} drives of {duration:g} s")
    res = tune(loss, p0, inputs, max_steps=max_steps, print_fn=log, names=names)
    fitted = {k: float(jnp.exp(res.params[k])) for k in VERTICAL_TRUE_FIELDS}
    rel = {k: abs(fitted[k] / true[k] - 1.0) for k in VERTICAL_TRUE_FIELDS}
    hist = np.exp(np.stack([_flat(h) for h in res.history])) / np.array([true[k] for k in names])[None]
    log("tune: EKF fitted / true = " + ", ".join(f"{k} {fitted[k] / true[k]:.3f}" for k in names))
    se = dict(zip(names, standard_errors(lambda p: res.value_and_grad(p)[1], res.params, 1e-3,
                                         num_runs * int(inputs.dx.shape[1])).tolist()))
    log("tune: EKF expected standard error of log sigma at the fit: " + ", ".join(f"{k} {se[k]:.4f}" for k in names))
    return {
        "true": true, "initial": init, "fitted": fitted, "relative_error": rel,
        "max_relative_error": float(max(rel.values())), "loss_history": res.losses.tolist(),
        "expected_standard_error": se,
        "num_steps": res.num_steps, "converged": bool(res.converged), "seconds": res.seconds,
        "grad_check": grad_check,
        "held_at_default": [k for k in V.NoiseParams._fields if k not in VERTICAL_TRUE_FIELDS],
        "num_runs": num_runs, "duration_s": duration,
    }, (hist, names)
