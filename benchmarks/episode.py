"""Episodes: one whole episode per planner under one jit, and a vmapped sweep.

On the single-object setting (a YCB object in the 1 m cube, 27 candidates,
by default at the paper resolution 256x256 with a 64^3 grid and 16^3 tokens),
one line per figure:

* per planner: compile time and steady-state time of one episode of the
  default budget (5 views, tau_occ = 0 so that every episode uses it all);
* the greedy planner vmapped over a batch of configurations (``lam`` swept),
  steady-state time per configuration.

Run: ``python -m benchmarks.episode``.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import block, report, time_steady, write_results
from matisse_jax import planner_config
from matisse_jax import sim
from matisse_jax.episode import PLANNERS, run_episode


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--object", default="006_mustard_bottle", help="YCB name or mesh path")
  parser.add_argument("--resolution", type=int, default=256, help="image width and height")
  parser.add_argument("--grid-size", type=int, default=64)
  parser.add_argument("--token-grid", type=int, default=16)
  parser.add_argument("--configs", type=int, default=8, help="configurations in the sweep")
  parser.add_argument("--repeats", type=int, default=5)
  args = parser.parse_args(argv)

  start = time.perf_counter()
  scene = sim.object_scene(args.object, width=args.resolution, height=args.resolution,
                           grid_size=args.grid_size, token_grid=args.token_grid)
  arrays = sim.precompute(scene, progress=False)
  records = [report("precompute", time.perf_counter() - start, "s", object=args.object)]
  config = planner_config(tau_occ=0.0)
  first = int(np.flatnonzero(np.asarray(arrays.valid))[0])
  key = jax.random.PRNGKey(0)
  for planner in PLANNERS:
    start = time.perf_counter()
    block(run_episode(arrays, config, initial_view=first, planner=planner, key=key))
    compile_s = time.perf_counter() - start
    steady = time_steady(lambda: run_episode(arrays, config, initial_view=first,
                                             planner=planner, key=key),
                         repeats=args.repeats, warmup=1)
    records.append(report(f"episode/{planner}", steady, "s", first_call_s=round(compile_s, 3),
                          budget=config.budget))
  lams = jnp.linspace(0.0, 1.0, args.configs)
  batch = planner_config(lam=lams, alpha=jnp.ones_like(lams), ell=jnp.full_like(lams, 0.5),
                         gamma=jnp.full_like(lams, 0.9), tau_occ=jnp.zeros_like(lams))
  sweep = jax.jit(jax.vmap(lambda c: run_episode(arrays, c, initial_view=first,
                                                 planner="matisse-g")))
  steady = time_steady(sweep, batch, repeats=args.repeats, warmup=1)
  records.append(report("sweep/matisse-g per config", steady / args.configs, "s",
                        configs=args.configs))
  write_results("episode", records, object=args.object, resolution=args.resolution,
                grid_size=args.grid_size, token_grid=args.token_grid)


if __name__ == "__main__":
  main()
