"""Tuning: implicit gradients of the SAM solve, the losses, tune and the CLI (issue 7).

The default (fast) set shares one tiny two-vehicle problem (12 poses each, 8 landmarks,
3 rendezvous) and its compiled functions through module-scoped fixtures; the full-size
checks are marked slow.
"""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsam.horizontal import factors as F
from jaxsam.horizontal.csam import NoiseParams, joint_problem
from jaxsam.horizontal.problem import Values, cost, make_problem
from jaxsam.simulation.two_vehicles import Scenario, make_layout, simulate
from jaxsam.tuning import (batch_loss, csam_laplace_loss, exact_hessian, flatten_values,
                           implicit_solve, laplace_nll, laplace_terms, linear_logdet, log_noise,
                           noise_from_log, num_active_residuals,
                           trajectory_error, tune, unflatten_values, unrolled_gauss_newton,
                           vertical_params)

TINY = Scenario(num_steps=12, num_landmarks=8, slip_vehicle=-1)
FD_STEP = 1e-5


def _fd(f, p, h=FD_STEP):
    """Central differences of scalar ``f`` at the pytree ``p``, one per leaf."""
    leaves, tree = jax.tree.flatten(p)
    out = []
    for i in range(len(leaves)):
        up = [x + (h if j == i else 0.0) for j, x in enumerate(leaves)]
        dn = [x - (h if j == i else 0.0) for j, x in enumerate(leaves)]
        out.append((float(f(jax.tree.unflatten(tree, up))) - float(f(jax.tree.unflatten(tree, dn)))) / (2 * h))
    return np.array(out)


def _flat(g):
    return np.concatenate([np.ravel(np.asarray(x, dtype=float)) for x in jax.tree.leaves(g)])


def _off(sc, factors=(2, .5, 2, .5, 2)):
    return log_noise(NoiseParams(*(s * f for s, f in zip(NoiseParams.from_scenario(sc), factors))))


@pytest.fixture(scope="module")
def tiny():
    layout = make_layout(TINY)
    assert layout.rdv_time.size > 0
    data = jax.jit(jax.vmap(lambda k: simulate(k, TINY, layout)))(jax.random.split(jax.random.PRNGKey(3), 2))
    run0 = jax.tree.map(lambda x: x[0], data)
    return layout, data, run0, _off(TINY)


def _supervised_from(sc, layout, **kw):
    """Loss (a) of the solve started at ``v0``; the optimum is returned as aux."""

    def loss(q, d, v0):
        cp = joint_problem(sc, layout, d, noise_from_log(q))
        sol = implicit_solve(cp.problem, v0, **kw)
        return trajectory_error(cp, sol.values, d.truth_world), sol

    return loss


def _both_from(sc, layout):
    """``[loss (a), loss (b)]`` of one solve started at ``v0`` (loss (b) per residual, as
    :func:`csam_laplace_loss`), the optimum as aux."""

    def losses(q, d, v0):
        cp = joint_problem(sc, layout, d, noise_from_log(q))
        sol = implicit_solve(cp.problem, v0)
        lb = laplace_terms(cp.problem, sol.values) / num_active_residuals(cp.problem)
        return jnp.stack([trajectory_error(cp, sol.values, d.truth_world), lb]), sol

    return losses


@pytest.fixture(scope="module")
def both(tiny):
    """One compiled function: values ``(2,)`` of losses (a) and (b), their gradients (a pytree
    with a leading axis of 2, by two reverse passes through one solve) and the solution."""
    layout = tiny[0]
    losses = _both_from(TINY, layout)

    def value_and_jac(q, d, v0):
        vals, vjp, sol = jax.vjp(lambda q: losses(q, d, v0), q, has_aux=True)
        (jac,) = jax.vmap(vjp)(jnp.eye(2))
        return vals, jac, sol

    return jax.jit(value_and_jac), jax.jit(lambda d: joint_problem(TINY, layout, d).init)


