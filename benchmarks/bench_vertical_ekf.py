"""Time the vertical EKF on a Monte Carlo batch: N seeded 60 s drives (1200 steps at 20 Hz)
filtered in one vmapped ``lax.scan`` call, after compile (issue 4 target: 200 runs < 10 s).

    python benchmarks/bench_vertical_ekf.py [--runs 200] [--repeat 3]

Reports the wall time of each repeat; the machine may be shared, so take the minimum.
"""

import argparse
import os
import time

import jax

import jaxsam  # noqa: F401
from jaxsam import vertical as V
from jaxsam.simulation import terrain as T
from jaxsam.simulation import vertical as SV


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--duration", type=float, default=60.0)
    a = p.parse_args()
    vehicle, terrain = V.Vehicle(), T.corridor()
    drive = SV.DriveConfig(duration=a.duration)
    keys = jax.random.split(jax.random.PRNGKey(0), a.runs)
    t0 = time.perf_counter()
    _, inputs = jax.jit(jax.vmap(lambda k: SV.simulate_drive(k, terrain, vehicle, drive)))(keys)
    jax.block_until_ready(inputs)
    print(f"simulate {a.runs} drives: {time.perf_counter() - t0:.1f} s (incl. compile)")
    prior = V.default_prior(vehicle)
    cfg = V.config_for(jax.tree.map(lambda x: x[0], inputs), vehicle, prior)
    f = jax.jit(jax.vmap(lambda i: V.vertical_filter(V.NoiseParams(), i, vehicle, prior, cfg)))
    t0 = time.perf_counter()
    jax.block_until_ready(f(inputs))
    print(f"EKF compile + first run: {time.perf_counter() - t0:.1f} s")
    times, cpu = [], []
    for _ in range(a.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(f(inputs))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    print(f"EKF {a.runs} runs x {drive.n_steps} steps: " + ", ".join(f"{t:.2f}" for t in times)
          + f" s wall (min {min(times):.2f} s); process CPU " + ", ".join(f"{c:.2f}" for c in cpu)
          + f" s (on a shared machine the CPU time is the work done); CPUs visible: "
          f"{os.cpu_count()}; load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
