"""``jaxsam tune``: fit noise sigmas by gradient, through the SAM solve and through the EKF.

1. C-SAM, loss (b) (Laplace marginal likelihood, implicit gradient through the solve): a
   batch of simulated two-vehicle runs without the bad-slip episode (the model is then
   correctly specified); every sigma starts 3x off (x3 / x1/3 alternately); BFGS.
2. With ``--check-gradients`` (minutes), before the fit: gradient checks on one run at the initial sigmas: the implicit gradient against central
   finite differences (losses a and b) and against differentiation through unrolled
   Gauss-Newton iterations; timing (after compile) of one value-and-gradient of loss (b)
   against one plain default solve (``LevenbergMarquardt()``, as ``jaxsam.horizontal.solve``)
   of the same problem, at the initial and at the true sigmas
   (``grad_time_over_solve_time`` is the larger ratio). The expected standard error of each
   fitted ``log sigma`` (inverse observed information of the batch NLL) is reported.
3. Loss (c), the vertical EKF's innovation NLL (:mod:`jaxsam.vertical`) over its sensor
   rows (laser, IMU, gyro; the grid and rear-wheel rows re-read the filter's own map and
   are not data, see :mod:`jaxsam.tuning.ekf`) on simulated drives over the corridor: the
   filter's sigmas that have a simulated truth (``range``, ``imu``, ``gyro``, ``body``)
   start 3x off; the rest stay at their defaults.

``--quick`` fits at small settings (4 runs of 20 poses, 10 optimiser steps, no EKF, no
standard errors); options given explicitly are kept. Measured (2026-12-17, 2 shared cores
at load ~26): 646 s wall, 154 s CPU, nearly all of it the XLA compile of the loss
gradient; the fit is a smoke test, not converged.

Writes ``params.png`` (sigma / true over iterations) and ``metrics.json``.
"""

from __future__ import annotations

import os
import time

import numpy as np

from ._common import save_figure, write_metrics

SAM_FACTORS = (3.0, 1.0 / 3.0, 3.0, 1.0 / 3.0, 3.0)
SIGMA_NAMES = ("sigma_v", "sigma_vlat", "sigma_omega", "sigma_r", "sigma_beta")


def add_arguments(parser):
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--runs", type=int, default=32,
                        help="simulated C-SAM runs in the batch (32: expected standard error of the "
                             "worst-determined sigma, sigma_vlat, ~4.5%%)")
    parser.add_argument("--num-steps", type=int, default=100, help="poses per vehicle")
    parser.add_argument("--num-landmarks", type=int, default=24)
    parser.add_argument("--max-steps", type=int, default=60, help="optimiser steps at most")
    parser.add_argument("--ekf-runs", type=int, default=8, help="vertical EKF drives in the batch")
    parser.add_argument("--ekf-duration", type=float, default=30.0, help="s per EKF drive")
    parser.add_argument("--skip-ekf", action="store_true", help="skip loss (c)")
    parser.add_argument("--unrolled-iters", type=int, default=30,
                        help="Gauss-Newton iterations of the unrolled reference")
    parser.add_argument("--fd-step", type=float, default=1e-5, help="central-difference step in log sigma")
    parser.add_argument("--timing-reps", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true",
                        help="small settings (options left at their defaults become "
                             + ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in QUICK.items() if v is not True)
                             + ", --skip-ekf; no standard errors): a small fit, its time mostly the gradient's compile")
    parser.add_argument("--check-gradients", action="store_true",
                        help="before the fit: gradients vs central differences and vs the unrolled "
                             "solve, and gradient / solve timings (minutes)")


#: What ``--quick`` sets, for the options the user left at their defaults.
QUICK = {"runs": 4, "num_steps": 20, "num_landmarks": 8, "max_steps": 10, "skip_ekf": True,
         "unrolled_iters": 5, "timing_reps": 1}


