"""The trained generators against space carving, their evidence, and their cost.

Run: ``python -m benchmarks.generator_quality [--quick] [--generators learned-small,...]``.
Writes ``benchmarks/results/generator_quality.json`` (``_quick`` with
``--quick``) and, under ``benchmarks/results/generator_fields/``, PNGs of the
evidence and uncertainty fields of a few meshes after 1, 2 and 3 views, the
generators side by side.

* **Quality.** For every mesh and view order (seeds 0 and 1: two fixed random
  orders of the valid candidates of the single-object setting, 27 positions
  of the 1 m cube, 256 x 256), after the first k in {1, 2, 3, 5, 8} views,
  the IoU of the 64^3 occupancy and the Chamfer distance (mm) of each
  generator's decoded occupancy and of space carving of the same views (the
  stand-in's reconstruction), against the truth. On the 30 single-object dev
  meshes and on procedural solids of a seed stream that neither training nor
  its validation used. Per mesh, and the worst mesh.
* **Evidence** (:mod:`benchmarks._evidence_metrics`), after 1, 2 and 3 views
  of the same orders, among the surface tokens (occupied, with an empty face
  neighbour), with visibility labels from the exact rendering of the true
  token cubes by the scene's cameras (:mod:`benchmarks._exact_render`, not
  the planner's visibility kernel): the per-view AUC of the evidence for
  visible against hidden tokens, and the AUC of the accumulated evidence for
  tokens seen by some taken view against tokens seen by none, with every
  view's evidence re-read from the call on all views so far (``recomputed``,
  what ``matisse_jax.app.learned`` does) and frozen when its view was taken
  (``frozen``).
* **Cost.** One forward for 5 views (median of 20), with its per-view
  (``encode_views``) and cross-view (``decode_views``) parts.

Every number here comes from the trained generators (:mod:`bridges.learned`,
:mod:`bridges.grounded`) or from carving; nothing from SAM 3D Objects.
"""

from __future__ import annotations

import argparse
import time

import jax.numpy as jnp
import numpy as np
import torch

import bridges
from benchmarks._common import RESULTS_DIR, write_results
from benchmarks._evidence_metrics import (exact_visibility, mean_statistics, surface_tokens,
                                          view_set_statistics)
from matisse_jax import sim
from matisse_jax.sim import shapes
from matisse_jax.app import learned
from matisse_jax.sim.metrics import frames_metrics, reconstruction_metrics

VIEW_COUNTS = (1, 2, 3, 5, 8)
EVIDENCE_COUNTS = (1, 2, 3)
GENERATORS = ("learned-small", "learned-grounded")
PROCEDURAL_SEED = 2_000_003  # neither training (0) nor its validation (1_000_003)
FIELD_MESHES = ("013_apple", "048_hammer", "065-a_cups")


def _view_order(arrays, seed: int) -> np.ndarray:
  valid = np.flatnonzero(np.asarray(arrays.valid))
  return np.random.default_rng(seed).permutation(valid)


def _cameras(scene, views) -> list:
  return [(np.asarray(c.intrinsics, np.float64), np.asarray(c.world_from_camera, np.float64),
           c.width, c.height) for c in (scene.camera(int(v)) for v in views)]


def mesh_quality(scene, generators: dict, seeds, view_counts=VIEW_COUNTS) -> dict:
  """Carving and every generator's metrics per view count, and their evidence statistics.

  Returns:
    ``carving``: per view count, IoU and CD (mm), means over the orders;
    ``generators``: per generator, ``per_views`` (IoU, CD) and ``evidence``
    (:func:`benchmarks._evidence_metrics.view_set_statistics`, mean over
    the orders).
  """
  arrays = sim.precompute(scene, progress=False)
  render_view = learned.view_renderer(scene)
  obj = scene.objects[0]
  occupied = np.asarray(obj.occupied_tokens)
  surface = surface_tokens(np.asarray(obj.token_occupancy))
  centers = np.asarray(obj.token_centers, np.float64)
  rendered = {}
  carving = {k: dict(iou=[], cd=[]) for k in view_counts}
  rows = {name: {k: dict(iou=[], cd=[]) for k in view_counts} for name in generators}
  evidence_rows = {name: [] for name in generators}
  for seed in seeds:
    order = _view_order(arrays, seed)
    for view in order[:max(view_counts)]:
      if int(view) not in rendered:
        rendered[int(view)] = render_view(int(view))
    evidence_views = order[:max(EVIDENCE_COUNTS)]
    visible = exact_visibility(centers, occupied, float(obj.token_size),
                               _cameras(scene, evidence_views))
    for k in view_counts:
      carve_cd, carve_iou, _ = frames_metrics(arrays, jnp.asarray(order[:k], jnp.int32))
      carving[k]["iou"].append(float(carve_iou))
      carving[k]["cd"].append(float(carve_cd))
    for name, generator in generators.items():
      evidence = []
      for k in view_counts:
        views = order[:k]
        output = generator(learned.view_batch(scene, [rendered[int(v)] for v in views], views))
        prediction = output.occupancy_logits.numpy().reshape(1, -1) > 0
        acquired = np.zeros(arrays.num_candidates, bool)
        acquired[views] = True
        metrics = reconstruction_metrics(arrays, prediction, acquired)
        rows[name][k]["iou"].append(float(metrics.iou[0]))
        rows[name][k]["cd"].append(float(metrics.chamfer_mm[0]))
        if k in EVIDENCE_COUNTS:
          evidence.append(output.evidence.numpy())
      evidence_rows[name].append(view_set_statistics(evidence, visible, surface))
  mean = lambda row: {key: float(np.mean(values)) for key, values in row.items()}
  return dict(carving={str(k): mean(row) for k, row in carving.items()},
              surface_tokens=int(surface.sum()),
              generators={name: dict(per_views={str(k): mean(row) for k, row in rows[name].items()},
                                     evidence=mean_statistics(evidence_rows[name]))
                          for name in generators})


