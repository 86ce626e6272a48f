"""Your own torch generator, in the planning loop on a simulated YCB object.

A user with a generator of their own plugs it into the same driver that
``matisse evaluate --generator trained`` uses (``bridges.play_episodes``):

* the generator implements the protocol of ``bridges`` (``__call__(ViewBatch)
  -> GeneratorOutput``, with ``token_grid`` and ``grid_size``); here a
  space-carving "generator" written in a few lines of torch: a cell is empty
  when some view sees through it, the evidence of a token in a view is the
  share of its cell's sub-points that project onto the object in that view;
* ``matisse_jax.sim.view_renderer`` renders the crops it reads (canonical
  depth, mask, known mask, crop intrinsics; conventions in
  ``matisse_jax/sim/generator_views.py``);
* ``bridges.play_episodes`` plays Matisse-G and random with it, one episode
  per seed, all seeds in lockstep.

Run: ``python -m examples.own_generator [--mesh 025_mug] [--small]``.
"""

from __future__ import annotations

import argparse

import jax
import numpy as np
import torch

import bridges
import matisse_jax as mj
from matisse_jax import sim
from matisse_jax.sim.sweep import initial_view


def cell_centers(grid: int) -> torch.Tensor:
  """[G^3, 3] centres of a G^3 grid over the canonical cube [-0.5, 0.5]^3 (C order)."""
  axis = (torch.arange(grid, dtype=torch.float32) + 0.5) / grid - 0.5
  return torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=-1).reshape(-1, 3)


def project(points: torch.Tensor, views: bridges.ViewBatch):
  """Pixel rows, columns [V, M] (long), depths [V, M] and an in-crop mask of ``points``."""
  pose = views.world_from_camera
  local = torch.einsum("vji,vmj->vmi", pose[:, :3, :3], points[None] - pose[:, None, :3, 3])
  z = local[..., 2].clamp(min=1e-6)
  k = views.intrinsics
  col = torch.floor(k[:, None, 0, 0] * local[..., 0] / z + k[:, None, 0, 2]).long()
  row = torch.floor(k[:, None, 1, 1] * local[..., 1] / z + k[:, None, 1, 2]).long()
  size = views.depths.shape[-1]
  inside = (local[..., 2] > 1e-6) & (col >= 0) & (col < size) & (row >= 0) & (row < size)
  return row.clamp(0, size - 1), col.clamp(0, size - 1), local[..., 2], inside


class CarvingGenerator:
  """Space carving of the depth crops, as a torch generator of the protocol."""

  def __init__(self, token_grid: int, grid_size: int):
    self.token_grid, self.grid_size = token_grid, grid_size
    self.crop_size = 64
    self.cells = cell_centers(grid_size)
    self.tokens = cell_centers(token_grid)

  @torch.no_grad()
  def __call__(self, views: bridges.ViewBatch) -> bridges.GeneratorOutput:
    num_views = views.depths.shape[0]
    frames = torch.arange(num_views)[:, None]
    row, col, z, inside = project(self.cells, views)
    depth = views.depths[frames, row, col]
    on_object = views.masks[frames, row, col] & inside
    known = views.known[frames, row, col] & inside
    margin = 1.0 / self.grid_size
    empty = known & (~on_object | (z < depth - margin))
    logits = torch.where(empty.any(dim=0), -4.0, 4.0).reshape((self.grid_size,) * 3)
    row, col, _, inside = project(self.tokens, views)
    evidence = (views.masks[frames, row, col] & inside).float()  # [V, Q]
    features = evidence[..., None].expand(-1, -1, 8).contiguous()
    return bridges.GeneratorOutput(token_features=features, occupancy_logits=logits,
                                   evidence=evidence)


def main(argv=None) -> dict:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--mesh", default="025_mug")
  parser.add_argument("--seeds", default="0,1")
  parser.add_argument("--planners", default="matisse-g,random")
  parser.add_argument("--small", action="store_true",
                      help="a 64 x 64 camera and a 32^3 grid (a quick run)")
  args = parser.parse_args(argv)
  sizes = dict(width=64, height=64, grid_size=32, token_grid=8) if args.small else {}
  scene = sim.object_scene(args.mesh, **sizes)
  arrays = sim.precompute(scene, progress=False)
  generator = CarvingGenerator(scene.token_grid, scene.grid_size)
  render = sim.view_renderer(scene, crop_size=generator.crop_size)
  config = mj.planner_config(budget=4, tau_occ=0.0, ell=float(arrays.ell))
  configs = jax.tree_util.tree_map(lambda x: np.asarray(x)[None], config)
  seeds = [int(s) for s in args.seeds.split(",")]
  episodes = [bridges.Episode(scene=0, first=initial_view(arrays, seed),
                              key=jax.random.PRNGKey(seed), label=f"seed {seed}")
              for seed in seeds]
  obj = scene.objects[0]
  results = {}
  for planner in args.planners.split(","):
    records, timings = bridges.play_episodes(
        generator, sim.stack_scenes([arrays]), configs, episodes, planner=planner,
        render=lambda s, o, view: render(view), cube_centers=np.asarray(obj.center)[None, None],
        cube_edges=np.asarray([[obj.edge]]), batch=len(episodes))
    for seed, record in zip(seeds, records):
      acquired = np.zeros(arrays.num_candidates, bool)
      acquired[list(record.views)] = True
      metrics = sim.reconstruction_metrics(arrays, record.occupancy[-1], acquired)
      results[(planner, seed)] = dict(views=record.views, iou=float(metrics.iou[0]),
                                      chamfer_mm=float(metrics.chamfer_mm[0]))
      print(f"{planner:10s} seed {seed}: views {list(record.views)}  IoU "
            f"{float(metrics.iou[0]):.3f}  CD {float(metrics.chamfer_mm[0]):.2f} mm")
    print(f"{planner:10s} compile {timings['compile_s']:.1f} s, generator "
          f"{timings['generator_s']:.2f} s, planning {timings['plan_s']:.2f} s")
  return results


if __name__ == "__main__":
  main()
