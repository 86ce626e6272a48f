"""The main job on the embedded default: every planner on one object and one tabletop.

``matisse demo`` builds two simulated scenes of real YCB meshes (the
single-object setting: 27 positions of the 1 m cube, 256x256; and the first
tabletop development scene: 30 positions on a 30 degree cap, 640x480),
precomputes every candidate's observation, runs every planner for one
episode from the same initial view (budget 5), prints a results table per
scene and writes, under ``--out`` (default ``./matisse-out/``):

* ``{scene}_views.png``: the chosen views around the scene, per planner;
* ``{scene}_metrics.png``: Chamfer distance, IoU and coverage per view;
* ``{scene}_uncertainty.png``: Matisse-G's evidential uncertainty field at
  the end of its episode;
* ``{scene}.glb``: the meshes and the chosen cameras' frusta;
* ``results.json``: every run (views, metrics per view, timings).

The generator is the geometric stand-in of :mod:`matisse_jax.sim` (space
carving and geometric evidence, not SAM 3D Objects): the numbers compare
planners on it and say nothing about a learned generator.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from matisse_jax import sim
from matisse_jax import planning
from matisse_jax.app import evaluation
from matisse_jax.episode import observe_precomputed

STAND_IN_NOTE = evaluation.STAND_IN


def add_arguments(parser: argparse.ArgumentParser) -> None:
  """The demo's command-line options."""
  parser.add_argument("--object", default="006_mustard_bottle",
                      help="YCB object name or mesh path of the single-object scene")
  parser.add_argument("--tabletop", type=int, default=0,
                      help="index of the tabletop development scene (0-11); -1 skips it")
  # The built-in compiled planners, fixed at import: a planner registered later (a user's,
  # or a test's) is not one the demo knows.
  compiled = [p for p in evaluation.EVALUATION_PLANNERS if p != evaluation.REFINED_PLANNER]
  parser.add_argument("--planners", default=",".join(compiled),
                      help="comma-separated planners (default: every compiled planner)")
  parser.add_argument("--budget", type=int, default=5, help="views per episode, the first included")
  parser.add_argument("--seed", type=int, default=0, help="picks the initial view")
  parser.add_argument("--out", default="matisse-out", help="output directory")


def final_uncertainty(arrays, views, config):
  """[O, Q] uncertainty and [O, Q] token occupancy after acquiring ``views`` in order."""
  state = planning.init_state(arrays, memory_depth=config.memory_depth, budget=len(views))
  for view in views:
    state = observe_precomputed(state, arrays, jnp.int32(view), tau_occ=0.0)
  uncertainty = planning.evidential_token_uncertainty(state, config)
  return np.asarray(uncertainty), np.asarray(planning.token_occupancy(state, arrays))


def _write_outputs(out: Path, label: str, scene, arrays, runs, config, *, note=STAND_IN_NOTE,
                   uncertainty=None) -> list[Path]:
  """The demo's plots and GLB of one scene; ``uncertainty``: Matisse-G's final
  ``(uncertainty [O, Q], occupied [O, Q])`` (default: replayed on the stand-in)."""
  from matisse_jax.app import plots  # pylint: disable=import-outside-toplevel
  from matisse_jax.sim import export  # pylint: disable=import-outside-toplevel

  views = {run["planner"]: run["views"] for run in runs}
  samples = np.asarray(arrays.samples).reshape(-1, 3)
  written = [
      plots.plot_views(out / f"{label}_views.png", np.asarray(arrays.positions),
                       np.asarray(arrays.valid), np.asarray(arrays.target), views,
                       surface_points=samples, title=f"{label}: chosen views", note=note),
      plots.plot_metric_per_step(
          out / f"{label}_metrics.png",
          {metric: {run["planner"]: run["metrics_per_view"][metric] for run in runs}
           for metric in evaluation.METRIC_NAMES},
          title=f"{label}: reconstruction per view", note=note),
      export.scene_glb(out / f"{label}.glb", scene, views),
  ]
  if "matisse-g" in views:
    if uncertainty is None:
      uncertainty = final_uncertainty(arrays, views["matisse-g"], config)
    values, occupied = uncertainty
    written.append(plots.plot_uncertainty(
        out / f"{label}_uncertainty.png", np.asarray(arrays.token_centers).reshape(-1, 3),
        np.asarray(occupied).reshape(-1), np.asarray(values).reshape(-1),
        title=f"{label}: Matisse-G uncertainty after {len(views['matisse-g'])} views",
        note=note))
  return written


