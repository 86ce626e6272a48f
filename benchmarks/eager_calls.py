"""Public core functions called outside ``jit``: compilations and latency per call.

A user who calls the public functions one by one (a robotics loop, a
notebook) pays for every XLA program they dispatch. For each of the most
used public core functions this prints, on one small scene (27 candidates,
8^3 tokens, one object, 64 x 64 images):

* ``setup``: seconds and XLA compilations of building the scene, the cameras,
  the visibility and a first state with the public API (most of the
  functions below run there once, so their own first calls below compile
  only what setup did not: ``compiles_total`` is the figure to compare);
* ``compiles``, ``first_s``: compilations and seconds of a function's first
  measured call;
* ``steady_us``: median microseconds per later call with the same shapes.

Usage: ``python -m benchmarks.eager_calls`` (writes
``benchmarks/results/eager_calls.json``; ``--out NAME`` another name, to
keep a before and an after side by side).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

import matisse_jax as mj
from benchmarks._common import block, report, time_steady, write_results

_compiles = [0]


def _count(event, duration, **kwargs):
  del duration, kwargs
  if event == "/jax/core/compile/backend_compile_duration":
    _compiles[0] += 1


def _scene(token_grid: int = 8, edge: float = 0.2):
  axis = (jnp.arange(token_grid) + 0.5) * edge / token_grid - edge / 2
  centers = jnp.stack(jnp.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(1, -1, 3)
  ball = jnp.linalg.norm(centers, axis=-1) < 0.08
  positions = mj.cube_grid_positions(center=jnp.zeros(3), size=1.0, per_axis=3)
  intrinsics = mj.pinhole_intrinsics(64, 64, fov_x_deg=60.0)
  cameras = mj.cameras_looking_at(positions, jnp.zeros(3), width=64, height=64,
                                  intrinsics=intrinsics)
  scene = mj.PlanningScene(positions=positions, cameras=cameras,
                           valid=jnp.ones(positions.shape[0], bool), token_centers=centers,
                           token_size=jnp.full(1, edge / token_grid), target=jnp.zeros(3),
                           metric="euclidean", grid_size=token_grid, token_grid=token_grid)
  return scene, centers, ball, intrinsics


def calls() -> dict:
  """The measured calls, in order: name -> a function of no arguments."""
  scene, centers, ball, intrinsics = _scene()
  config = mj.planner_config(budget=4, tau_occ=0.0)
  num_tokens = centers.shape[1]
  seen = mj.visible_tokens_batched(scene.cameras, centers[0], ball[0],
                                   token_size=float(scene.token_size[0]))
  evidence = seen.astype(jnp.float32)
  state = mj.init_state(scene, memory_depth=config.memory_depth, budget=config.budget,
                        occupancy=ball)
  state = mj.observe(state, 0, evidence[0][None], ball, pose=scene.positions[0],
                     tau_occ=config.tau_occ)
  memory = mj.memory_init(num_tokens, 4)
  camera = mj.make_camera(intrinsics, mj.look_at(scene.positions[0], jnp.zeros(3)), width=64,
                          height=64)
  return {
      "planner_config": lambda: mj.planner_config(budget=4, tau_occ=0.0),
      "pinhole_intrinsics": lambda: mj.pinhole_intrinsics(64, 64, fov_x_deg=60.0),
      "look_at": lambda: mj.look_at(scene.positions[1], jnp.zeros(3)),
      "make_camera": lambda: mj.make_camera(intrinsics, camera.world_from_camera, width=64,
                                            height=64),
      "cameras_looking_at": lambda: mj.cameras_looking_at(scene.positions, jnp.zeros(3),
                                                          width=64, height=64,
                                                          intrinsics=intrinsics),
      "memory_init": lambda: mj.memory_init(num_tokens, 4),
      "memory_update": lambda: mj.memory_update(memory, evidence[:2], jnp.arange(2)),
      "accumulated_evidence": lambda: mj.accumulated_evidence(state.memory),
      "evidential_uncertainty": lambda: mj.evidential_uncertainty(
          mj.accumulated_evidence(state.memory), 1.0),
      "exploration_factor": lambda: mj.exploration_factor(
          scene.positions, state.poses, state.taken, lam=0.5, ell=0.5),
      "visible_tokens": lambda: mj.visible_tokens(camera, centers[0], ball[0],
                                                  token_size=float(scene.token_size[0])),
      "visible_tokens_batched": lambda: mj.visible_tokens_batched(
          scene.cameras, centers[0], ball[0], token_size=float(scene.token_size[0])),
      "init_state": lambda: mj.init_state(scene, memory_depth=config.memory_depth,
                                          budget=config.budget, occupancy=ball),
      "observe": lambda: mj.observe(state, 1, evidence[1][None], ball,
                                    pose=scene.positions[1], tau_occ=config.tau_occ),
      "select_view": lambda: mj.select_view(state, scene, config, planner="matisse-g",
                                            max_occupied=num_tokens),
  }


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--out", default="eager_calls", help="results file name (no .json)")
  parser.add_argument("--repeats", type=int, default=30)
  args = parser.parse_args(argv)
  jax.monitoring.register_event_duration_secs_listener(_count)
  start, before = time.perf_counter(), _compiles[0]
  measured = calls()
  records = [report("setup", time.perf_counter() - start, "s", compiles=_compiles[0] - before)]
  for name, call in measured.items():
    before, start = _compiles[0], time.perf_counter()
    block(call())
    first = time.perf_counter() - start
    compiles = _compiles[0] - before
    steady = time_steady(call, repeats=args.repeats)
    records.append(report(name, steady * 1e6, "us", first_s=round(first, 4),
                          compiles=compiles))
  total = sum(r.get("compiles", 0) for r in records)
  records.append(report("compiles_total", total, "programs"))
  write_results(args.out, records,
                note="first calls in the order listed, on one process; steady: median of "
                     f"{args.repeats} calls after 2 warm-up calls")


if __name__ == "__main__":
  main()