def _summary(per_mesh: dict, name: str, view_counts=VIEW_COUNTS) -> dict:
  """Means over the meshes of generator ``name``'s figures, gains over carving, worst mesh."""
  summary = {}
  for k in map(str, view_counts):
    gains = {mesh: m["generators"][name]["per_views"][k]["iou"] - m["carving"][k]["iou"]
             for mesh, m in per_mesh.items()}
    worst = min(gains, key=gains.get)
    over = lambda get: float(np.mean([get(m) for m in per_mesh.values()]))  # noqa: E731
    summary[k] = dict(
        generator_iou=over(lambda m: m["generators"][name]["per_views"][k]["iou"]),  # noqa: B023
        carving_iou=over(lambda m: m["carving"][k]["iou"]),  # noqa: B023
        generator_cd=over(lambda m: m["generators"][name]["per_views"][k]["cd"]),  # noqa: B023
        carving_cd=over(lambda m: m["carving"][k]["cd"]),  # noqa: B023
        iou_gain=float(np.mean(list(gains.values()))), worst_mesh=worst,
        worst_iou_gain=float(gains[worst]))
  evidence = [m["generators"][name]["evidence"] for m in per_mesh.values()]
  summary["evidence"] = mean_statistics(evidence)
  return summary


def forward_breakdown(generator, scene, repeats: int = 20) -> dict:
  """Median milliseconds of one forward for 5 views, of its per-view part
  (``encode_views``) and of its cross-view part (``decode_views``)."""
  render_view = learned.view_renderer(scene)
  views = _view_order(sim.precompute(scene, progress=False), 0)[:5]
  batch = learned.view_batch(scene, [render_view(int(v)) for v in views], views)
  encoded = {name: value[None] for name, value in generator.encode_views(batch).items()}
  parts = dict(forward=lambda: generator(batch),
               encode_views=lambda: generator.encode_views(batch),
               decode_views=lambda: generator.decode_views(encoded))
  result = {}
  with torch.no_grad():
    for name, fn in parts.items():
      fn()
      samples = []
      for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
      result[name + "_ms"] = 1000 * float(np.median(samples))
  return result