def apply_quick(args, defaults: dict) -> None:
    """``--quick``: every option of :data:`QUICK` still at its default (``defaults``: the
    parser's) takes the quick value; options given on the command line are kept."""
    if getattr(args, "quick", False):
        for k, v in QUICK.items():
            if getattr(args, k) == defaults[k]:
                setattr(args, k, v)


def _flat(p):
    import jax
    return np.array([float(x) for x in jax.tree.leaves(p)])


def _fd_check(f, g, p, h):
    """Max over components of |g - fd| / |fd| for central differences of ``f`` at ``p``."""
    import jax
    leaves, tree = jax.tree.flatten(p)
    gl = np.array([float(x) for x in jax.tree.leaves(g)])
    fd = np.zeros(len(leaves))
    for i in range(len(leaves)):
        up = [x + (h if j == i else 0.0) for j, x in enumerate(leaves)]
        dn = [x - (h if j == i else 0.0) for j, x in enumerate(leaves)]
        fd[i] = (float(f(jax.tree.unflatten(tree, up))) - float(f(jax.tree.unflatten(tree, dn)))) / (2 * h)
    rel = np.abs(gl - fd) / np.maximum(np.abs(fd), 1e-300)
    return float(np.max(rel)), gl, fd


def _time(fn, reps):
    """``(wall, cpu)`` seconds of one call after compile: the minimum over ``reps`` calls of
    wall time and of process CPU time (all threads; less sensitive to a loaded machine)."""
    import jax
    jax.block_until_ready(fn())
    ts, cs = [], []
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return float(np.min(ts)), float(np.min(cs))


def _standard_errors(grad_fn, p, h, total_residuals):
    """Expected standard errors of ``log sigma`` (~ relative errors of sigma) at ``p``: the
    inverse observed information of the total NLL ``total_residuals * mean loss``, its
    Hessian by central differences of the gradient (step ``h``)."""
    import jax
    leaves, tree = jax.tree.flatten(p)
    k = len(leaves)
    Hm = np.zeros((k, k))
    for i in range(k):
        up = jax.tree.unflatten(tree, [x + (h if j == i else 0.0) for j, x in enumerate(leaves)])
        dn = jax.tree.unflatten(tree, [x - (h if j == i else 0.0) for j, x in enumerate(leaves)])
        Hm[:, i] = (_flat(grad_fn(up)) - _flat(grad_fn(dn))) / (2 * h)
    Hm = 0.5 * (Hm + Hm.T) * total_residuals
    return np.sqrt(np.diag(np.linalg.inv(Hm)))


def run_sam(args, log):
    import jax
    import jax.numpy as jnp

    from ..horizontal.csam import NoiseParams, joint_problem
    from ..simulation.two_vehicles import Scenario, make_layout, simulate
    from ..tuning import csam_laplace_loss, csam_supervised_loss, log_noise

    sc = Scenario(num_steps=args.num_steps, num_landmarks=args.num_landmarks, slip_vehicle=-1,
                  seed=args.seed)
    layout = make_layout(sc)
    keys = jax.random.split(jax.random.PRNGKey(args.seed + 1), args.runs)
    data = jax.jit(jax.vmap(lambda k: simulate(k, sc, layout)))(keys)
    true = NoiseParams.from_scenario(sc)
    init = NoiseParams(*(s * f for s, f in zip(true, SAM_FACTORS)))
    p0 = log_noise(init)
    loss_b = csam_laplace_loss(sc, layout)
    loss_a = csam_supervised_loss(sc, layout)
    run0 = jax.tree.map(lambda x: x[0], data)
    cp0 = joint_problem(sc, layout, run0, init)

    out = {}
    if getattr(args, "check_gradients", False):
        out = _sam_checks(args, log, sc, layout, run0, p0, true, loss_a, loss_b)
    fit, hist = _sam_fit(args, log, sc, layout, data, run0, p0, true, init, loss_b, cp0)
    return {**out, **fit}, hist


