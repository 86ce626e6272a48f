"""Single objects with the scene centre estimated from the initial view instead of given.

The candidates of the single-object setting sit on a cube grid centred on the
object's true centre and look at it. A real system knows only what its first
view shows. Here, per test mesh and seed:

1. the seed's initial view is drawn on the true-centre scene (the rule of
   ``matisse evaluate``);
2. the centre is estimated as the centroid of the true surface samples that
   view observes (what a depth camera's first frame gives; it leans towards
   the camera);
3. the scene is rebuilt with the camera grid centred on the estimate and every
   camera looking at it (``object_scene(target=...)``; the generator's cube
   stays on the object), and every planner runs from the same initial view
   index at the fixed budget with the stand-in's tuned lam and alpha.

It writes an ``evaluate`` JSON (``benchmarks/results/estimated_centre_object_fixed.json``,
``matisse report`` reads it) and prints the estimate's error and, per planner,
the paired difference estimated minus given against
``benchmarks/results/test_object_fixed.json`` (same meshes, seeds and
configuration; intervals resample meshes).

Run: ``python -m benchmarks.estimated_centre [--seeds 0,1,2]``.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from benchmarks._common import RESULTS_DIR, report
from matisse_jax.app import evaluation, result_format
from matisse_jax.app.report import paired_difference
from matisse_jax.sim import precompute
from matisse_jax.sim.scene import SINGLE_OBJECT_TEST_SET, object_scene
from matisse_jax.sim.sweep import initial_view

PLANNERS = ("matisse-g", "random", "random-walk", "occupancy-f", "occupancy-rh", "coverage-f")
GIVEN = RESULTS_DIR / "test_object_fixed.json"


def estimated_centre(arrays, view: int) -> np.ndarray:
  """[3] the centroid of the true surface samples candidate ``view`` observes (one object)."""
  seen = np.asarray(arrays.observed)[view, 0]
  if not seen.any():
    raise ValueError(f"view {view} observes no surface sample")
  return np.asarray(arrays.samples)[0][seen].mean(axis=0)


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--seeds", default="0,1,2")
  parser.add_argument("--meshes", type=int, default=None, help="the first M test meshes")
  parser.add_argument("--json", default=str(RESULTS_DIR / "estimated_centre_object_fixed.json"))
  args = parser.parse_args(argv)
  seeds = evaluation.parse_seeds(args.seeds)
  given = json.loads(GIVEN.read_text())
  overrides = given["config"]
  runs, errors = [], []
  for mesh in SINGLE_OBJECT_TEST_SET[:args.meshes]:
    truth = object_scene(mesh)
    arrays = precompute(truth, progress=False)
    for seed in seeds:
      centre = estimated_centre(arrays, initial_view(arrays, seed))
      errors.append(1000.0 * float(np.linalg.norm(centre - np.asarray(truth.target))))
      spec = evaluation.SceneSpec(mesh, lambda centre=centre, mesh=mesh:
                                  object_scene(mesh, target=centre))
      payload = evaluation.evaluate([spec], PLANNERS, [seed], overrides=overrides,
                                    progress=False)
      runs += payload["runs"]
    print(f"{mesh}: centre error {np.mean(errors[-len(seeds):]):.1f} mm", flush=True)
  records = [report("estimated_centre.error_mm.mean", float(np.mean(errors)), "mm"),
             report("estimated_centre.error_mm.max", float(np.max(errors)), "mm")]
  base = {(r["planner"], r["scene"], r["seed"]): r["metrics"] for r in given["runs"]}
  for planner in PLANNERS:
    mine = [r for r in runs if r["planner"] == planner]
    for metric in ("chamfer_mm", "iou"):
      diff = paired_difference([r["metrics"][metric] for r in mine],
                               [base[planner, r["scene"], r["seed"]][metric] for r in mine],
                               groups=[r["scene"] for r in mine])
      records.append(report(f"estimated_centre.{planner}.{metric}.estimated_minus_given",
                            diff["mean"], "mm" if metric == "chamfer_mm" else "",
                            low=round(diff["low"], 4), high=round(diff["high"], 4)))
  result = dict(**result_format.result_header(PLANNERS), setting="object", split="test",
                initial_views="uniform", centre="estimated from the initial view",
                planners=list(PLANNERS), seeds=seeds, budget=5, tau_occ=0.0, config=overrides,
                generator=evaluation.STAND_IN, centre_error_mm=errors, records=records,
                runs=runs, summary=evaluation.summarize(runs))
  evaluation.write_json(args.json, result)


if __name__ == "__main__":
  main()
