"""Continuous view refinement against the discrete greedy planner, on the dev sets.

Per scene and initial view, two host-driven episodes
(:func:`matisse_jax.sim.live.run_refined_episode`, planner ``matisse-g``):
without refinement (the discrete greedy planner, rendered live; identical to
``run_episode``) and with :func:`matisse_jax.refine.refine_view` on every
chosen view. One line per figure, per setting and variant:

* mean true score ``IG_scene * w`` (hard visibility) per planned step, over
  all steps, and at the first planned step (the only step where both
  variants plan from the same state, a paired comparison);
* final Chamfer distance (mm), IoU and surface coverage (means over
  episodes and objects);
* fraction of steps whose refined pose was kept, views per episode, and
  median planning time per step (candidate scoring + refinement).

Settings: the 30 single-object development meshes (``SINGLE_OBJECT_DEV_SET``,
1 m cube, 256x256, 64^3 grid, 16^3 tokens) and, with ``--tabletop``, the
first tabletop development scenes (640x480). The initial view of seed ``s``
is drawn uniformly from the valid candidates with ``numpy`` seed ``s``. The
single-object set runs with each ``--tau-occ`` (default 0.1, the paper's
stopping rule, and 0, which always uses the whole budget of 5 views so that
both variants end with equally many views); the tabletop with the first.

Everything runs on the geometric stand-in (depth rendering, space carving,
geometric evidence); the figures say nothing about a real generator.

Run: ``python -m benchmarks.refine`` (writes ``benchmarks/results/refine.json``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks._common import report, write_results
from matisse_jax import action_spaces, planner_config, refine, sim
from matisse_jax.sim import live


def _episodes(setting, name, scene, seeds, args, taus):
  arrays = sim.precompute(scene, progress=False)
  space = action_spaces.action_space(scene)
  rows = []
  valid = np.flatnonzero(scene.valid)
  for tau, seed in ((tau, seed) for tau in taus for seed in seeds):
    config = planner_config(ell=float(arrays.ell), lam=args.lam,
                            tau_occ=tau, budget=args.budget)
    first = int(np.random.default_rng(seed).choice(valid))
    for variant, use in (("discrete", False), ("refined", True)):
      result = live.run_refined_episode(scene, arrays, config, initial_view=first, refine=use,
                                        space=space, steps=args.steps,
                                        learning_rate=args.learning_rate)
      count = result.num_views
      rows.append(dict(
          setting=f"{setting} tau_occ={tau:g}", scene=name, seed=seed, initial_view=first,
          variant=variant, num_views=count, views=result.views[:count].tolist(),
          kept=result.kept[1:count].tolist(),
          true_gains=result.true_gains[1:count].tolist(),
          discrete_gains=result.discrete_gains[1:count].tolist(),
          chamfer_mm=float(np.mean(result.metrics.chamfer_mm)),
          iou=float(np.mean(result.metrics.iou)),
          coverage=float(np.mean(result.metrics.coverage)),
          plan_seconds=result.plan_seconds[1:count].tolist()))
  return rows


def _summary(setting, rows):
  records = []
  by_variant = {v: [r for r in rows if r["variant"] == v] for v in ("discrete", "refined")}
  for variant, group in by_variant.items():
    gains = np.concatenate([r["true_gains"] for r in group if r["true_gains"]])
    first = np.array([r["true_gains"][0] for r in group if r["true_gains"]])
    plan = np.concatenate([r["plan_seconds"] for r in group if r["plan_seconds"]])
    extra = dict(setting=setting, variant=variant, episodes=len(group))
    records.append(report(f"{setting}/{variant}/true score per step", float(gains.mean()), "",
                          **extra))
    records.append(report(f"{setting}/{variant}/true score first planned step",
                          float(first.mean()), "", **extra))
    for metric, unit in (("chamfer_mm", "mm"), ("iou", ""), ("coverage", "")):
      records.append(report(f"{setting}/{variant}/final {metric}",
                            float(np.mean([r[metric] for r in group])), unit, **extra))
    records.append(report(f"{setting}/{variant}/views per episode",
                          float(np.mean([r["num_views"] for r in group])), "", **extra))
    records.append(report(f"{setting}/{variant}/plan time per step", float(np.median(plan)),
                          "s", **extra))
    if variant == "refined":
      kept = np.concatenate([r["kept"] for r in group if r["kept"]])
      records.append(report(f"{setting}/refined/kept fraction", float(kept.mean()), "",
                            **extra))
  pairs = list(zip(by_variant["discrete"], by_variant["refined"]))
  for metric, better in (("chamfer_mm", -1.0), ("coverage", 1.0), ("iou", 1.0)):
    diff = np.array([r[metric] - d[metric] for d, r in pairs])
    records.append(report(f"{setting}/refined minus discrete/final {metric}", float(diff.mean()),
                          "", setting=setting, episodes=len(pairs),
                          refined_better=int(np.sum(better * diff > 0)),
                          refined_worse=int(np.sum(better * diff < 0))))
  return records


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--objects", type=int, default=len(sim.SINGLE_OBJECT_DEV_SET),
                      help="first N single-object dev meshes")
  parser.add_argument("--seeds", default="0,1", help="initial-view seeds per scene")
  parser.add_argument("--tabletop", type=int, default=4, help="first N tabletop dev scenes")
  parser.add_argument("--tabletop-seeds", default="0")
  parser.add_argument("--steps", type=int, default=refine.DEFAULT_STEPS)
  parser.add_argument("--learning-rate", type=float, default=refine.DEFAULT_LEARNING_RATE)
  parser.add_argument("--lam", type=float, default=0.5)
  parser.add_argument("--tau-occ", default="0.1,0",
                      help="occupancy-stability thresholds (0: always the whole budget)")
  parser.add_argument("--budget", type=int, default=5)
  args = parser.parse_args(argv)
  seeds = [int(s) for s in args.seeds.split(",") if s]
  tabletop_seeds = [int(s) for s in args.tabletop_seeds.split(",") if s]
  taus = [float(t) for t in args.tau_occ.split(",") if t]

  start = time.perf_counter()
  rows = []
  for name in sim.SINGLE_OBJECT_DEV_SET[:args.objects]:
    rows += _episodes("object", name, sim.object_scene(name), seeds, args, taus)
  for names, layout in sim.TABLETOP_DEV_SPECS[:args.tabletop]:
    scene = sim.tabletop_scene(names, seed=layout)
    rows += _episodes("tabletop", "+".join(names), scene, tabletop_seeds, args, taus[:1])
  records = []
  for setting in dict.fromkeys(r["setting"] for r in rows):
    records += _summary(setting, [r for r in rows if r["setting"] == setting])
  records.append(report("total wall time", time.perf_counter() - start, "s"))
  write_results("refine", records, episodes=rows, stand_in=(
      "geometric stand-in: depth rendering, space carving, geometric evidence; "
      "not a generator"), options=vars(args))


if __name__ == "__main__":
  main()
