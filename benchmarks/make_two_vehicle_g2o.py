"""Write generated two-vehicle problems as g2o files, for `jaxsam solve` and its peers.

    python benchmarks/make_two_vehicle_g2o.py --steps 250 --seeds 1 --out /tmp/tv
    python benchmarks/make_two_vehicle_g2o.py --steps 100 --seeds 64 --out /tmp/tv100

Each file: the two vehicles' motion factors (eq. 4-7, EDGE_SE2), their landmark observations
turned Cartesian (eq. 9-13, EDGE_SE2_XY), P's first pose fixed; Q's poses and the landmarks in
P's frame (Q's start placed through the first mutual rendezvous, as `csam.joint_problem`
does). g2o cannot hold the pose-to-pose rendezvous, so the vehicles are tied by their shared
landmarks. Same seed and size -> the same structure; other seeds -> other structures.
"""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import jaxsam  # noqa: F401
from jaxsam.geometry import compose
from jaxsam.horizontal import factors as F
from jaxsam.horizontal.csam import NoiseParams, joint_problem
from jaxsam.horizontal.problem import Values, make_problem
from jaxsam.io.atomic import atomic_write
from jaxsam.io.g2o import problem_to_g2o
from jaxsam.simulation.two_vehicles import Scenario, make_layout, simulate


@functools.lru_cache(maxsize=8)
def _simulator(steps: int, layout_seed: int):
    """``(scenario, layout, key -> (data, joint init))``, made once per size and layout, the
    simulation jit-compiled (op by op, 64 files of 2x100 took over 10 minutes)."""
    import jax
    sc = Scenario(num_steps=steps, seed=layout_seed)
    layout = make_layout(sc)

    def run(key):
        data = simulate(key, sc, layout)
        return data, joint_problem(sc, layout, data).init

    return sc, layout, jax.jit(run)


def two_vehicle_g2o(steps: int, seed: int, layout_seed: int | None = None) -> str:
    import jax
    sc, layout, run = _simulator(steps, seed if layout_seed is None else layout_seed)
    data, init = run(jax.random.PRNGKey(seed))
    T = sc.num_steps
    noise = NoiseParams.from_scenario(sc)
    ids, inv = np.unique(np.concatenate(layout.obs_landmark), return_inverse=True)
    nP = len(layout.obs_landmark[0])
    pose = np.concatenate([layout.obs_pose[0], layout.obs_pose[1] + T])
    r = np.concatenate([np.asarray(data.obs_range[0]), np.asarray(data.obs_range[1])])
    b = np.concatenate([np.asarray(data.obs_bearing[0]), np.asarray(data.obs_bearing[1])])
    b = np.where(r < 0, b + np.pi, b)      # a negative simulated range is the same point
    r = np.abs(r)
    groups = [F.motion_factors(np.concatenate([np.arange(T - 1), T + np.arange(T - 1)]),
                               np.concatenate([np.arange(1, T), T + np.arange(1, T)]),
                               jnp.concatenate([data.controls[0], data.controls[1]]), sc.dt, noise.motion),
              F.range_bearing_factors(pose, inv, r, b, noise.sigma_r, noise.sigma_beta)]
    problem = make_problem(2 * T, len(ids), groups, fixed_poses=[0])
    anchor_q = init.poses[2 * T + 1]
    poses0 = jnp.concatenate([init.poses[:T], compose(anchor_q[None], init.poses[T:2 * T])])
    del nP
    return problem_to_g2o(problem, Values(poses0, init.points))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=250, help="poses per vehicle")
    p.add_argument("--seeds", type=int, default=1, help="files, seeds 1..N (the same layout)")
    p.add_argument("--out", required=True, help="folder for the files")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for s in range(1, a.seeds + 1):
        atomic_write(out / f"two_vehicle_{a.steps}_{s:03d}.g2o", two_vehicle_g2o(a.steps, s, layout_seed=1))
    print(f"wrote {a.seeds} files to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
