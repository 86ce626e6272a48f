"""Measurements behind the fidelity points of docs/fidelity.md (where the code departs from the paper).

Run: ``python -m benchmarks.fidelity [--part centre|frozen|room-chamfer]`` (all by
default). Writes ``benchmarks/results/fidelity.json``.

* ``centre``: the tabletop setting's scene centre ``o`` of the angular pose
  distance is the true bounding-box centre of the objects; the paper takes
  the centre of the aggregated depth pointmap. For each of the 12 tabletop
  development scenes and seeds 0-2, the centre estimated from the initial
  view (the mean of the true surface samples that view observes, every
  object together), its distance to the true centre, and how much it turns
  the direction from each valid candidate to the centre (degrees), which is
  what the angular distance reads.
* ``frozen``: the object-balanced scene gain averages over the active
  objects only, so a frozen object leaves the average. Matisse-G as shipped
  against a variant whose average keeps the frozen objects (their tokens
  still count), on the 12 tabletop development scenes x seeds 0-2 with the
  geometric stand-in and termination at tau_occ = 0.1: CD and IoU with
  paired bootstrap intervals.
* ``room-chamfer``: the paper reports one-sided Chamfer distance in its room
  setting. For every run of the room JSONs (``evaluate_room*.json``) the
  reconstruction is rebuilt from the run's views (carving for the stand-in,
  the trained generator on those views for the trained runs; refined runs,
  whose poses were rendered live, are left out) and both the
  bidirectional CD (the tables' metric; checked against the JSON) and the
  one-sided CD from the true surface to the reconstruction are computed.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

import matisse_jax as mj
from benchmarks._common import RESULTS_DIR, report, write_results
from matisse_jax import planning
from matisse_jax.app import evaluation
from matisse_jax.app.report import paired_difference
from matisse_jax.scene_arrays import initial_reconstruction
from matisse_jax.sim import precompute
from matisse_jax.sim.metrics import (METRIC_NAMES, pairwise_nearest, metrics_per_view,
                                     sample_cells, surface_cells)
from matisse_jax.sim.scene import TABLETOP_DEV_SPECS, tabletop_scene
from matisse_jax.sim.sweep import initial_view

SEEDS = (0, 1, 2)
KEEP_FROZEN = "matisse-g-keep-frozen"


def _tabletop_arrays():
  for names, seed in TABLETOP_DEV_SPECS:
    scene = tabletop_scene(names, seed=seed)
    yield scene, precompute(scene, progress=False)


def centre_part(sets) -> list[dict]:
  distances, turns = [], []
  for scene, arrays in sets:
    samples = np.asarray(arrays.samples).reshape(-1, 3)
    positions = np.asarray(arrays.positions)[np.asarray(arrays.valid)]
    truth = np.asarray(arrays.target, np.float64)
    for seed in SEEDS:
      view = initial_view(arrays, seed)
      seen = np.asarray(arrays.observed[view]).reshape(-1)
      estimate = samples[seen].mean(axis=0)
      distances.append(float(np.linalg.norm(estimate - truth)))
      a = positions - truth
      b = positions - estimate
      cosine = np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
      turns.append(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))
    print(f"  {scene.object_names}: centre off by {np.mean(distances[-len(SEEDS):]) * 100:.1f} cm")
  turns = np.concatenate(turns)
  ell = float(np.rad2deg(sets[0][1].ell))
  return [report("fidelity.centre.offset", float(np.mean(distances)), "m",
                 max=float(np.max(distances)), views=len(distances)),
          report("fidelity.centre.direction_turn", float(np.mean(turns)), "deg",
                 p95=float(np.percentile(turns, 95)), max=float(np.max(turns)), ell_deg=ell)]


def _keep_frozen_gains(state, scene, config, *, max_occupied):
  """Matisse's gain with every real object in the object-balanced average, frozen or not."""
  return planning.visible_uncertainty_gains(
      scene, planning.token_occupancy(state, scene),
      planning.evidential_token_uncertainty(state, config), scene.real_objects,
      max_occupied=max_occupied)


def _final_metrics(arrays, planner, config) -> list[dict]:
  starts = jnp.asarray([initial_view(arrays, s) for s in SEEDS], jnp.int32)
  keys = jnp.stack([jax.random.PRNGKey(s) for s in SEEDS])
  result = evaluation.batched_episode(planner)(arrays, config, starts, keys)
  rows = []
  for i in range(len(SEEDS)):
    per_view = metrics_per_view(arrays, result.views[i], updated=result.updated[i])
    count = int(result.num_views[i])
    rows.append({name: float(np.asarray(per_view[name])[count - 1]) for name in METRIC_NAMES})
  return rows


