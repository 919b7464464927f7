"""Cost of one gradient of the tuning losses against one plain default solve (issue 7).

    python benchmarks/tune_gradient.py [--reps 7] [--seed 1]

Full-size two-vehicle problem (Scenario defaults, no slip: 2 x 100 poses, 24 landmarks,
648 variables). Every function builds the problem from ``log sigma`` inside ``jit`` (as the
losses do); times are after compile, the minimum over ``--reps`` calls, wall and process CPU.
``plain_solve`` is ``LevenbergMarquardt()`` (the default of ``jaxsam.horizontal.solve``);
``*_value_and_grad`` the implicit gradients of losses (a) and (b). Printed at the true sigmas
and at sigmas 3x off (the ``jaxsam tune`` start), with the load average.
"""

import argparse
import os

import jax
import jax.numpy as jnp

import jaxsam  # noqa: F401  (float64)
from jaxsam.horizontal.csam import NoiseParams, joint_problem
from jaxsam.horizontal.linear import DenseCholesky, linearize
from jaxsam.horizontal.solver import LevenbergMarquardt, _solve
from jaxsam.tuning.fit import time_call as _time
from jaxsam.simulation.two_vehicles import Scenario, make_layout, simulate
from jaxsam.tuning import (csam_laplace_loss, csam_supervised_loss, default_solver, exact_hessian,
                           linear_logdet, log_noise, noise_from_log)
from jaxsam.tuning.implicit import _masked, _newton



def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    sc = Scenario(slip_vehicle=-1)
    layout = make_layout(sc)
    run = simulate(jax.random.PRNGKey(args.seed), sc, layout)
    true = NoiseParams.from_scenario(sc)

    def prob(p):
        return joint_problem(sc, layout, run, noise_from_log(p))

    ls = DenseCholesky()
    plain = jax.jit(lambda p: _solve(prob(p).problem, prob(p).init, LevenbergMarquardt()))
    first = jax.jit(lambda p: _solve(prob(p).problem, prob(p).init, default_solver()))
    newton = jax.jit(lambda p, v: _newton(prob(p).problem, v, 100, 1e-7))
    exact = jax.jit(lambda p, v: jax.scipy.linalg.cho_factor(_masked(prob(p).problem, *exact_hessian(prob(p).problem, v))[0])[0])

    def logdet(p, v):
        return linear_logdet(prob(p).problem, ls.build(prob(p).problem, linearize(prob(p).problem, v)), ls)

    ld = jax.jit(logdet)
    ld_grad = jax.jit(jax.grad(logdet, argnums=(0, 1)))
    lb, la = csam_laplace_loss(sc, layout), csam_supervised_loss(sc, layout)
    fb = jax.jit(lambda p: lb(p, run))
    vgb = jax.jit(jax.value_and_grad(lambda p: lb(p, run)))
    vga = jax.jit(jax.value_and_grad(lambda p: la(p, run)))
    for where, fac in (("true", 1.0), ("3x off", 3.0)):
        p = log_noise(NoiseParams(*(s * f for s, f in zip(true, (fac, 1 / fac, fac, 1 / fac, fac)))))
        s_plain, s_first = plain(p), first(p)
        v = s_first.values
        n_newton = int(newton(p, v)[1])
        rows = {"plain_solve": lambda: plain(p).values, "first_stage (LM <= 10)": lambda: first(p).values,
                f"newton_stage ({n_newton} steps)": lambda: newton(p, v)[0],
                "exact_hessian+cholesky": lambda: exact(p, v), "gn_logdet": lambda: ld(p, v),
                "gn_logdet_gradient": lambda: ld_grad(p, v), "loss_b_forward": lambda: fb(p),
                "loss_b_value_and_grad": lambda: vgb(p), "loss_a_value_and_grad": lambda: vga(p)}
        print(f"--- sigmas {where}: plain solve {int(s_plain.iterations)} LM iterations (status "
              f"{int(s_plain.status)}), load average {os.getloadavg()[0]:.2f}")
        res = {k: _time(f, args.reps) for k, f in rows.items()}
        w0, c0 = res["plain_solve"]
        for k, (w, c) in res.items():
            print(f"{k:28s} wall {w * 1e3:8.1f} ms  cpu {c * 1e3:8.1f} ms   / plain solve: wall {w / w0:5.2f}  cpu {c / c0:5.2f}")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
