"""The trained generator against space carving, its evidence, and its cost.

Run: ``python -m benchmarks.generator_quality [--quick]``. Writes
``benchmarks/results/generator_quality.json`` and, under
``benchmarks/results/generator_fields/``, PNGs of the evidence and
uncertainty fields of a few meshes after 1, 2 and 3 views.

* **Quality.** For every mesh and seed, a fixed random order of the valid
  candidates of the single-object setting (27 positions of the 1 m cube,
  256 x 256); after the first k in {1, 2, 3, 5, 8} views, the IoU of the
  64^3 occupancy and the Chamfer distance (mm) of the generator's decoded
  occupancy and of space carving of the same views (the stand-in's
  reconstruction), against the truth. On the 30 single-object dev meshes
  and on procedural solids of a seed stream that neither training nor its
  validation used. Per mesh, and the worst mesh.
* **Evidence.** Per view, the point-biserial correlation over the occupied
  tokens between the generator's evidence and the token's geometric
  visibility from that view (:func:`matisse_jax.visible_tokens` of the true
  token occupancy), and the AUC of the evidence for visible against hidden
  tokens.
* **Cost.** One forward for 5 views, broken down into its parts, steady
  state (median of 20), and a planning step's share.

Every number here comes from the trained generator ``learned-small``
(:mod:`bridges.learned`) or from carving; nothing from SAM 3D Objects.
"""

from __future__ import annotations

import argparse
import time

import jax.numpy as jnp
import numpy as np
import torch

import bridges
import matisse_jax as mj
from benchmarks._common import RESULTS_DIR, write_results
from matisse_jax import sim
from matisse_jax.sim import shapes
from matisse_jax.app import learned
from matisse_jax.sim.metrics import frames_metrics, reconstruction_metrics

VIEW_COUNTS = (1, 2, 3, 5, 8)
PROCEDURAL_SEED = 2_000_003  # neither training (0) nor its validation (1_000_003)
FIELD_MESHES = ("013_apple", "048_hammer", "065-a_cups")


def _view_order(arrays, seed: int) -> np.ndarray:
  valid = np.flatnonzero(np.asarray(arrays.valid))
  return np.random.default_rng(seed).permutation(valid)


def _auc(scores: np.ndarray, labels: np.ndarray) -> float:
  positive, negative = scores[labels], scores[~labels]
  if not len(positive) or not len(negative):
    return float("nan")
  ranks = np.argsort(np.argsort(np.concatenate([positive, negative]))) + 1.0
  return float((ranks[:len(positive)].sum() - len(positive) * (len(positive) + 1) / 2)
               / (len(positive) * len(negative)))


def mesh_quality(scene, generator, seeds) -> dict:
  """Generator and carving metrics per view count, and the evidence statistics."""
  arrays = sim.precompute(scene, progress=False)
  render_view = learned.view_renderer(scene)
  rendered = {}
  rows = {k: dict(generator_iou=[], carving_iou=[], generator_cd=[], carving_cd=[])
              for k in VIEW_COUNTS}
  correlations, aucs = [], []
  token_occupied = scene.objects[0].occupied_tokens
  for seed in seeds:
    order = _view_order(arrays, seed)
    for view in order[:max(VIEW_COUNTS)]:
      if int(view) not in rendered:
        rendered[int(view)] = render_view(int(view))
    for k in VIEW_COUNTS:
      views = order[:k]
      output = generator(learned.view_batch(scene, [rendered[int(v)] for v in views], views))
      prediction = output.occupancy_logits.numpy().reshape(1, -1) > 0
      acquired = np.zeros(arrays.num_candidates, bool)
      acquired[views] = True
      metrics = reconstruction_metrics(arrays, prediction, acquired)
      frames = jnp.asarray(views, jnp.int32)
      carve_cd, carve_iou, _ = frames_metrics(arrays, frames)
      rows[k]["generator_iou"].append(float(metrics.iou[0]))
      rows[k]["generator_cd"].append(float(metrics.chamfer_mm[0]))
      rows[k]["carving_iou"].append(float(carve_iou))
      rows[k]["carving_cd"].append(float(carve_cd))
      if k == max(VIEW_COUNTS):
        evidence = output.evidence.numpy()
        for row, view in enumerate(views):
          visible = np.asarray(mj.visible_tokens(
              scene.camera(int(view)), scene.objects[0].token_centers, token_occupied,
              token_size=scene.objects[0].token_size))
          scores, labels = evidence[row][token_occupied], visible[token_occupied]
          if labels.any() and (~labels).any():
            correlations.append(float(np.corrcoef(scores, labels.astype(float))[0, 1]))
            aucs.append(_auc(scores, labels))
  return dict(per_views={str(k): {name: float(np.mean(v)) for name, v in row.items()}
                         for k, row in rows.items()},
              evidence_visibility_correlation=float(np.mean(correlations)),
              evidence_visibility_auc=float(np.mean(aucs)))