def run(args: argparse.Namespace) -> int:
  """Runs the demo with parsed options; returns the exit code."""
  planners = evaluation.parse_planners(args.planners)
  if args.budget < 1:
    raise ValueError(f"--budget must be >= 1, got {args.budget}")
  if not -1 <= args.tabletop < len(sim.TABLETOP_DEV_SPECS):
    raise ValueError(f"--tabletop must lie in [-1, {len(sim.TABLETOP_DEV_SPECS) - 1}], "
                     f"got {args.tabletop}")
  out = Path(args.out).resolve()
  builders = [("object", lambda: sim.object_scene(args.object))]
  if args.tabletop >= 0:
    names, seed = sim.TABLETOP_DEV_SPECS[args.tabletop]
    builders.append(("tabletop", lambda: sim.tabletop_scene(names, seed=seed)))
  print(f"matisse demo: {STAND_IN_NOTE}; numbers compare planners on it, nothing more.")
  start, all_runs, written = time.perf_counter(), [], []
  for label, build in builders:
    scene = build()
    arrays = sim.precompute(scene)
    config = evaluation.scene_config(arrays, budget=args.budget)
    name = "+".join(Path(n).stem for n in scene.object_names)
    runs = []
    for planner in planners:
      for run_ in evaluation.run_planner(arrays, planner, [args.seed], config=config):
        runs.append(dict(run_, scene=f"{label}:{name}", setting=scene.setting))
    summary = evaluation.summarize(runs)
    print()
    print(evaluation.format_table(
        summary, title=f"{label} ({name}; {int(np.asarray(arrays.valid).sum())} valid of "
        f"{arrays.num_candidates} candidates, {scene.width}x{scene.height}, initial view "
        f"{runs[0]['views'][0]})"))
    for run_ in runs:
      print(f"  {run_['planner']:<16} views {run_['views']}")
    written += _write_outputs(out, label, scene, arrays, runs, config)
    all_runs += runs
  return _finish(out, written, all_runs, STAND_IN_NOTE, start)


def _finish(out: Path, written: list, runs: list, note: str, start: float) -> int:
  """Writes ``results.json`` (labelled with the generator) and lists every file written."""
  written = written + [evaluation.write_json(out / "results.json", dict(
      generator=note, runs=runs, summary=evaluation.summarize(runs)))]
  print(f"\nwrote {len(written)} files under {out} in {time.perf_counter() - start:.0f} s:")
  for path in written:
    print(f"  {path.name}")
  sys.stdout.flush()
  return 0


def run_trained(args: argparse.Namespace) -> int:
  """``matisse demo --generator trained``: every compiled planner on the object with the
  trained generator in the loop (:mod:`matisse_jax.app.learned`); same outputs, labelled."""
  from matisse_jax.app import learned  # pylint: disable=import-outside-toplevel

  planners = evaluation.parse_planners(args.planners)
  planners = [p for p in planners if p != evaluation.REFINED_PLANNER]
  if args.budget < 1:
    raise ValueError(f"--budget must be >= 1, got {args.budget}")
  generator = learned.load_trained_generator(args.weights)
  note = learned.generator_label(generator)
  out = Path(args.out).resolve()
  print(f"matisse demo: {note}; the single-object scene only.")
  start = time.perf_counter()
  scene = sim.object_scene(args.object)
  arrays = sim.precompute(scene)
  config = evaluation.scene_config(arrays, budget=args.budget)
  name = Path(scene.object_names[0]).stem
  runs, uncertainty = [], None
  for planner in planners:
    run_, result = learned.run_episode(scene, arrays, generator, config, planner=planner,
                                       seed=args.seed, return_result=True)
    runs.append(dict(run_, scene=f"object:{name}", setting=scene.setting))
    if planner == "matisse-g":
      uncertainty = (result["uncertainty"], result["token_occupancy"])
  print()
  print(evaluation.format_table(evaluation.summarize(runs), title=(
      f"object ({name}; {int(np.asarray(arrays.valid).sum())} valid of "
      f"{arrays.num_candidates} candidates, initial view {runs[0]['views'][0]})")))
  for run_ in runs:
    print(f"  {run_['planner']:<16} views {run_['views']} (stop: {run_['stop_reason']}; "
          f"generator {1000 * run_['generator_time_s']:.0f} ms per call)")
  written = _write_outputs(out, "object", scene, arrays, runs, config, note=note,
                           uncertainty=uncertainty)
  return _finish(out, written, runs, note, start)
