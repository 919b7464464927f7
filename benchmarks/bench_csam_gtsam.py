"""jaxsam vs GTSAM on seeded two-vehicle C-SAM problems (issue 3). Not part of the tests.

Usage::

    python benchmarks/bench_csam_gtsam.py                      # all cases, table to stdout
    python benchmarks/bench_csam_gtsam.py --sizes 100 250 --batch 64 --json out.json

Each case runs in its own subprocess (so compile time and peak RSS are its own), and in
that one process solves the same problem with jaxsam and with GTSAM (PyPI wheel, C++
factors, ``LevenbergMarquardtOptimizer``, COLAMD + multifrontal Cholesky).

How the costs are made comparable. The C-SAM joint problem (``csam.joint_problem``)
observes landmarks with the paper's *Cartesian* factor (eq. 9-13) through Q's *anchor*,
and its odometry error is g2o's ``t2v``. GTSAM's C++ factors differ: ``BetweenFactorPose2``
uses ``Logmap``, ``BearingRangeFactor2D`` the polar error ``[bearing, range]``, and there
is no anchor. So each case also builds the **GTSAM formulation in jaxsam**: Q's poses in
the common frame (the anchor composed in; the same optimum, since ``between`` is invariant
to a common left transform), bearing-range factors with GTSAM's error and noise, and
between factors with ``Logmap`` (kinds registered below). jaxsam's cost of that problem at
the initial values is checked equal to ``2 * graph.error`` (GTSAM's error is half chi2),
and both optima must agree to ``--cost-tol`` (1e-6 relative). The native C-SAM problem is
timed as well and checked against the dense Cholesky reference (1e-8) where n allows.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# --- GTSAM-equivalent kinds for jaxsam -------------------------------------------------

def _register_gtsam_kinds():
    import jax.numpy as jnp

    from jaxsam.geometry import between, wrap_angle
    from jaxsam.horizontal import factors as F

    def logmap(p):
        th = p[2]
        small = jnp.abs(th) < 1e-4
        ths = jnp.where(small, 1.0, th)
        h = jnp.where(small, 1.0 - th * th / 12.0, 0.5 * ths / jnp.tan(0.5 * ths))
        return jnp.stack([h * p[0] + 0.5 * th * p[1], -0.5 * th * p[0] + h * p[1], th])

    def g_between(xi, xj, z):
        return logmap(between(z, between(xi, xj)))

    def g_bearing_range(x, l, z):   # z = [bearing, range]
        d = l[:2] - x[:2]
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        lx, ly = c * d[0] + s * d[1], -s * d[0] + c * d[1]
        return jnp.stack([wrap_angle(jnp.arctan2(ly, lx) - z[0]), jnp.hypot(lx, ly) - z[1]])

    def g_bearing_range_pose(xa, xb, z):
        return g_bearing_range(xa, xb[:2], z)

    if "gtsam_between" not in F.KINDS:     # declared once, like any user factor
        F.factor(F.Pose2, F.Pose2, dim=3, name="gtsam_between")(g_between)
        F.factor(F.Pose2, F.Point2, dim=2, name="gtsam_bearing_range")(g_bearing_range)
        F.factor(F.Pose2, F.Pose2, dim=2, name="gtsam_bearing_range_pose")(g_bearing_range_pose)


# --- problems ------------------------------------------------------------------------

def scenario(N, seed, rendezvous):
    from jaxsam.simulation.two_vehicles import Scenario
    return Scenario(num_steps=N, seed=seed, max_rendezvous=rendezvous)


def make_case(N, key_seed, rendezvous=5, layout=None, sc=None):
    """(scenario, layout, data, CsamProblem) for 2 x N poses, trial ``key_seed``."""
    import jax

    from jaxsam.horizontal.csam import joint_problem
    from jaxsam.simulation.two_vehicles import make_layout, simulate
    sc = scenario(N, 0, rendezvous) if sc is None else sc
    layout = make_layout(sc) if layout is None else layout
    data = _positive_ranges(simulate(jax.random.PRNGKey(key_seed), sc, layout))
    return sc, layout, data, joint_problem(sc, layout, data)


def _positive_ranges(data):
    """Range noise can make a short simulated range negative, which the factor constructors
    reject; ``(-r, b)`` is the same measured point as ``(r, b + pi)``, so flip those."""
    import jax.numpy as jnp

    from jaxsam.geometry import wrap_angle
    rs, bs = [], []
    for r, b in zip(data.obs_range, data.obs_bearing):
        neg = r < 0
        rs.append(jnp.abs(r))
        bs.append(jnp.where(neg, wrap_angle(b + jnp.pi), b))
    neg = data.rdv_range < 0
    return data._replace(obs_range=tuple(rs), obs_bearing=tuple(bs), rdv_range=jnp.abs(data.rdv_range),
                         rdv_bearing=jnp.where(neg, wrap_angle(data.rdv_bearing + jnp.pi), data.rdv_bearing))


def gtsam_form(sc, data, cp):
    """The same problem with GTSAM's factor errors and no anchor (numpy pieces + jaxsam problem)."""
    import jax.numpy as jnp

    from jaxsam.geometry import compose
    from jaxsam.horizontal.factors import FactorGroup
    from jaxsam.horizontal.problem import Values, make_problem
    _register_gtsam_kinds()
    p = cp.problem
    T = sc.num_steps
    by = {g.kind: g for g in p.groups}
    mot = by["between"]
    aQ = np.asarray(cp.init.poses[2 * T + 1])
    poses0 = np.asarray(cp.init.poses[:2 * T]).copy()
    poses0[T:] = np.asarray(compose(jnp.asarray(aQ)[None], cp.init.poses[T:2 * T]))
    pts0 = np.asarray(cp.init.points)
    Wobs = np.diag([1.0 / sc.sigma_beta, 1.0 / sc.sigma_r])
    obs_pose = np.concatenate([np.asarray(by["point"].indices[0]), np.asarray(by["anchored_point"].indices[0])])
    obs_pt = np.concatenate([np.asarray(by["point"].indices[1]), np.asarray(by["anchored_point"].indices[2])])
    obs_z = np.stack([np.concatenate([np.asarray(b) for b in data.obs_bearing]),
                      np.concatenate([np.asarray(r) for r in data.obs_range])], 1)
    rv = by["rendezvous"]
    rdv_a, rdv_b = np.asarray(rv.indices[0]), np.asarray(rv.indices[2])
    rdv_z = np.stack([np.asarray(data.rdv_bearing).reshape(-1), np.asarray(data.rdv_range).reshape(-1)], 1)
    d = dict(T=T, mot_i=np.asarray(mot.indices[0]), mot_j=np.asarray(mot.indices[1]),
             mot_z=np.asarray(mot.measurement), mot_W=np.asarray(mot.sqrt_info),
             obs_pose=obs_pose, obs_pt=obs_pt, obs_z=obs_z, rdv_a=rdv_a, rdv_b=rdv_b, rdv_z=rdv_z,
             sig=(sc.sigma_beta, sc.sigma_r), poses0=poses0, pts0=pts0)

    def grp(kind, idx, z, W):
        k = z.shape[0]
        return FactorGroup(kind=kind, indices=tuple(jnp.asarray(i, dtype=jnp.int32) for i in idx),
                           measurement=jnp.asarray(z), sqrt_info=jnp.broadcast_to(jnp.asarray(W), (k,) + W.shape[-2:]),
                           weight=jnp.ones((k,)))
    groups = [grp("gtsam_between", (d["mot_i"], d["mot_j"]), d["mot_z"], d["mot_W"]),
              grp("gtsam_bearing_range", (obs_pose, obs_pt), obs_z, Wobs),
              grp("gtsam_bearing_range_pose", (rdv_a, rdv_b), rdv_z, Wobs)]
    prob = make_problem(2 * T, pts0.shape[0], groups, fixed_poses=[0])
    return d, prob, Values(jnp.asarray(poses0), jnp.asarray(pts0))