def _summary(per_mesh: dict) -> dict:
  summary = {}
  for k in VIEW_COUNTS:
    key = str(k)
    gains = {name: m["per_views"][key]["generator_iou"] - m["per_views"][key]["carving_iou"]
             for name, m in per_mesh.items()}
    worst = min(gains, key=gains.get)
    summary[key] = dict(
        generator_iou=float(np.mean([m["per_views"][key]["generator_iou"]
                                     for m in per_mesh.values()])),
        carving_iou=float(np.mean([m["per_views"][key]["carving_iou"]
                                   for m in per_mesh.values()])),
        generator_cd=float(np.mean([m["per_views"][key]["generator_cd"]
                                    for m in per_mesh.values()])),
        carving_cd=float(np.mean([m["per_views"][key]["carving_cd"]
                                  for m in per_mesh.values()])),
        iou_gain=float(np.mean(list(gains.values()))), worst_mesh=worst,
        worst_iou_gain=float(gains[worst]))
  summary["evidence_visibility_correlation"] = float(np.mean(
      [m["evidence_visibility_correlation"] for m in per_mesh.values()]))
  summary["evidence_visibility_auc"] = float(np.mean(
      [m["evidence_visibility_auc"] for m in per_mesh.values()]))
  return summary


def forward_breakdown(generator, scene, repeats: int = 20) -> dict:
  """Median milliseconds of the parts of one forward for 5 views."""
  render_view = learned.view_renderer(scene)
  views = _view_order(sim.precompute(scene, progress=False), 0)[:5]
  batch = learned.view_batch(scene, [render_view(int(v)) for v in views], views)
  parts = dict(
      condition_tokens=lambda: generator.condition_tokens(batch),
      query_tokens=lambda: generator.query_tokens(batch),
      attention_and_mlp=lambda: generator.features(batch),
      forward=lambda: generator(batch))
  hidden, _ = generator.features(batch)
  parts["decoder"] = lambda: generator.decode(hidden, batch)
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
  # attention_and_mlp includes the token construction; report it alone too.
  result["attention_and_mlp_only_ms"] = (result["attention_and_mlp_ms"]
                                         - result["condition_tokens_ms"]
                                         - result["query_tokens_ms"])
  return result