def frozen_part(sets) -> list[dict]:
  if KEEP_FROZEN not in mj.PLANNERS:
    mj.register_planner(KEEP_FROZEN, mj.Planner(_keep_frozen_gains, True, "greedy",
                                                "Matisse-G, frozen objects kept in the average"))
  shipped, kept, scenes = [], [], []
  for scene, arrays in sets:
    config = evaluation.scene_config(arrays)
    shipped += _final_metrics(arrays, "matisse-g", config)
    kept += _final_metrics(arrays, KEEP_FROZEN, config)
    scenes += [scene.object_names] * len(SEEDS)
    print(f"  {scene.object_names}: CD {np.mean([r['chamfer_mm'] for r in shipped[-3:]]):.2f} "
          f"(shipped) {np.mean([r['chamfer_mm'] for r in kept[-3:]]):.2f} (kept)")
  records = []
  for name in ("chamfer_mm", "iou"):
    diff = paired_difference([r[name] for r in kept], [r[name] for r in shipped],
                             groups=scenes)  # resampled by scene
    records.append(report(f"fidelity.frozen.{name}", diff["mean"], "difference",
                          low=diff["low"], high=diff["high"], pairs=diff["pairs"],
                          shipped=float(np.mean([r[name] for r in shipped])),
                          kept=float(np.mean([r[name] for r in kept]))))
  return records


def _directed_chamfer_mm(arrays, occupancy) -> tuple[float, float]:
  """(bidirectional, true surface -> reconstruction) CD in mm of one object's [G^3] occupancy."""
  grid = arrays.grid_size
  surface = surface_cells(jnp.asarray(occupancy).reshape(1, grid, grid, grid)).reshape(-1)
  index, mask = sample_cells(surface, max_points=4096)
  ijk = jnp.stack([index // (grid * grid), (index // grid) % grid, index % grid], axis=-1)
  points = arrays.cube_origin[0] + (ijk.astype(jnp.float32) + 0.5) * arrays.cell_size[0]
  samples = arrays.samples[0]
  to_truth, to_reconstruction = pairwise_nearest(points, mask, samples,
                                                 jnp.ones(samples.shape[0], bool), 1024)
  forward = float(jnp.sum(jnp.where(mask, to_truth, 0.0)) / jnp.maximum(jnp.sum(mask), 1))
  backward = float(jnp.mean(to_reconstruction))
  return 500.0 * (forward + backward), 1000.0 * backward


def room_chamfer_part() -> list[dict]:
  from matisse_jax.app import learned  # pylint: disable=import-outside-toplevel

  records = []
  generator = None
  scenes = {spec.label: spec for spec in evaluation.scene_specs("room")}
  built, objects_of = {}, {}
  for path in sorted(RESULTS_DIR.glob("evaluate_room*.json")):
    payload = json.loads(path.read_text())
    trained = "trained" in path.stem
    if trained and generator is None:
      generator = learned.load_trained_generator()
    per_planner: dict[str, list[tuple[float, float, float]]] = {}
    for run in payload["runs"]:
      if "positions" in run:
        continue  # refined poses are rendered live: their views do not rebuild the run
      if run["scene"] not in built:
        scene = scenes[run["scene"]].build()
        built[run["scene"]] = (scene, precompute(scene, progress=False))
      scene, arrays = built[run["scene"]]
      views = run["views"]
      if trained:
        if run["scene"] not in objects_of:
          objects_of[run["scene"]] = learned.SceneGenerator(scene, generator)
        _, occupancy, _ = objects_of[run["scene"]](0, views)
      else:
        carved = initial_reconstruction(arrays)
        for v in views:
          carved = mj.carve(carved, arrays.free_bits[v])
        occupancy = carved[0]
      both, one_sided = _directed_chamfer_mm(arrays, occupancy)
      per_planner.setdefault(run["planner"], []).append(
          (both, one_sided, run["metrics"]["chamfer_mm"]))
    for planner, rows in per_planner.items():
      rows = np.asarray(rows)
      finite = np.all(np.isfinite(rows), axis=1)  # an empty reconstruction: infinite CD
      rows = rows[finite]
      records.append(report(f"fidelity.room_chamfer.{path.stem}.{planner}",
                            float(rows[:, 1].mean()), "mm", bidirectional=float(rows[:, 0].mean()),
                            json_bidirectional=float(rows[:, 2].mean()),
                            max_recompute_error=float(np.max(np.abs(rows[:, 0] - rows[:, 2]))),
                            runs=len(rows), empty_runs=int(np.sum(~finite)),
                            generator=payload["generator"]))
  return records


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--part", choices=("centre", "frozen", "room-chamfer"), action="append")
  args = parser.parse_args(argv)
  parts = args.part or ["centre", "frozen", "room-chamfer"]
  path = RESULTS_DIR / "fidelity.json"
  previous = json.loads(path.read_text())["records"] if path.exists() else []
  records = []
  if "centre" in parts or "frozen" in parts:
    sets = list(_tabletop_arrays())
    if "centre" in parts:
      records += centre_part(sets)
    if "frozen" in parts:
      records += frozen_part(sets)
  if "room-chamfer" in parts:
    records += room_chamfer_part()
  # Parts not rerun keep their previous records.
  prefixes = {f"fidelity.{p.replace('-', '_')}" for p in parts}
  kept = [r for r in previous if not any(r["name"].startswith(p) for p in prefixes)]
  write_results("fidelity", kept + records)


if __name__ == "__main__":
  main()