def gtsam_graph(d):
    import gtsam
    X = lambda i: gtsam.symbol("x", int(i))  # noqa: E731
    L = lambda j: gtsam.symbol("l", int(j))  # noqa: E731
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    g.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*d["poses0"][0]), gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)))
    for i, j, z, W in zip(d["mot_i"], d["mot_j"], d["mot_z"], d["mot_W"]):
        g.add(gtsam.BetweenFactorPose2(X(i), X(j), gtsam.Pose2(*z), gtsam.noiseModel.Gaussian.SqrtInformation(W)))
    nm = gtsam.noiseModel.Diagonal.Sigmas(np.array(d["sig"]))
    for i, j, z in zip(d["obs_pose"], d["obs_pt"], d["obs_z"]):
        g.add(gtsam.BearingRangeFactor2D(X(i), L(j), gtsam.Rot2(z[0]), z[1], nm))
    for a, b, z in zip(d["rdv_a"], d["rdv_b"], d["rdv_z"]):
        g.add(gtsam.BearingRangeFactorPose2(X(a), X(b), gtsam.Rot2(z[0]), z[1], nm))
    for i, x in enumerate(d["poses0"]):
        v.insert(X(i), gtsam.Pose2(*x))
    for j, l in enumerate(d["pts0"]):
        v.insert(L(j), np.asarray(l, dtype=float))
    return g, v


