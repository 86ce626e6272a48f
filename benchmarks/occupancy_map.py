"""The occupancy baselines' planning step against Matisse-G's and coverage-f's, in one run.

One planning step (``select_view``, jitted, after the initial view) per
planner on the same state, interleaved round by round so that a burst of
load hits every planner alike; compile time apart; the ratio to Matisse-G.
Also the map update that ``observe(..., scene=)`` adds to every step
(``occupancy_map.integrate_view`` for one camera), and ``observe`` with and
without it.

Scenes: one development object (006_mustard_bottle, 27 candidates, 256x256)
and the first development tabletop (3 objects), built by the simulator.

Run: ``python -m benchmarks.occupancy_map [--rounds R]``; writes
``benchmarks/results/occupancy_map.json``.
"""

from __future__ import annotations

import argparse
import functools

import jax
import jax.numpy as jnp
import numpy as np

import matisse_jax as mj
from benchmarks._common import block, report, time_compile, time_steady, write_results
from matisse_jax import occupancy_map
from matisse_jax import sim
from matisse_jax.sim.scene import TABLETOP_DEV_SPECS

PLANNERS = ("matisse-g", "coverage-f", "occupancy-f", "occupancy-rh")


def _scenes():
  obj = sim.precompute(sim.object_scene("006_mustard_bottle"), progress=False)
  names, seed = TABLETOP_DEV_SPECS[0]
  table = sim.precompute(sim.tabletop_scene(names, seed=seed), progress=False)
  return {"object": obj, "tabletop": table}


def _first_state(arrays, config):
  view = int(np.flatnonzero(np.asarray(arrays.valid))[0])
  state = mj.init_state(arrays, memory_depth=config.memory_depth, budget=config.budget)
  return mj.observe(state, jnp.int32(view), arrays.evidence[view],
                    mj.carve(state.occupancy, arrays.free_bits[view]),
                    pose=arrays.positions[view], tau_occ=0.0, scene=arrays), view


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds (best kept)")
  parser.add_argument("--repeats", type=int, default=5, help="calls per round (median)")
  args = parser.parse_args(argv)
  config = mj.planner_config(tau_occ=0.0)
  records = []
  for label, arrays in _scenes().items():
    state, view = _first_state(arrays, config)
    bound = arrays.num_objects * arrays.num_tokens
    steps = {p: jax.jit(functools.partial(mj.select_view, planner=p, max_occupied=bound))
             for p in PLANNERS}
    compiles = {p: time_compile(steps[p], state, arrays, config) for p in PLANNERS}
    best = {p: np.inf for p in PLANNERS}
    for _ in range(args.rounds):
      for p in PLANNERS:
        best[p] = min(best[p], time_steady(steps[p], state, arrays, config,
                                           repeats=args.repeats))
    for p in PLANNERS:
      records.append(report(f"occupancy_map.{label}.step.{p}", best[p] * 1e3, "ms",
                            candidates=arrays.num_candidates, objects=arrays.num_objects,
                            compile_s=round(compiles[p], 2)))
      records.append(report(f"occupancy_map.{label}.step.{p}.ratio",
                            best[p] / best["matisse-g"], "x", vs="matisse-g"))
    tokens = mj.planning.token_occupancy(state, arrays)
    integrate = jax.jit(functools.partial(occupancy_map.integrate_view,
                                          token_grid=arrays.token_grid))
    camera = arrays.cameras[view]
    args_map = (state.mapped, camera, tokens, arrays.token_centers, arrays.token_size,
                arrays.occluder_boxes)
    block(integrate(*args_map))
    records.append(report(f"occupancy_map.{label}.integrate_view",
                          time_steady(integrate, *args_map, repeats=args.repeats) * 1e3, "ms"))
  write_results("occupancy_map", records)


if __name__ == "__main__":
  main()
