"""Your own scene, your own loop: the planner with no simulator.

A user with their own shape, cameras and evidence: a voxelized torus of
T^3 tokens in a 1 m cube, 40 cameras on a 1.2 m sphere, and as the
"generator" a per-view evidence of their own (here: the tokens a view sees,
weighted by their distance). Everything is the public core API
(``import matisse_jax``); ``matisse_jax.sim`` is never imported.

1. plans a whole episode as one jit-compiled ``lax.scan`` of the public
   planning step (``select_view`` then ``observe``);
2. vmaps that episode over 8 values of ``lam`` in one compiled call;
3. takes the gradient of the smooth view score (``surrogate_gain``) at a
   camera centre (the hard score's gradient is zero almost everywhere);
4. refines the next view continuously on the 1.2 m sphere
   (``sphere_action_space``), which keeps the refined pose on it.

Run: ``python examples/own_scene.py`` (``--token-grid 8`` for a quick run).
"""

from __future__ import annotations

import argparse
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

import matisse_jax as mj


def torus_tokens(token_grid: int, *, edge=1.0, major=0.3, minor=0.12):
  """Token centres [1, Q, 3] of a cube at the origin and the torus occupancy [1, Q]."""
  axis = (jnp.arange(token_grid) + 0.5) * edge / token_grid - edge / 2
  centers = jnp.stack(jnp.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(1, -1, 3)
  x, y, z = centers[..., 0], centers[..., 1], centers[..., 2]
  ring = jnp.sqrt(x * x + y * y) - major
  return centers, ring * ring + z * z <= minor * minor


def sphere_cameras(count: int, *, radius=1.2, size=64) -> mj.Camera:
  """``count`` cameras on a Fibonacci sphere of ``radius`` around the origin, looking at it."""
  i = np.arange(count) + 0.5
  polar, azimuth = np.arccos(1 - 2 * i / count), np.pi * (1 + 5 ** 0.5) * i
  positions = radius * np.stack([np.sin(polar) * np.cos(azimuth),
                                 np.sin(polar) * np.sin(azimuth), np.cos(polar)], -1)
  return mj.cameras_looking_at(jnp.asarray(positions, jnp.float32), jnp.zeros(3),
                               intrinsics=mj.pinhole_intrinsics(size, size, fov_x_deg=60.0),
                               width=size, height=size)


def my_evidence(scene: mj.PlanningScene, occupied) -> jax.Array:
  """[N, O, Q] the user's evidence per view: seen tokens, weighted by 1 / distance."""
  seen = mj.visible_tokens(scene.cameras, scene.token_centers[0], occupied[0],
                           token_size=scene.token_size[0])  # [N, Q]
  distance = jnp.linalg.norm(scene.token_centers[0][None] - scene.positions[:, None], axis=-1)
  return (seen / distance)[:, None, :].astype(jnp.float32)


@functools.partial(jax.jit, static_argnames=("max_occupied",))
def plan_episode(scene, config, evidence, occupancy, first, *, max_occupied):
  """One episode of ``config.budget`` views from ``first``: the public step in a scan."""
  def observe(state, view, occluders=0):
    index = jnp.maximum(view, 0)
    return mj.observe(state, view, evidence[index], occupancy, pose=scene.positions[index],
                      tau_occ=config.tau_occ, occluders=occluders, scene=scene)

  def step(state, _):
    choice = mj.select_view(state, scene, config, planner="matisse-g",
                            max_occupied=max_occupied)
    return observe(state, choice.view, choice.occluders), choice.view

  state = mj.init_state(scene, memory_depth=config.memory_depth, budget=config.budget,
                        occupancy=occupancy)
  state, _ = jax.lax.scan(step, observe(state, first), None, length=config.budget - 1)
  return state


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--token-grid", type=int, default=16, help="tokens per axis (T)")
  parser.add_argument("--cameras", type=int, default=40)
  parser.add_argument("--budget", type=int, default=6, help="views per episode")
  args = parser.parse_args(argv)

  centers, occupied = torus_tokens(args.token_grid)
  cameras = sphere_cameras(args.cameras)
  scene = mj.PlanningScene(
      positions=cameras.center, cameras=cameras, valid=jnp.ones(args.cameras, bool),
      token_centers=centers, token_size=jnp.full(1, 1.0 / args.token_grid),
      target=jnp.zeros(3), metric="euclidean", grid_size=args.token_grid,
      token_grid=args.token_grid)
  # The reconstruction is the user's own (fixed) shape: no stability stop.
  config = mj.planner_config(budget=args.budget, tau_occ=0.0, ell=0.6)
  evidence = my_evidence(scene, occupied)
  bound = int(occupied.sum())

  start = time.perf_counter()
  state = plan_episode(scene, config, evidence, occupied, 0, max_occupied=bound)
  jax.block_until_ready(state)
  print(f"episode ({args.budget} views, compiled in {time.perf_counter() - start:.1f} s): "
        f"views {np.asarray(state.views).tolist()}")

  lams = jnp.linspace(0.0, 1.0, 8)
  sweep = mj.planner_config(lam=lams, alpha=jnp.ones(8), ell=jnp.full(8, 0.6),
                            gamma=jnp.full(8, 0.9), tau_occ=jnp.zeros(8), budget=args.budget)
  batched = jax.vmap(lambda c: plan_episode(scene, c, evidence, occupied, 0,
                                            max_occupied=bound))(sweep)
  for lam, views in zip(np.asarray(lams), np.asarray(batched.views)):
    print(f"  lam {lam:.2f}: views {views.tolist()}")

  uncertainty = mj.evidential_uncertainty(mj.accumulated_evidence(state.memory), config.alpha)
  score = functools.partial(mj.surrogate_gain, arrays=scene, occupied=occupied,
                            uncertainty=uncertainty, active=state.active,
                            acquired=state.poses, acquired_mask=state.taken,
                            lam=config.lam, ell=config.ell)
  here = scene.positions[int(state.views[1])]
  gradient = jax.grad(lambda p: score(p))(here)
  print(f"surrogate score {float(score(here)):.4f} at view {int(state.views[1])}, "
        f"|gradient| {float(jnp.linalg.norm(gradient)):.4f}")

  space = mj.sphere_action_space(jnp.zeros(3), 1.2, min_distance=0.05)
  choice = mj.select_view(state, scene, config, planner="matisse-g", max_occupied=bound)
  refined = mj.refine_view(scene, state=state, start=scene.positions[int(choice.view)],
                           config=config, space=space, max_occupied=bound)
  radius = float(jnp.linalg.norm(refined.position))
  print(f"refined view {int(choice.view)}: kept {bool(refined.kept)}, score "
        f"{float(refined.discrete_gain):.4f} -> {float(refined.gain):.4f}, |p| = {radius:.3f} m")
  return state, batched, refined


if __name__ == "__main__":
  main()