@pytest.mark.slow  # the FD gradient tests check it too (a wrong H gives a wrong gradient)
def test_exact_hessian_matches_autodiff(tiny):
    layout, _, run0, p = tiny
    cp = joint_problem(TINY, layout, run0, noise_from_log(p))
    x = flatten_values(cp.init)
    H, g = jax.jit(exact_hessian)(cp.problem, cp.init)
    f = lambda y: 0.5 * cost(cp.problem, unflatten_values(cp.problem, y))  # noqa: E731
    H_ref = jax.jit(jax.hessian(f))(x)
    np.testing.assert_allclose(np.asarray(H), np.asarray(H_ref), rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(H_ref))))
    np.testing.assert_allclose(np.asarray(g), np.asarray(jax.grad(f)(x)), rtol=1e-10, atol=1e-8)


@pytest.mark.parametrize("which", [0, 1], ids=["supervised_a", "laplace_b"])
def test_gradient_matches_fd(tiny, both, which):
    layout, data, run0, p = tiny
    vj, init = both
    v0 = init(run0)
    vals, jac, sol = vj(p, run0, v0)
    assert int(sol.status) == 0
    fd = _fd(lambda q: vj(q, run0, v0)[0][which], p)
    np.testing.assert_allclose(_flat(jax.tree.map(lambda x: x[which], jac)), fd, rtol=1e-5, atol=1e-12)


def test_gradient_at_3x_off_sigmas_matches_fd(tiny, both):
    # the CLI's start: 100 tight LM iterations there ended |grad f| ~ 1e-3 away from the
    # optimum, which gave 1.4e-3 against FD before the exact-Newton stage
    layout, data, run0, _ = tiny
    vj, init = both
    v0 = init(run0)
    p3 = _off(TINY, (3, 1 / 3, 3, 1 / 3, 3))
    vals, jac, sol = vj(p3, run0, v0)
    assert int(sol.status) == 0
    for which in (0, 1):
        fd = _fd(lambda q: vj(q, run0, v0)[0][which], p3)
        np.testing.assert_allclose(_flat(jax.tree.map(lambda x: x[which], jac)), fd, rtol=1e-5, atol=1e-12)


def test_implicit_gradient_equals_unrolled(tiny, both):
    layout, data, run0, _ = tiny
    vj, init = both
    pt = log_noise(NoiseParams.from_scenario(TINY))

    def unrolled(q):
        cp = joint_problem(TINY, layout, run0, noise_from_log(q))
        return trajectory_error(cp, unrolled_gauss_newton(cp.problem, cp.init, 30), run0.truth_world)

    # at the true sigmas Gauss-Newton converges fast (rate ~0.06): 30 steps reach the fixed point
    GU = _flat(jax.jit(jax.grad(unrolled))(pt))
    G = _flat(jax.tree.map(lambda x: x[0], vj(pt, run0, init(run0))[1]))
    np.testing.assert_allclose(G, GU, rtol=1e-6, atol=1e-14)


def test_no_nan_at_zero_turn_rate_and_at_the_optimum(tiny, both):
    layout, data, run0, p = tiny
    vj, init = both
    straight = run0._replace(controls=run0.controls.at[..., 2].set(0.0))  # omega = 0 exactly
    _, jac, sol = vj(p, straight, init(straight))
    assert int(sol.status) == 0 and np.all(np.isfinite(_flat(jac)))
    _, jac_init, sol = vj(p, run0, init(run0))
    # start the solve at the converged optimum: same gradients, no NaN
    _, jac_opt, sol2 = vj(p, run0, sol.values)
    assert int(sol2.status) == 0 and np.all(np.isfinite(_flat(jac_opt)))
    np.testing.assert_allclose(_flat(jac_opt), _flat(jac_init), rtol=1e-7)


def test_unconverged_solve_flags_status_and_gives_a_finite_gradient(tiny):
    # a run whose Newton stage runs out of steps (H may be indefinite there): status says so,
    # and the gradient is an approximation from the damped factor, never NaN (a NaN would
    # stop the optimiser of a whole batch)
    layout, _, run0, _ = tiny
    from jaxsam.horizontal.solver import LevenbergMarquardt
    p = _off(TINY, (3, 1 / 3, 3, 1 / 3, 3))

    def loss(q):
        cp = joint_problem(TINY, layout, run0, noise_from_log(q))
        sol = implicit_solve(cp.problem, cp.init, LevenbergMarquardt(max_iters=1), newton_max_steps=1)
        return laplace_terms(cp.problem, sol.values), sol.status

    (val, status), g = jax.jit(jax.value_and_grad(loss, has_aux=True))(p)
    assert int(status) != 0 and np.isfinite(float(val)) and np.all(np.isfinite(_flat(g)))