def _sam_checks(args, log, sc, layout, run0, p0, true, loss_a, loss_b):
    """``--check-gradients``: loss (a), (b) gradients vs central differences, implicit vs
    unrolled gradient, gradient / solve timings."""
    import jax

    from ..horizontal import DenseCholesky
    from ..horizontal.adjoint import newton_solver
    from ..horizontal.csam import joint_problem
    from ..horizontal.solver import LevenbergMarquardt, damped_loop, solve
    from ..tuning import default_solver, implicit_solve, log_noise, noise_from_log, trajectory_error
    from ..tuning import unrolled_gauss_newton

    checks = {}
    for name, loss in (("laplace", loss_b), ("supervised", loss_a)):
        f = jax.jit(lambda p, loss=loss: loss(p, run0))
        g = jax.jit(jax.grad(lambda p, loss=loss: loss(p, run0)))(p0)
        err, gl, fd = _fd_check(f, g, p0, args.fd_step)
        checks[name] = {"grad": gl.tolist(), "fd": fd.tolist(), "max_rel_error": err}
        log(f"tune: grad check loss {name}: max rel error vs central FD {err:.2e}")

    def traj_implicit(p):
        cp = joint_problem(sc, layout, run0, noise_from_log(p))
        return trajectory_error(cp, implicit_solve(cp.problem, cp.init).values, run0.truth_world)

    def traj_unrolled(p):
        cp = joint_problem(sc, layout, run0, noise_from_log(p))
        v = unrolled_gauss_newton(cp.problem, cp.init, args.unrolled_iters)
        return trajectory_error(cp, v, run0.truth_world)

    # at the true sigmas (GN converges at rate ~0.06 there; 3x off it needs hundreds of steps)
    pt = log_noise(true)
    gi = _flat(jax.jit(jax.grad(traj_implicit))(pt))
    gu = _flat(jax.jit(jax.grad(traj_unrolled))(pt))
    unrolled_err = float(np.max(np.abs(gi - gu) / np.maximum(np.abs(gu), 1e-300)))
    log(f"tune: implicit vs unrolled ({args.unrolled_iters} GN iterations) gradient: max rel error {unrolled_err:.2e}")

    # --- timing: one gradient vs one plain default solve of the same problem (after compile)
    # Every function builds the problem from log sigma inside jit, as the loss does.
    def prob(p):
        return joint_problem(sc, layout, run0, noise_from_log(p))

    plain = jax.jit(lambda p: solve(prob(p).problem, prob(p).init, LevenbergMarquardt(linear_solver=DenseCholesky()), adjoint=None))
    first = jax.jit(lambda p: solve(prob(p).problem, prob(p).init, default_solver(), adjoint=None))
    newton = jax.jit(lambda p, v: damped_loop(prob(p).problem, v, newton_solver(100, 1e-7))[0].iterations)
    f_loss = jax.jit(lambda p: loss_b(p, run0))
    vg_loss = jax.jit(jax.value_and_grad(lambda p: loss_b(p, run0)))
    timing = {}
    for where, p in (("initial", p0), ("true", log_noise(true))):
        s_plain = plain(p)
        s_first = first(p)
        n_newton = newton(p, s_first.values)
        t = {"plain_solve_iterations": int(s_plain.iterations), "plain_solve_status": int(s_plain.status),
             "first_stage_iterations": int(s_first.iterations), "newton_steps": int(n_newton)}
        for key, fn in (("plain_solve", lambda: plain(p).values), ("first_stage", lambda: first(p).values),
                        ("newton_stage", lambda: newton(p, s_first.values)),
                        ("loss_forward", lambda: f_loss(p)), ("value_and_grad", lambda: vg_loss(p))):
            t[key + "_s"], t[key + "_cpu_s"] = _time(fn, args.timing_reps)
        t["grad_over_plain_solve"] = t["value_and_grad_s"] / t["plain_solve_s"]
        t["grad_over_plain_solve_cpu"] = t["value_and_grad_cpu_s"] / t["plain_solve_cpu_s"]
        t["grad_over_loss_forward"] = t["value_and_grad_s"] / t["loss_forward_s"]
        timing[where] = t
        log(f"tune: timing at the {where} sigmas (load {os.getloadavg()[0]:.1f}): plain default solve "
            f"{t['plain_solve_s'] * 1e3:.0f} ms ({t['plain_solve_iterations']} LM iterations), first stage "
            f"{t['first_stage_s'] * 1e3:.0f} ms + Newton {t['newton_stage_s'] * 1e3:.0f} ms ({t['newton_steps']} steps), "
            f"loss (b) forward {t['loss_forward_s'] * 1e3:.0f} ms, value+gradient {t['value_and_grad_s'] * 1e3:.0f} ms: "
            f"gradient / plain solve {t['grad_over_plain_solve']:.2f} wall, {t['grad_over_plain_solve_cpu']:.2f} CPU")
    ratio = max(t["grad_over_plain_solve"] for t in timing.values())
    return {"grad_checks": checks, "grad_vs_unrolled_max_rel_error": unrolled_err,
            "timing": timing, "grad_time_over_solve_time": ratio}


