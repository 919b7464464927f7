"""`jaxsam solve --batch` and a long two-vehicle file through the CLI, against GTSAM (issue 18).

    python benchmarks/bench_cli_batch.py [--batch 64] [--steps 100] [--long 5000] [--json OUT]

1. Writes ``--batch`` generated two-vehicle g2o files of ``--steps`` poses per vehicle (one
   structure, other seeds: ``make_two_vehicle_g2o.py``), runs
   ``python -m jaxsam.cli solve --batch FILES --json R`` in a subprocess (the CLI as users
   run it: its own ``compile_s`` and ``solve_s``) and GTSAM's native LM on every file in a
   loop (``g2o_files.run_gtsam`` with native BearingRange factors, as ``bench_peers.py``:
   ``optimize()`` time summed over the files; its Python-callback g2o factors took 70x
   longer). Throughput
   ratio = GTSAM loop time / jaxsam batch solve time.
2. ``--long N``: one 2xN file, ``jaxsam solve FILE --json`` against GTSAM's LM on it
   (time ratio), with both processes' peak RSS.

3. ``--memory N [N ...]``: for 2xN files, the solve's own memory from XLA's buffer assignment
   of the compiled ``jaxsam solve`` chunk (``memory_analysis()``: temporaries and arguments,
   MB), in this process (the peak RSS of item 2 includes the compiler and the runtime).

Prints a table and the load average; ``--json`` writes the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _cli(args, out_json):
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "jaxsam.cli", "solve", *args, "--json", str(out_json)],
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 4):
        raise RuntimeError(f"jaxsam solve failed ({proc.returncode}): {proc.stderr[-2000:]}")
    rep = json.loads(Path(out_json).read_text())
    rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    return rep.get("metrics", rep), wall, rss


def _gtsam(paths, max_iters):
    from g2o_files import run_gtsam

    from jaxsam.io.g2o import read_g2o
    tot, its, chi = 0.0, [], []
    for p in paths:
        g = read_g2o(p)
        _, _, _, info = run_gtsam(g, p, max_iters, landmarks="bearing-range")  # native C++ factors
        tot += info["solve_s"]
        its.append(info["iterations"])
        chi.append(info["final_gtsam_chi2"])
    return tot, its, chi


def solve_memory(steps: int) -> dict:
    """XLA's buffer assignment of the compiled solve chunk ``jaxsam solve`` runs on a generated
    2x``steps`` file (same solver choice, 10 iterations): temporaries and arguments in MB."""
    import dataclasses

    import equinox as eqx
    import jax
    import jax.numpy as jnp
    from make_two_vehicle_g2o import two_vehicle_g2o

    from jaxsam.horizontal import solve
    from jaxsam.horizontal.auto import make_solver
    from jaxsam.io.g2o import read_g2o
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "f.g2o"
        path.write_text(two_vehicle_g2o(steps, 1, layout_seed=1))
        g = read_g2o(path)
    solver = make_solver("lm", 100, "auto", g.problem)
    chunk = dataclasses.replace(solver, max_iters=10, initial_lambda=jnp.asarray(1e-8))
    dyn, static = eqx.partition((g.problem, g.values, chunk), eqx.is_array)
    m = jax.jit(lambda d: solve(*eqx.combine(d, static))).lower(dyn).compile().memory_analysis()
    return {"steps": steps, "linear_solver": type(solver.linear_solver).__name__,
            "temp_mb": m.temp_size_in_bytes / 2 ** 20, "argument_mb": m.argument_size_in_bytes / 2 ** 20}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--long", type=int, default=5000, help="poses per vehicle of the long file (0: skip)")
    ap.add_argument("--max-iters", type=int, default=100)
    ap.add_argument("--memory", type=int, nargs="*", default=[],
                    help="poses per vehicle of files whose solve memory (XLA buffer assignment) is reported")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    from make_two_vehicle_g2o import main as make_files
    rows = {"load_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if a.batch:
            make_files(["--steps", str(a.steps), "--seeds", str(a.batch), "--out", str(tmp / "b")])
            files = sorted(str(p) for p in (tmp / "b").glob("*.g2o"))
            rep, wall, rss = _cli(["--batch", *files, "--max-iters", str(a.max_iters)], tmp / "b.json")
            g_s, g_its, _ = _gtsam(files, a.max_iters)
            rows["batch"] = {"files": len(files), "steps": a.steps, "jaxsam_compile_s": rep["compile_s"],
                             "jaxsam_solve_s": rep["solve_s"], "jaxsam_wall_s": wall,
                             "gtsam_loop_s": g_s, "gtsam_iterations_mean": sum(g_its) / len(g_its),
                             "throughput_vs_gtsam": g_s / rep["solve_s"],
                             "linear_solver": rep.get("linear_solver"), "load": os.getloadavg()[0]}
            print(f"batch {len(files)} x 2x{a.steps}: jaxsam solve {rep['solve_s']:.3f} s "
                  f"(compile {rep['compile_s']:.1f} s, wall {wall:.1f} s), GTSAM loop {g_s:.3f} s: "
                  f"throughput {g_s / rep['solve_s']:.2f}x GTSAM (load {os.getloadavg()[0]:.2f})", flush=True)
        if a.long:
            make_files(["--steps", str(a.long), "--seeds", "1", "--out", str(tmp / "l")])
            f = str(next((tmp / "l").glob("*.g2o")))
            rep, wall, rss = _cli([f, "--max-iters", str(a.max_iters)], tmp / "l.json")
            g_s, g_its, _ = _gtsam([f], a.max_iters)
            rows["long"] = {"steps": a.long, "jaxsam_compile_s": rep["compile_s"], "jaxsam_solve_s": rep["solve_s"],
                            "jaxsam_iterations": rep.get("iterations"), "jaxsam_wall_s": wall,
                            "jaxsam_peak_rss_mb": rss, "gtsam_solve_s": g_s, "gtsam_iterations": g_its[0],
                            "ratio_vs_gtsam": rep["solve_s"] / g_s, "linear_solver": rep.get("linear_solver"),
                            "load": os.getloadavg()[0]}
            print(f"long 2x{a.long}: jaxsam solve {rep['solve_s']:.3f} s ({rep.get('iterations')} it, "
                  f"{rep.get('linear_solver')}, compile {rep['compile_s']:.1f} s, peak RSS {rss:.0f} MB), "
                  f"GTSAM {g_s:.3f} s ({g_its[0]} it): {rep['solve_s'] / g_s:.2f}x (load {os.getloadavg()[0]:.2f})",
                  flush=True)
    if a.memory:
        rows["memory"] = [solve_memory(n) for n in a.memory]
        for r in rows["memory"]:
            print(f"memory 2x{r['steps']}: {r['linear_solver']}, temporaries {r['temp_mb']:.1f} MB, "
                  f"arguments {r['argument_mb']:.1f} MB", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