def test_vmap_of_gradient_equals_loop(tiny, both):
    layout, data, run0, p = tiny
    vj, init = both
    v0 = jax.vmap(init)(data)
    batched = jax.jit(jax.vmap(vj, in_axes=(None, 0, 0)))(p, data, v0)[1]
    for b in range(2):
        one = vj(p, jax.tree.map(lambda x: x[b], data), jax.tree.map(lambda x: x[b], v0))[1]
        np.testing.assert_allclose(_flat(jax.tree.map(lambda x: x[b], batched)), _flat(one), rtol=1e-9, atol=1e-15)


def _points_only_problem(sigmas, z):
    """One 2D point measured directly three times (linear-Gaussian)."""
    cov = jnp.stack([jnp.diag(jnp.array([s, 2 * s]) ** 2) for s in sigmas])
    g = F.point_prior_factors(np.zeros(3, int), z, covariance=cov)
    return make_problem(0, 1, [g], gauge="none")


def test_laplace_nll_is_exact_for_a_linear_gaussian_problem():
    z = np.array([[0.1, -0.2], [0.3, 0.0], [0.15, -0.05]])
    sig = np.array([0.2, 0.3, 0.25])
    prob = _points_only_problem(jnp.asarray(sig), jnp.asarray(z))
    nll = float(laplace_nll(prob, Values(jnp.zeros((0, 3)), jnp.zeros((1, 2)))))
    # -log of  int prod_i N(z_i; x, Sigma_i) dx  (flat prior), by the trapezoidal rule on a
    # grid (exponentially accurate for this smooth, fast-decaying integrand)
    x, y = np.linspace(-1.5, 1.5, 1201), np.linspace(-2.0, 2.0, 1601)
    X, Y = np.meshgrid(x, y, indexing="ij")
    dens = np.ones_like(X)
    for (zx, zy), s in zip(z, sig):
        sx, sy = s, 2 * s
        dens *= np.exp(-0.5 * (((zx - X) / sx) ** 2 + ((zy - Y) / sy) ** 2)) / (2 * np.pi * sx * sy)
    val = np.trapezoid(np.trapezoid(dens, y, axis=1), x)
    assert nll == pytest.approx(-np.log(val), rel=1e-7)


def test_linear_logdet_of_dense_system_matches_numpy(tiny):
    layout, data, run0, p = tiny
    from jaxsam.horizontal.linear import DenseCholesky, linearize
    cp = joint_problem(TINY, layout, run0)
    ls = DenseCholesky()
    system = jax.jit(lambda p, v: ls.build(p, linearize(p, v)))(cp.problem, cp.init)
    free = np.asarray(cp.problem.free_mask()) > 0
    H = np.asarray(system.H)[np.ix_(free, free)]
    assert float(linear_logdet(cp.problem, system, ls)) == pytest.approx(np.linalg.slogdet(H)[1], rel=1e-10)
    with pytest.raises(TypeError, match="logdet"):
        linear_logdet(cp.problem, (system.H,), object())
    # logdet_spd's custom reverse mode: d log det H / dH = H^-1
    from jaxsam.tuning.losses import logdet_spd
    Hj = jnp.asarray(np.asarray(system.H) + np.diag(~free * 1.0))
    np.testing.assert_allclose(np.asarray(jax.grad(logdet_spd)(Hj)), np.linalg.inv(np.asarray(Hj)),
                               rtol=1e-8, atol=1e-12 * np.abs(np.linalg.inv(np.asarray(Hj))).max())