def gtsam_solve(d, rtol, atol, graph=None):
    import gtsam
    g, v = gtsam_graph(d) if graph is None else graph
    prm = gtsam.LevenbergMarquardtParams()
    prm.setRelativeErrorTol(rtol)
    prm.setAbsoluteErrorTol(atol)
    prm.setMaxIterations(100)
    opt = gtsam.LevenbergMarquardtOptimizer(g, v, prm)
    res = opt.optimize()
    return 2.0 * g.error(res), opt.iterations(), 2.0 * g.error(v)


def _timeit(f, repeats):
    ts = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return min(ts), out


# --- workers ---------------------------------------------------------------------------

def worker_single(a):
    import jax

    import jaxsam  # noqa: F401
    from jaxsam.horizontal.linear import DenseCholesky, linearize
    from jaxsam.horizontal.problem import cost
    from jaxsam.horizontal.solver import LevenbergMarquardt, solve
    from jaxsam.horizontal.structured import ChainSchur
    N = a.N
    out = dict(case=f"single 2x{N}", N=N)
    sc, layout, data, cp = make_case(N, 1, a.rendezvous)
    p = cp.problem
    out.update(poses=p.num_poses, points=p.num_points, factors=int(sum(g.size for g in p.groups)),
               obs_per_pose=float(sum(g.size for g in p.groups if "point" in g.kind) / (2 * N)))
    rss0 = _rss_mb()
    t = time.perf_counter()
    ls = ChainSchur(p)
    out["structure_s"] = time.perf_counter() - t
    out.update(chain=ls.num_chain, border=ls.num_border,
               system_mb=8 * (18 * ls.num_chain + 3 * ls.num_chain * ls.num_border + ls.num_border ** 2) / 2 ** 20)
    lm = LevenbergMarquardt(rtol=a.rtol, atol=a.atol, linear_solver=ls)
    t = time.perf_counter()
    s = solve(p, cp.init, lm)
    s.cost.block_until_ready()
    out["jax_first_s"] = time.perf_counter() - t
    out["jax_s"], s = _timeit(lambda: jax.block_until_ready(solve(p, cp.init, lm)), a.repeats)
    out.update(jax_iters=int(s.iterations), jax_cost=float(s.cost), jax_status=int(s.status))
    # a new problem of the same size: no recompile
    _, _, data2, cp2 = make_case(N, 2, a.rendezvous, layout=layout, sc=sc)
    ls2 = ChainSchur(cp2.problem)
    t = time.perf_counter()
    jax.block_until_ready(solve(cp2.problem, cp2.init, LevenbergMarquardt(rtol=a.rtol, atol=a.atol, linear_solver=ls2)))
    out["jax_new_problem_s"] = time.perf_counter() - t
    if p.num_variables <= a.dense_max:
        lmd = LevenbergMarquardt(rtol=a.rtol, atol=a.atol, linear_solver=DenseCholesky())
        sd = solve(p, cp.init, lmd)
        out["dense_s"], sd = _timeit(lambda: jax.block_until_ready(solve(p, cp.init, lmd)), a.repeats)
        out["dense_cost"] = float(sd.cost)
        out["rel_cost_vs_dense"] = abs(float(s.cost) - float(sd.cost)) / float(sd.cost)
    # profile of one iteration's parts (separately jitted)
    lin_f = jax.jit(lambda v: linearize(p, v))
    build_f = jax.jit(lambda l: ls.build(p, l))
    solve_f = jax.jit(lambda sy: ls.solve(p, sy, 1e-3))
    cost_f = jax.jit(lambda v: cost(p, v))
    lin = jax.block_until_ready(lin_f(cp.init))
    sy = jax.block_until_ready(build_f(lin))
    jax.block_until_ready((solve_f(sy), cost_f(cp.init)))
    r = max(a.repeats, 3)
    out["prof_linearize_s"] = _timeit(lambda: jax.block_until_ready(lin_f(cp.init)), r)[0]
    out["prof_build_s"] = _timeit(lambda: jax.block_until_ready(build_f(lin)), r)[0]
    out["prof_solve_s"] = _timeit(lambda: jax.block_until_ready(solve_f(sy)), r)[0]
    out["prof_cost_s"] = _timeit(lambda: jax.block_until_ready(cost_f(cp.init)), r)[0]
    # GTSAM formulation: in jaxsam and in GTSAM
    d, pg, vg = gtsam_form(sc, data, cp)
    lsg = ChainSchur(pg)
    lmg = LevenbergMarquardt(rtol=a.rtol, atol=a.atol, linear_solver=lsg)
    t = time.perf_counter()
    jax.block_until_ready(solve(pg, vg, lmg))
    out["jaxg_first_s"] = time.perf_counter() - t
    out["jaxg_s"], sg = _timeit(lambda: jax.block_until_ready(solve(pg, vg, lmg)), a.repeats)
    out.update(jaxg_iters=int(sg.iterations), jaxg_cost=float(sg.cost), jaxg_init_cost=float(cost(pg, vg)))
    out["jax_peak_rss_mb"] = _rss_mb() - rss0
    rss1 = _rss_mb()
    t = time.perf_counter()
    graph = gtsam_graph(d)
    out["gtsam_graph_s"] = time.perf_counter() - t
    out["gtsam_s"], (gc, gi, g0) = _timeit(lambda: gtsam_solve(d, a.rtol, a.atol, graph), a.repeats)
    out.update(gtsam_cost=gc, gtsam_iters=gi, gtsam_init_cost=g0, gtsam_peak_rss_growth_mb=_rss_mb() - rss1)
    out["rel_init_cost_jaxg_vs_gtsam"] = abs(out["jaxg_init_cost"] - g0) / g0
    out["rel_cost_jaxg_vs_gtsam"] = abs(out["jaxg_cost"] - gc) / gc
    return out