def plot_fields(generator, scene, name: str, path) -> None:
  """Evidence (per view) and uncertainty of the occupied tokens after 1, 2 and 3 views."""
  import matplotlib  # pylint: disable=import-outside-toplevel
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=import-outside-toplevel

  arrays = sim.precompute(scene, progress=False)
  order = _view_order(arrays, 0)[:3]
  centers = scene.objects[0].token_centers
  truth = scene.objects[0].occupied_tokens
  figure = plt.figure(figsize=(13, 8.5))
  for column, k in enumerate((1, 2, 3)):
    evidence, uncertainty, occupied, _ = learned.generator_fields(scene, generator, order[:k])
    shown = occupied & truth
    for row, (values, label, cmap) in enumerate((
        (evidence[-1], f"evidence of view {k}", "viridis"),
        (uncertainty, f"uncertainty after {k} views", "magma"))):
      axes = figure.add_subplot(2, 3, row * 3 + column + 1, projection="3d")
      points = centers[shown]
      image = axes.scatter(points[:, 0], points[:, 1], points[:, 2], c=values[shown], s=6,
                           cmap=cmap, vmin=0.0, vmax=1.0 if row else None)
      # The latest camera's direction, drawn from the cube's edge (the camera is far away).
      middle, half = centers.mean(axis=0), 0.5 * np.ptp(centers, axis=0).max()
      direction = np.asarray(scene.positions)[order[k - 1]] - middle
      tip = middle + 1.4 * half * direction / np.linalg.norm(direction)
      axes.plot(*np.stack([middle + 0.9 * half * direction / np.linalg.norm(direction), tip]).T,
                color="red", linewidth=2)
      axes.scatter(*tip, c="red", s=30, marker="^")
      for set_limits, low, high in zip((axes.set_xlim, axes.set_ylim, axes.set_zlim),
                                       middle - 1.5 * half, middle + 1.5 * half):
        set_limits(low, high)
      axes.set_title(label, fontsize=9)
      figure.colorbar(image, ax=axes, shrink=0.6)
  figure.suptitle(f"{name}: trained generator 'learned-small' (not SAM 3D Objects); "
                  "occupied true tokens the generator predicts; red: towards the latest camera",
                  fontsize=9)
  figure.tight_layout()
  figure.savefig(path, dpi=90)
  plt.close(figure)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--quick", action="store_true", help="3 meshes, 3 procedural, 1 seed")
  parser.add_argument("--seeds", type=int, default=2)
  parser.add_argument("--procedural", type=int, default=12)
  parser.add_argument("--fields-only", action="store_true", help="only the field plots")
  parser.add_argument("--forward-only", action="store_true",
                      help="only the forward breakdown (generator_forward.json)")
  args = parser.parse_args(argv)
  torch.set_num_threads(max(torch.get_num_threads(), 1))
  generator = bridges.load_generator()
  fields = RESULTS_DIR / "generator_fields"
  if args.fields_only:
    fields.mkdir(parents=True, exist_ok=True)
    for name in FIELD_MESHES:
      plot_fields(generator, sim.object_scene(name), name, fields / f"{name}.png")
    return 0
  if args.forward_only:
    forward = forward_breakdown(generator, sim.object_scene("006_mustard_bottle"))
    for name, value in forward.items():
      print(f"forward (5 views): {name} {value:.1f}")
    write_results("generator_forward", [], generator=learned.generator_label(generator),
                  threads=torch.get_num_threads(), forward=forward)
    return 0
  seeds = list(range(1 if args.quick else args.seeds))
  meshes = sim.SINGLE_OBJECT_DEV_SET[:3] if args.quick else sim.SINGLE_OBJECT_DEV_SET
  count = 3 if args.quick else args.procedural
  start = time.perf_counter()
  dev = {name: mesh_quality(sim.object_scene(name), generator, seeds) for name in meshes}
  procedural = {}
  for index in range(count):
    rng = np.random.default_rng([PROCEDURAL_SEED, index])
    mesh, description = shapes.procedural_mesh(rng, size=rng.uniform(0.06, 0.3))
    procedural[f"{index}:{description}"] = mesh_quality(sim.object_scene(mesh), generator, seeds)
  results = dict(generator=learned.generator_label(generator), seeds=seeds,
                 dev_meshes=dict(summary=_summary(dev), per_mesh=dev),
                 procedural=dict(summary=_summary(procedural), per_mesh=procedural),
                 forward=forward_breakdown(generator, sim.object_scene("006_mustard_bottle")),
                 seconds=time.perf_counter() - start)
  for label, block in (("dev meshes", results["dev_meshes"]),
                       ("held-out procedural", results["procedural"])):
    summary = block["summary"]
    for k in VIEW_COUNTS:
      row = summary[str(k)]
      print(f"{label}, {k} views: IoU generator {row['generator_iou']:.3f} carving "
            f"{row['carving_iou']:.3f} (gain {row['iou_gain']:+.3f}, worst "
            f"{row['worst_mesh']} {row['worst_iou_gain']:+.3f}); CD generator "
            f"{row['generator_cd']:.2f} mm carving {row['carving_cd']:.2f} mm")
    print(f"{label}: evidence vs visibility correlation "
          f"{summary['evidence_visibility_correlation']:.3f}, AUC "
          f"{summary['evidence_visibility_auc']:.3f}")
  for name, value in results["forward"].items():
    print(f"forward (5 views): {name} {value:.1f}")
  fields.mkdir(parents=True, exist_ok=True)
  for name in FIELD_MESHES if not args.quick else FIELD_MESHES[:1]:
    plot_fields(generator, sim.object_scene(name), name, fields / f"{name}.png")
  write_results("generator_quality" + ("_quick" if args.quick else ""), [], **results)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