def test_tune_backtracks_on_a_stiff_loss_instead_of_restarting_forever():
    # curvature 300 against BFGS's identity start: the first step needs ~6 halvings of its
    # line search. Restarting the model every 3 rejections (as before) cut every search
    # short: tune never left y = 0 in 60 steps. Now it converges to the NumPy solution.
    A = jnp.array([[300.0, 40.0], [40.0, 50.0]])
    data = jnp.tile(jnp.array([1.0, -2.0]), (2, 1))
    res = tune(lambda p, d: 0.5 * (p["y"] - d) @ A @ (p["y"] - d), {"y": jnp.zeros(2)}, data,
               max_steps=60, verbose=False)
    assert res.converged and res.num_steps < 60
    np.testing.assert_allclose(np.asarray(res.params["y"]), [1.0, -2.0], atol=1e-5)


def test_tune_takes_descent_steps_and_validates(tiny):
    # a one-parameter quadratic through tune's BFGS: converges to the minimum
    data = {"a": jnp.array([1.0, 2.0, 3.0])}
    res = tune(lambda q, d: (q["x"] - d["a"]) ** 2, {"x": jnp.asarray(0.0)}, data, max_steps=30,
               verbose=False)
    assert float(res.params["x"]) == pytest.approx(2.0, abs=1e-6)
    assert res.losses[-1] < res.losses[0] and len(res.history) == res.num_steps + 1
    assert res.losses[0] == pytest.approx(14.0 / 3.0, rel=1e-12)  # mean (0 - a)^2, read from BFGS's first step
    assert tune(lambda q, d: (q["x"] - d["a"]) ** 2, {"x": jnp.asarray(0.0)}, data, max_steps=0,
                verbose=False).losses[0] == pytest.approx(14.0 / 3.0, rel=1e-12)
    q = {"x": jnp.asarray(0.5)}
    f = lambda q, d: (q["x"] - d["a"]) ** 3  # noqa: E731
    assert float(batch_loss(f, q, data, 1)) == pytest.approx(float(batch_loss(f, q, data, None)), rel=1e-14)
    assert float(batch_loss(f, q, data, 2)) == pytest.approx(np.mean((0.5 - np.array([1., 2., 3.])) ** 3))
    with pytest.raises(ValueError, match="batch_size"):
        batch_loss(f, q, data, 0)
    with pytest.raises(ValueError, match="non-finite"):
        tune(lambda q, d: q, jnp.asarray(np.nan), data, verbose=False)
    with pytest.raises(ValueError, match="batch axis"):
        tune(lambda q, d: q, jnp.asarray(0.0), {"a": jnp.zeros(3), "b": jnp.zeros(2)}, verbose=False)
    with pytest.raises(ValueError, match="unknown noise parameter"):
        vertical_params({"ranges": 0.0})
    cp = joint_problem(TINY, tiny[0], tiny[2])
    with pytest.raises(ValueError, match="GaussNewton or LevenbergMarquardt"):
        implicit_solve(cp.problem, cp.init, solver="lm")
    with pytest.raises(ValueError, match="hessian"):
        implicit_solve(cp.problem, cp.init, hessian="exact")


def test_ekf_innovation_nll_gradient_matches_fd():
    from jaxsam import vertical as V
    from jaxsam.simulation import terrain as tr
    from jaxsam.simulation.vertical import DriveConfig, SensorNoise, simulate_drive
    from jaxsam.tuning import vertical_nll_loss

    vehicle = V.Vehicle()
    drive = DriveConfig(duration=3.0, standstill=0.5, accel_time=0.5)
    _, inputs = jax.jit(lambda k: simulate_drive(k, tr.flat(), vehicle, drive, n_steps_ray=64))(
        jax.random.PRNGKey(0))
    prior = V.default_prior(vehicle)
    loss = vertical_nll_loss(vehicle, prior, V.config_for(inputs, vehicle, prior))
    p = {k: jnp.log(jnp.asarray(2.0 * getattr(SensorNoise(), k))) for k in ("range", "imu", "gyro", "body")}
    vg = jax.jit(jax.value_and_grad(loss))
    G = _flat(vg(p, inputs)[1])
    fd = _fd(lambda q: vg(q, inputs)[0], p)
    assert np.all(np.isfinite(G))
    np.testing.assert_allclose(G, fd, rtol=1e-5, atol=1e-9)