def _sam_fit(args, log, sc, layout, data, run0, p0, true, init, loss_b, cp0):
    """The fit of loss (b) on the batch, its unconverged-run counts and standard errors."""
    import jax
    import jax.numpy as jnp

    from ..horizontal.csam import joint_problem
    from ..tuning import batch_loss, implicit_solve, noise_from_log, tune

    quick = getattr(args, "quick", False)

    # runs whose implicit solve (LM first stage + Newton) does not converge get an approximate
    # gradient (status != 0): count them at the start and at the fit
    def status(p, run):
        cp = joint_problem(sc, layout, run, noise_from_log(p))
        return implicit_solve(cp.problem, cp.init).status

    statuses = jax.jit(jax.vmap(status, in_axes=(None, 0)))  # one compile for both calls

    def n_unconverged(p):
        return int(jnp.sum(statuses(p, data) != 0))

    unconverged = {"initial": n_unconverged(p0)} if not quick else {}

    # --- the fit
    log(f"tune: fitting loss (b) on {args.runs} runs of {args.num_steps} steps, start {SAM_FACTORS} x true")
    res = tune(loss_b, p0, data, max_steps=args.max_steps, print_fn=log, names=SIGMA_NAMES)
    fitted = noise_from_log(res.params)
    if not quick:
        unconverged["fitted"] = n_unconverged(res.params)
        log(f"tune: runs whose implicit solve did not converge: {unconverged['initial']} of {args.runs} "
            f"at the start, {unconverged['fitted']} at the fit")
    rel = np.abs(_flat(fitted) / _flat(true) - 1.0)
    hist = np.exp(np.stack([_flat(h) for h in res.history])) / _flat(true)[None]
    log(f"tune: fitted / true = {np.array2string(_flat(fitted) / _flat(true), precision=4)}; "
        f"max relative error {rel.max():.3f}")
    # statistical error of the estimate: inverse observed information at the fit
    m_run = int(sum(int(np.sum(np.asarray(g.weight) > 0)) * g.dim for g in cp0.problem.groups))
    g_batch = jax.jit(jax.grad(lambda p: batch_loss(loss_b, p, data, "auto")))
    se = (_standard_errors(g_batch, res.params, 1e-3, args.runs * m_run) if not quick
          else np.full(len(SIGMA_NAMES), np.nan))
    if not quick:
        log(f"tune: expected standard error of log sigma (~ relative error) at the fit: "
            f"{np.array2string(se, precision=4)}; |fitted/true - 1| / SE = {np.array2string(rel / se, precision=2)}")
    return {
        "true": dict(zip(SIGMA_NAMES, _flat(true).tolist())),
        "initial": dict(zip(SIGMA_NAMES, _flat(init).tolist())),
        "fitted": dict(zip(SIGMA_NAMES, _flat(fitted).tolist())),
        "relative_error": dict(zip(SIGMA_NAMES, rel.tolist())),
        "max_relative_error": float(rel.max()),
        "loss_history": res.losses.tolist(),
        "num_steps": res.num_steps, "converged": bool(res.converged), "seconds": res.seconds,
        "expected_standard_error": dict(zip(SIGMA_NAMES, se.tolist())),
        "max_error_over_standard_error": float(np.max(rel / se)),
        "unconverged_runs": unconverged,
        "num_runs": args.runs, "num_poses_per_vehicle": args.num_steps,
        "residuals_per_run": m_run,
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
    from ..tuning.ekf import VERTICAL_TRUE_FIELDS, vertical_nll_loss

    vehicle = V.Vehicle()
    terrain = tr.corridor()
    drive = DriveConfig(duration=duration)
    noise = SensorNoise()
    sim = jax.jit(jax.vmap(lambda k: simulate_drive(k, terrain, vehicle, drive, noise)[1]))
    inputs = sim(jax.random.split(jax.random.PRNGKey(seed + 7), num_runs))
    prior = V.default_prior(vehicle, x_front=drive.x_start,
                            z_front=float(tr.height_at(terrain, jnp.array([drive.x_start, drive.y]))))
    cfg = V.config_for(jax.tree.map(lambda x: x[0], inputs), vehicle, prior)
    loss = vertical_nll_loss(vehicle, prior, cfg)
    true = {k: float(getattr(noise, k)) for k in VERTICAL_TRUE_FIELDS}
    factors = dict(zip(VERTICAL_TRUE_FIELDS, (3.0, 1.0 / 3.0, 3.0, 1.0 / 3.0)))
    init = {k: true[k] * factors[k] for k in VERTICAL_TRUE_FIELDS}
    return inputs, loss, true, init


def run_ekf(args, log):
    import jax
    import jax.numpy as jnp

    from .. import vertical as V
    from ..tuning import tune
    from ..tuning.ekf import VERTICAL_TRUE_FIELDS

    inputs, loss, true, init = ekf_setup(args.ekf_runs, args.ekf_duration, args.seed)
    p0 = {k: jnp.log(jnp.asarray(v)) for k, v in init.items()}
    run0 = jax.tree.map(lambda x: x[0], inputs)
    f = jax.jit(lambda p: loss(p, run0))
    grad_check = None
    if getattr(args, "check_gradients", False):
        g = jax.jit(jax.grad(lambda p: loss(p, run0)))(p0)
        err, gl, fd = _fd_check(f, g, p0, args.fd_step)
        grad_check = {"grad": gl.tolist(), "fd": fd.tolist(), "max_rel_error": err,
                      "order": sorted(VERTICAL_TRUE_FIELDS)}
        log(f"tune: grad check loss (c) vertical EKF: max rel error vs central FD {err:.2e}")
    log(f"tune: fitting loss (c) on {args.ekf_runs} drives of {args.ekf_duration:g} s")
    res = tune(loss, p0, inputs, max_steps=args.max_steps, print_fn=log,
               names=sorted(VERTICAL_TRUE_FIELDS))
    fitted = {k: float(jnp.exp(res.params[k])) for k in VERTICAL_TRUE_FIELDS}
    rel = {k: abs(fitted[k] / true[k] - 1.0) for k in VERTICAL_TRUE_FIELDS}
    names = sorted(VERTICAL_TRUE_FIELDS)  # pytree (dict) leaf order
    hist = np.exp(np.stack([_flat(h) for h in res.history])) / np.array([true[k] for k in names])[None]
    log(f"tune: EKF fitted / true = " + ", ".join(f"{k} {fitted[k] / true[k]:.3f}" for k in names))
    from ..tuning import batch_loss
    n_steps = int(inputs.dx.shape[1])
    g_batch = jax.jit(jax.grad(lambda p: batch_loss(loss, p, inputs, "auto")))
    se_arr = _standard_errors(g_batch, res.params, 1e-3, args.ekf_runs * n_steps)
    se = dict(zip(names, se_arr.tolist()))
    log("tune: EKF expected standard error of log sigma at the fit: "
        + ", ".join(f"{k} {se[k]:.4f}" for k in names))
    return {
        "true": true, "initial": init, "fitted": fitted, "relative_error": rel,
        "max_relative_error": float(max(rel.values())), "loss_history": res.losses.tolist(),
        "expected_standard_error": se,
        "num_steps": res.num_steps, "converged": bool(res.converged), "seconds": res.seconds,
        "grad_check": grad_check,
        "held_at_default": [k for k in V.NoiseParams._fields if k not in VERTICAL_TRUE_FIELDS],
        "num_runs": args.ekf_runs, "duration_s": args.ekf_duration,
    }, (hist, names)


def _plot_history(ax, hist, names, tol, title):
    """Fitted sigma / true over the optimiser's iterations, with the +-tol target band."""
    for i, n in enumerate(names):
        ax.plot(hist[:, i], marker=".", label=n)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhspan(1.0 - tol, 1.0 + tol, color="0.85", zorder=0, label=f"±{tol:.0%}")
    ax.set_yscale("log")
    ax.set_xlabel("BFGS iteration")
    ax.set_ylabel("sigma / true")
    ax.set_title(title)
    ax.legend(fontsize=8)


def run(args) -> int:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import jaxsam  # noqa: F401  (float64)

    import argparse

    from ._common import log

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    apply_quick(args, vars(parser.parse_args(["--out", args.out])))
    os.makedirs(args.out, exist_ok=True)

    t0 = time.perf_counter()
    sam, sam_hist = run_sam(args, log)
    metrics = {
        "true": sam["true"], "initial": sam["initial"], "fitted": sam["fitted"],
        "max_relative_error": sam["max_relative_error"],
        "expected_standard_error": sam["expected_standard_error"],
        "sam": sam, "quick": bool(args.quick), "checked_gradients": bool(args.check_gradients),
    }
    if args.check_gradients:
        metrics.update({
            "grad_vs_fd_max_rel_error": max(c["max_rel_error"] for c in sam["grad_checks"].values()),
            "grad_vs_unrolled_max_rel_error": sam["grad_vs_unrolled_max_rel_error"],
            "grad_time_over_solve_time": sam["grad_time_over_solve_time"]})
    ekf_hist = None
    if not args.skip_ekf:
        ekf, ekf_hist = run_ekf(args, log)
        metrics["ekf"] = ekf
        metrics["ekf_max_relative_error"] = ekf["max_relative_error"]
        if ekf["grad_check"] is not None:
            metrics["ekf_grad_vs_fd_max_rel_error"] = ekf["grad_check"]["max_rel_error"]

    ncol = 1 if ekf_hist is None else 2
    fig, axes = plt.subplots(1, ncol, figsize=(6.5 * ncol, 4.2), squeeze=False)
    _plot_history(axes[0, 0], sam_hist, SIGMA_NAMES, 0.10, f"C-SAM, Laplace NLL (b), {args.runs} runs")
    if ekf_hist is not None:
        hist, names = ekf_hist
        _plot_history(axes[0, 1], hist, names, 0.15,
                      f"vertical EKF, innovation NLL (c), {args.ekf_runs} drives")
    fig.tight_layout()
    save_figure(fig, os.path.join(args.out, "params.png"), dpi=110)
    plt.close(fig)
    write_metrics(args.out, metrics, {"run_s": time.perf_counter() - t0})
    log(f"tune: wrote {args.out}/metrics.json and params.png")
    return 0


def main(argv=None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="jaxsam tune", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))