def worker_batch(a):
    import jax
    import jax.numpy as jnp

    import jaxsam  # noqa: F401
    from jaxsam.horizontal.problem import Values, stack_problems
    from jaxsam.horizontal.solver import LevenbergMarquardt, solve, solve_batch
    from jaxsam.horizontal.structured import ChainSchur
    N, B = a.N, a.batch
    out = dict(case=f"MC {B} x 2x{N}", N=N, batch=B)  # solve_batch default: lax.map, batch_size 1 on CPU
    sc = scenario(N, 0, a.rendezvous)
    from jaxsam.simulation.two_vehicles import make_layout
    layout = make_layout(sc)
    cases = [make_case(N, 100 + k, a.rendezvous, layout=layout, sc=sc) for k in range(B)]
    forms = [gtsam_form(c[0], c[2], c[3]) for c in cases]
    rss0 = _rss_mb()
    res = {}
    for tag, probs, vals in (("jax", [c[3].problem for c in cases], [c[3].init for c in cases]),
                             ("jaxg", [f[1] for f in forms], [f[2] for f in forms])):
        sp = stack_problems(probs)
        sv = Values(jnp.stack([v.poses for v in vals]), jnp.stack([v.points for v in vals]))
        lm = LevenbergMarquardt(rtol=a.rtol, atol=a.atol, linear_solver=ChainSchur(probs[0]))
        t = time.perf_counter()
        jax.block_until_ready(solve_batch(sp, sv, lm))
        out[f"{tag}_first_s"] = time.perf_counter() - t
        out[f"{tag}_s"], s = _timeit(lambda: jax.block_until_ready(solve_batch(sp, sv, lm)), a.repeats)
        out[f"{tag}_iters_max"] = int(jnp.max(s.iterations))
        out[f"{tag}_converged"] = int(jnp.sum(s.status == 0))
        res[tag] = np.asarray(s.cost)
        if tag == "jax" and a.vmap_all:   # the whole batch in one vmap, for comparison
            jax.block_until_ready(solve_batch(sp, sv, lm, batch_size=None))
            out["jax_vmap_all_s"] = _timeit(lambda: jax.block_until_ready(
                solve_batch(sp, sv, lm, batch_size=None)), a.repeats)[0]
        if tag == "jax":
            ref = [float(solve(cases[k][3].problem, cases[k][3].init,
                               LevenbergMarquardt(rtol=a.rtol, atol=a.atol)).cost) for k in range(min(4, B))]
            out["rel_cost_vs_dense_max"] = float(np.max(np.abs(res[tag][:len(ref)] - ref) / np.array(ref)))
    out["jax_peak_rss_mb"] = _rss_mb() - rss0
    t = time.perf_counter()
    gres = [gtsam_solve(f[0], a.rtol, a.atol) for f in forms]
    out["gtsam_with_graph_s"] = time.perf_counter() - t
    graphs = [gtsam_graph(f[0]) for f in forms]
    t = time.perf_counter()
    gres = [gtsam_solve(f[0], a.rtol, a.atol, gr) for f, gr in zip(forms, graphs)]
    out["gtsam_s"] = time.perf_counter() - t
    gc = np.array([r[0] for r in gres])
    out["gtsam_iters_max"] = int(max(r[1] for r in gres))
    rel = (res["jaxg"] - gc) / gc
    out["rel_cost_jaxg_vs_gtsam_max"] = float(np.max(np.abs(rel)))
    out["rel_cost_jaxg_vs_gtsam_median"] = float(np.median(np.abs(rel)))
    out["trials_same_cost_1e-6"] = int(np.sum(np.abs(rel) <= 1e-6))
    out["trials_jaxg_lower"] = int(np.sum(rel < -1e-6))
    out["trials_gtsam_lower"] = int(np.sum(rel > 1e-6))
    return out