# --- slow: full-size problem, the PCG backward, the CLI ----------------------------------

@pytest.mark.slow
def test_ekf_loss_recovers_sigmas_from_3x_off():
    # issue 7 target: loss (c) recovers every sigma with a simulated truth within 15%
    from jaxsam.tuning.fit import ekf_setup
    from jaxsam.tuning import tune

    inputs, loss, true, init = ekf_setup(8, 30.0)
    p0 = {k: jnp.log(jnp.asarray(v)) for k, v in init.items()}
    res = tune(loss, p0, inputs, max_steps=60, verbose=False)
    ratio = {k: float(jnp.exp(res.params[k])) / true[k] for k in true}
    assert res.converged, ratio
    assert all(abs(r - 1.0) < 0.15 for r in ratio.values()), ratio


@pytest.mark.slow
def test_full_size_gradients_match_fd_dense_and_pcg():
    from jaxsam.horizontal.structured import ChainSchur
    from jaxsam.horizontal.solver import LevenbergMarquardt

    sc = Scenario(slip_vehicle=-1)
    layout = make_layout(sc)
    run0 = simulate(jax.random.PRNGKey(5), sc, layout)
    p = _off(sc, (3, 1 / 3, 3, 1 / 3, 3))
    vg = jax.jit(jax.value_and_grad(csam_laplace_loss(sc, layout)))
    G = _flat(vg(p, run0)[1])
    np.testing.assert_allclose(G, _fd(lambda q: vg(q, run0)[0], p), rtol=1e-5, atol=1e-10)
    # the matrix-free PCG backward with the structured solver's Gauss-Newton preconditioner
    # (its forward polish is a fixed number of undamped Newton steps: at the true sigmas,
    # where LM itself converges)
    pt = log_noise(NoiseParams.from_scenario(sc))
    ls = ChainSchur(joint_problem(sc, layout, run0).problem)
    loss = _supervised_from(sc, layout, solver=LevenbergMarquardt(linear_solver=ls), polish_steps=2)
    loss_d = _supervised_from(sc, layout)
    v0 = joint_problem(sc, layout, run0).init
    # v0 passed as an argument: check_values cannot test a closed-over constant under jit
    g_pcg = jax.jit(jax.grad(lambda q, v: loss(q, run0, v)[0]))(pt, v0)
    g_dense = jax.jit(jax.grad(lambda q, v: loss_d(q, run0, v)[0]))(pt, v0)
    np.testing.assert_allclose(_flat(g_pcg), _flat(g_dense), rtol=1e-6)


@pytest.mark.slow
def test_cli_tune_tiny(tmp_path):
    from jaxsam.cli import main
    out = tmp_path / "tune"
    rc = main(["tune", "--out", str(out), "--runs", "2", "--num-steps", "20", "--num-landmarks", "8",
               "--max-steps", "2", "--skip-ekf", "--unrolled-iters", "5", "--timing-reps", "1",
               "--check-gradients"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    for key in ("true", "initial", "fitted", "max_relative_error", "grad_vs_fd_max_rel_error",
                "grad_time_over_solve_time", "expected_standard_error"):
        assert key in m
    assert m["initial"]["sigma_v"] == pytest.approx(3 * Scenario().sigma_v)
    assert m["grad_vs_fd_max_rel_error"] < 1e-5
    assert os.path.getsize(out / "params.png") > 1000


def test_tune_quick_sets_only_the_options_left_at_their_defaults():
    import argparse

    from jaxsam.experiments.tune import QUICK, add_arguments, apply_quick
    p = argparse.ArgumentParser()
    add_arguments(p)
    defaults = vars(p.parse_args(["--out", "x"]))
    args = p.parse_args(["--out", "x", "--quick", "--runs", "7"])
    apply_quick(args, defaults)
    assert args.runs == 7  # given explicitly: kept
    assert (args.num_steps, args.max_steps, args.skip_ekf) == (QUICK["num_steps"], QUICK["max_steps"], True)
    assert not args.check_gradients
    plain = p.parse_args(["--out", "x"])
    apply_quick(plain, defaults)
    assert (plain.runs, plain.num_steps) == (32, 100)  # no --quick: untouched
