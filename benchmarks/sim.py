"""Simulator: scene building, rendering and precomputation per setting.

For each setting of docs/settings.md at its paper resolution (object: a
YCB object in the 1 m cube, 27 candidates at 256x256; tabletop: a
development scene, 30 candidates at 640x480; room: a YCB object in the
furnished room, 512 candidates at 640x480), one line per figure:

* scene build time (mesh loading, layout, voxelization, validity);
* rendering time per view: a full image of all geometry (Embree ray casting
  and the back-projection), median over a few valid views, and the ray
  casting throughput alone;
* precompute time: all valid candidates rendered (only where the canonical
  cubes project) and reduced to evidence, packed free-space masks and
  observed samples; also per valid view;
* the size of the SceneArrays, in total and for the three per-candidate
  fields;
* one carving step under jit (carve the chosen view, token occupancy: what
  planning needs) and one full episode step (the same and all three
  metrics), compile time and steady-state time separately.

Run: ``python -m benchmarks.sim``.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import block, report, time_compile, time_steady, write_results
from matisse_jax import sim
from matisse_jax.sim import render


def _median_seconds(fn, calls):
  samples = []
  for args in calls:
    start = time.perf_counter()
    fn(*args)
    samples.append(time.perf_counter() - start)
  return float(np.median(samples))


def _full_rays(scene, view):
  """World origins and unit directions [H * W, 3] of one candidate's pixel rays."""
  camera = scene.camera(view)
  pose = np.asarray(camera.world_from_camera, np.float64)
  local = render.pixel_rays(camera).reshape(-1, 3)
  directions = (local / np.linalg.norm(local, axis=1, keepdims=True)) @ pose[:3, :3].T
  origins = np.broadcast_to(pose[:3, 3], directions.shape)
  return (np.ascontiguousarray(origins, np.float32), np.ascontiguousarray(directions, np.float32))


@jax.jit
def _step(arrays, carved, acquired, view):
  carved = sim.carve_view(carved, arrays, view)
  acquired = acquired.at[view].set(True)
  tokens = sim.reconstruction_tokens(carved, arrays)
  return carved, tokens, sim.reconstruction_metrics(arrays, carved, acquired)


@jax.jit
def _carve_step(arrays, carved, view):
  carved = sim.carve_view(carved, arrays, view)
  return carved, sim.reconstruction_tokens(carved, arrays)


def _measure(setting: str, build, render_views: int) -> list[dict]:
  records = []
  start = time.perf_counter()
  scene = build()
  build_s = time.perf_counter() - start
  common = dict(setting=setting, objects=scene.num_objects, N=scene.num_candidates,
                valid=int(scene.valid.sum()), image=f"{scene.width}x{scene.height}",
                names=",".join(scene.object_names))
  records.append(report(f"{setting} scene build", build_s, "s", **common))

  views = np.flatnonzero(scene.valid)
  chosen = views[np.linspace(0, len(views) - 1, min(render_views, len(views))).astype(int)]
  scene.render(int(chosen[0]))  # builds the Embree scene
  full = _median_seconds(lambda v: scene.render(v), [(int(v),) for v in chosen])
  records.append(report(f"{setting} render full image per view", 1000 * full, "ms",
                        rays=scene.width * scene.height, **common))
  cast = _median_seconds(lambda o, d: scene.raycaster.cast(o, d),
                         [_full_rays(scene, int(v)) for v in chosen])
  records.append(report(f"{setting} embree first-hit throughput",
                        scene.width * scene.height / cast / 1e6, "Mrays/s",
                        note="ray casting alone, full image", **common))

  start = time.perf_counter()
  arrays = block(sim.precompute(scene))
  precompute_s = time.perf_counter() - start
  records.append(report(f"{setting} precompute", precompute_s, "s", **common))
  records.append(report(f"{setting} precompute per valid view",
                        1000 * precompute_s / max(len(views), 1), "ms",
                        note="includes one-time compilation", **common))

  sizes = arrays.field_nbytes()
  records.append(report(f"{setting} SceneArrays size", arrays.nbytes / 2 ** 20, "MiB", **common))
  for name in ("free_bits", "evidence", "observed"):
    shape = "x".join(str(d) for d in getattr(arrays, name).shape)
    records.append(report(f"{setting} SceneArrays.{name}", sizes[name] / 2 ** 20, "MiB",
                          shape=shape, dtype=str(getattr(arrays, name).dtype), **common))

  carved = sim.initial_reconstruction(arrays)
  acquired = jnp.zeros(arrays.num_candidates, bool)
  view = jnp.int32(int(views[0]))
  records.append(report(f"{setting} carve step steady",
                        1000 * time_steady(_carve_step, arrays, carved, view, repeats=10), "ms",
                        note="carve + token pooling (what planning needs)", **common))
  records.append(report(f"{setting} episode step compile",
                        time_compile(_step, arrays, carved, acquired, view), "s", **common))
  records.append(report(f"{setting} episode step steady",
                        1000 * time_steady(_step, arrays, carved, acquired, view, repeats=10),
                        "ms", note="carve + token pooling + chamfer/IoU/coverage", **common))
  return records


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--object", default="006_mustard_bottle",
                      help="YCB name or mesh path for the object and room settings")
  parser.add_argument("--tabletop", type=int, default=3,
                      help="index of the tabletop development scene (0-11)")
  parser.add_argument("--room-seed", type=int, default=0)
  parser.add_argument("--render-views", type=int, default=5,
                      help="views timed for the full-image rendering")
  args = parser.parse_args(argv)

  names, seed = sim.TABLETOP_DEV_SPECS[args.tabletop]
  settings = (
      ("object", lambda: sim.object_scene(args.object)),
      ("tabletop", lambda: sim.tabletop_scene(names, seed=seed)),
      ("room", lambda: sim.room_scene(args.object, seed=args.room_seed)),
  )
  records = []
  for setting, build in settings:
    records += _measure(setting, build, args.render_views)
  write_results("sim", records, renderer="embree (embreex), one ray per pixel centre")


if __name__ == "__main__":
  main()