def plot_fields(generators: dict, scene, name: str, path) -> None:
  """Evidence of the latest view and uncertainty of the occupied tokens after 1, 2 and 3
  views, one pair of rows per generator (side by side for comparison)."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  arrays = sim.precompute(scene, progress=False)
  order = _view_order(arrays, 0)[:3]
  centers = scene.objects[0].token_centers
  truth = scene.objects[0].occupied_tokens
  rows = 2 * len(generators)
  figure = plt.figure(figsize=(13, 4.3 * rows))
  for block, (label, generator) in enumerate(generators.items()):
    for column, k in enumerate((1, 2, 3)):
      evidence, uncertainty, occupied, _ = learned.generator_fields(scene, generator, order[:k])
      shown = occupied & truth
      for row, (values, title, cmap) in enumerate((
          (evidence[-1], f"{label}: evidence of view {k}", "viridis"),
          (uncertainty, f"{label}: uncertainty after {k} views", "magma"))):
        axes = figure.add_subplot(rows, 3, (2 * block + row) * 3 + column + 1, projection="3d")
        points = centers[shown]
        image = axes.scatter(points[:, 0], points[:, 1], points[:, 2], c=values[shown], s=6,
                             cmap=cmap, vmin=0.0, vmax=1.0 if row else None)
        # The latest camera's direction, drawn from the cube's edge (the camera is far away).
        middle, half = centers.mean(axis=0), 0.5 * np.ptp(centers, axis=0).max()
        direction = np.asarray(scene.positions)[order[k - 1]] - middle
        unit = direction / np.linalg.norm(direction)
        axes.plot(*np.stack([middle + 0.9 * half * unit, middle + 1.4 * half * unit]).T,
                  color="red", linewidth=2)
        axes.scatter(*(middle + 1.4 * half * unit), c="red", s=30, marker="^")
        for set_limits, low, high in zip((axes.set_xlim, axes.set_ylim, axes.set_zlim),
                                         middle - 1.5 * half, middle + 1.5 * half):
          set_limits(low, high)
        axes.set_title(title, fontsize=9)
        figure.colorbar(image, ax=axes, shrink=0.6)
  figure.suptitle(f"{name}: trained generators {', '.join(generators)} (not SAM 3D Objects); "
                  "occupied true tokens each generator predicts; red: towards the latest "
                  "camera", fontsize=9)
  figure.tight_layout()
  figure.savefig(path, dpi=80)
  plt.close(figure)


def _print_summary(label: str, name: str, summary: dict, view_counts) -> None:
  for k in map(str, view_counts):
    row = summary[k]
    print(f"{label}, {name}, {k} views: IoU {row['generator_iou']:.3f} carving "
          f"{row['carving_iou']:.3f} (gain {row['iou_gain']:+.3f}, worst {row['worst_mesh']} "
          f"{row['worst_iou_gain']:+.3f}); CD {row['generator_cd']:.2f} mm carving "
          f"{row['carving_cd']:.2f} mm")
  for k, row in summary["evidence"].items():
    print(f"{label}, {name}, {k} views: per-view AUC {row['per_view_auc']:.3f}, accumulated "
          f"AUC {row['accumulated_auc']:.3f} (frozen {row['accumulated_auc_frozen']:.3f})")


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--quick", action="store_true",
                      help="6 dev meshes, 3 procedural solids, 1 to 3 views, one field plot")
  parser.add_argument("--seeds", type=int, default=2, help="view orders per mesh")
  parser.add_argument("--procedural", type=int, default=12)
  parser.add_argument("--generators", default=",".join(GENERATORS),
                      help="comma-separated shipped weights")
  parser.add_argument("--view-counts", default=None,
                      help="comma-separated view counts of the quality figures (default "
                           "1,2,3,5,8; --quick: 1,2,3); the evidence is always at 1, 2, 3")
  parser.add_argument("--fields-only", action="store_true", help="only the field plots")
  parser.add_argument("--forward-only", action="store_true",
                      help="only the forward timings (generator_forward.json)")
  args = parser.parse_args(argv)
  torch.set_num_threads(max(torch.get_num_threads(), 1))
  generators = {name: bridges.load_generator(name) for name in args.generators.split(",")}
  fields = RESULTS_DIR / "generator_fields"
  if args.fields_only:
    fields.mkdir(parents=True, exist_ok=True)
    for name in FIELD_MESHES:
      plot_fields(generators, sim.object_scene(name), name, fields / f"{name}.png")
    return 0
  forward_scene = sim.object_scene("006_mustard_bottle")
  if args.forward_only:
    forward = {name: forward_breakdown(g, forward_scene) for name, g in generators.items()}
    for name, parts in forward.items():
      print(f"{name}, forward (5 views): " + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()))
    write_results("generator_forward", [], generators={
        name: learned.generator_label(g) for name, g in generators.items()},
                  threads=torch.get_num_threads(), forward=forward)
    return 0
  seeds = list(range(args.seeds))
  meshes = sim.SINGLE_OBJECT_DEV_SET[:6] if args.quick else sim.SINGLE_OBJECT_DEV_SET
  count = 3 if args.quick else args.procedural
  view_counts = EVIDENCE_COUNTS if args.quick else VIEW_COUNTS
  if args.view_counts:
    view_counts = tuple(sorted(set(int(k) for k in args.view_counts.split(","))
                               | set(EVIDENCE_COUNTS)))
  start = time.perf_counter()
  dev = {name: mesh_quality(sim.object_scene(name), generators, seeds, view_counts)
         for name in meshes}
  procedural = {}
  for index in range(count):
    rng = np.random.default_rng([PROCEDURAL_SEED, index])
    mesh, description = shapes.procedural_mesh(rng, size=rng.uniform(0.06, 0.3))
    procedural[f"{index}:{description}"] = mesh_quality(sim.object_scene(mesh), generators,
                                                        seeds, view_counts)
  results = dict(generators={name: learned.generator_label(g) for name, g in generators.items()},
                 seeds=seeds, view_counts=list(view_counts),
                 dev_meshes=dict(summary={name: _summary(dev, name, view_counts)
                                          for name in generators}, per_mesh=dev),
                 procedural=dict(summary={name: _summary(procedural, name, view_counts)
                                          for name in generators}, per_mesh=procedural),
                 forward={name: forward_breakdown(g, forward_scene)
                          for name, g in generators.items()},
                 seconds=time.perf_counter() - start)
  for label, block in (("dev meshes", results["dev_meshes"]),
                       ("held-out procedural", results["procedural"])):
    for name, summary in block["summary"].items():
      _print_summary(label, name, summary, view_counts)
  for name, parts in results["forward"].items():
    print(f"{name}, forward (5 views): " + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()))
  fields.mkdir(parents=True, exist_ok=True)
  for name in FIELD_MESHES if not args.quick else FIELD_MESHES[:1]:
    suffix = "_quick" if args.quick else ""
    plot_fields(generators, sim.object_scene(name), name, fields / f"{name}{suffix}.png")
  write_results("generator_quality" + ("_quick" if args.quick else ""), [], **results)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