# --- driver ----------------------------------------------------------------------------

def _run_worker(kind, N, a):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", kind, "--N", str(N),
           "--batch", str(a.batch), "--repeats", str(a.repeats), "--rtol", str(a.rtol),
           "--atol", str(a.atol), "--vmap-all", str(a.vmap_all), "--rendezvous", str(a.rendezvous), "--dense-max", str(a.dense_max)]
    print(f"# running {kind} N={N} ...", file=sys.stderr, flush=True)
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        print(r.stderr[-3000:], file=sys.stderr)
        return dict(case=f"{kind} 2x{N}", error=r.stderr.strip().splitlines()[-1] if r.stderr else "failed")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _table(rows, a):
    print(f"\njaxsam ChainSchur vs GTSAM LM ({os.cpu_count()} CPUs; rtol {a.rtol}; min of {a.repeats})")
    print("single solves (times in s; ratio = jaxsam / GTSAM, < 1 means jaxsam is faster):")
    h = ("case", "factors", "border", "jax", "jax-g", "gtsam", "ratio", "ratio-g", "it j/g", "compile",
         "new-prob", "dense", "dcost", "gcost", "rss MB")
    print("(jax: C-SAM problem; jax-g: GTSAM's formulation in jaxsam; compile = first call - steady call;\n"
          " dcost: rel. cost diff ChainSchur vs dense; gcost: jax-g cost / GTSAM cost - 1)")
    print(" | ".join(h))
    for r in rows:
        if "error" in r:
            print(r["case"], "ERROR", r["error"])
            continue
        if "batch" in r:
            continue
        print(" | ".join([r["case"], str(r["factors"]), str(r["border"]), f"{r['jax_s']:.4f}", f"{r['jaxg_s']:.4f}",
                          f"{r['gtsam_s']:.4f}", f"{r['jax_s'] / r['gtsam_s']:.2f}", f"{r['jaxg_s'] / r['gtsam_s']:.2f}",
                          f"{r['jax_iters']}/{r['gtsam_iters']}", f"{r['jax_first_s'] - r['jax_s']:.1f}",
                          f"{r['jax_new_problem_s']:.3f}", f"{r['dense_s']:.4f}" if "dense_s" in r else "-",
                          f"{r['rel_cost_vs_dense']:.1e}" if "rel_cost_vs_dense" in r else "-",
                          f"{r['jaxg_cost'] / r['gtsam_cost'] - 1:+.1e}", f"{r['jax_peak_rss_mb']:.0f}"]))
    print("profile of one LM iteration (s): linearize | build (assembly) | linear solve | cost")
    for r in rows:
        if "prof_solve_s" in r:
            print(f"  {r['case']}: {r['prof_linearize_s']:.4f} | {r['prof_build_s']:.4f} | "
                  f"{r['prof_solve_s']:.4f} | {r['prof_cost_s']:.4f}")
    for r in rows:
        if "batch" in r and "error" not in r:
            B = r["batch"]
            print(f"\nMonte Carlo {r['case']}: jaxsam vmap {r['jax_s']:.3f} s ({B / r['jax_s']:.0f}/s), "
                  f"GTSAM-form {r['jaxg_s']:.3f} s ({B / r['jaxg_s']:.0f}/s); GTSAM loop {r['gtsam_s']:.3f} s "
                  f"({B / r['gtsam_s']:.0f}/s), with graph building {r['gtsam_with_graph_s']:.3f} s")
            print(f"  throughput ratio jaxsam/GTSAM: {r['gtsam_s'] / r['jax_s']:.2f}x "
                  f"(GTSAM-form {r['gtsam_s'] / r['jaxg_s']:.2f}x; vs GTSAM incl. graph "
                  f"{r['gtsam_with_graph_s'] / r['jax_s']:.2f}x); compile {r['jax_first_s'] - r['jax_s']:.1f} s; "
                  f"iters max {r['jax_iters_max']}/{r['gtsam_iters_max']}; converged {r['jax_converged']}/{B}; "
                  f"max rel cost vs GTSAM {r['rel_cost_jaxg_vs_gtsam_max']:.1e}, vs dense {r['rel_cost_vs_dense_max']:.1e}")
            print(f"  GTSAM formulation, jaxsam vs GTSAM: {r['trials_same_cost_1e-6']}/{B} trials at the same cost "
                  f"(1e-6; median rel diff {r['rel_cost_jaxg_vs_gtsam_median']:.1e}); lower cost: jaxsam in "
                  f"{r['trials_jaxg_lower']}, GTSAM in {r['trials_gtsam_lower']} (other local minima)")
            if "jax_vmap_all_s" in r:
                print(f"  one vmap over all {B} (batch_size=None): {r['jax_vmap_all_s']:.3f} s "
                      f"({B / r['jax_vmap_all_s']:.0f}/s)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[100, 250, 1000, 5000])
    ap.add_argument("--batch", type=int, default=256, help="Monte Carlo batch size (0: skip)")
    ap.add_argument("--batch-steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rtol", type=float, default=1e-6, help="relative cost-decrease tolerance (both)")
    ap.add_argument("--atol", type=float, default=1e-9)
    ap.add_argument("--rendezvous", type=int, default=5)
    ap.add_argument("--dense-max", type=int, default=2000, help="largest n solved densely too")
    ap.add_argument("--json", default=None)
    ap.add_argument("--vmap-all", type=int, default=1, help="also time one vmap over the whole batch")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--N", type=int, default=100, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        out = (worker_single if a.worker == "single" else worker_batch)(a)
        print(json.dumps(out))
        return 0
    rows = [_run_worker("single", N, a) for N in a.sizes]
    if a.batch:
        rows.append(_run_worker("batch", a.batch_steps, a))
    _table(rows, a)
    if a.json:
        with open(a.json + ".tmp", "w") as f:
            json.dump(rows, f, indent=1)
        os.replace(a.json + ".tmp", a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
