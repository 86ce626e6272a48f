"""The ``matisse`` command.

* ``matisse demo``: every planner on one YCB object and one tabletop scene
  with the geometric stand-in generator; a table per scene and PNG plots and
  GLB scenes under ``./matisse-out/``. ``--generator trained`` runs the
  planners on the object with the trained generator in the loop
  (:mod:`matisse_jax.app.learned`), ``--generator torch-reference`` the
  torch-in-the-loop demo of ``bridges``, ``--generator sam3d --checkpoint DIR``
  the same loop with SAM 3D Objects' SS stage (``bridges.SAM3DGenerator``;
  exit code 2 naming what is missing without the code, the weights or a
  GPU). These need the ``torch`` extra; only these choices load torch. ``evaluate`` and ``keyframes`` take ``--generator
  trained`` too.
* ``matisse evaluate``: planners x scenes x seeds -> a JSON of runs and a
  per-planner summary.
* ``matisse keyframes``: Matisse-G keyframe selection against Stream3D's
  sequential memory on a spiral of posed frames.
* ``matisse sweep``: a vectorized hyperparameter sweep (one compiled call).
* ``matisse report``: rewrites the docs' result tables from the JSON of
  ``evaluate`` (:mod:`matisse_jax.app.report`), with paired bootstrap
  intervals against Matisse-G.

Bad arguments and unreadable or degenerate meshes exit with code 2 and one
message; output files are written atomically, so a failed run leaves none.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from matisse_jax.app import demo as demo_lib
from matisse_jax.app import evaluation
from matisse_jax.app import result_format
from matisse_jax.app import robot
from matisse_jax.app import sweep_command
from matisse_jax.app.journal import Journal

GENERATORS = ("geometric", "torch-reference", "trained", "sam3d")
EVALUATION_GENERATORS = ("geometric", "trained")
REPORT_DOCS = ("README.md", "docs/results.md", "docs/keyframes.md", "docs/robot.md")
"""The files whose result tables ``matisse report`` regenerates by default."""


def _add_demo(commands) -> None:
  demo = commands.add_parser("demo", help="every planner on one object and one tabletop scene")
  demo.add_argument("--generator", choices=GENERATORS, default="geometric",
                    help="where the evidence comes from (default: the geometric stand-in)")
  demo_lib.add_arguments(demo)
  evaluation.add_weights_argument(demo)
  demo.add_argument("--logits", action="store_true",
                    help="torch-reference only: the generator returns raw attention logits "
                         "and the evidence is computed in JAX")
  demo.add_argument("--checkpoint", default=None, metavar="DIR",
                    help="sam3d only: SAM 3D Objects' checkpoint directory (pipeline.yaml "
                         "and the weights)")
  demo.add_argument("--device", default="cuda",
                    help="sam3d only: torch device (default cuda; SAM 3D needs a large GPU)")


def _add_evaluate(commands) -> None:
  evaluate = commands.add_parser("evaluate", help="planners x scenes x seeds to a JSON")
  evaluate.add_argument("--setting", choices=evaluation.SETTINGS + (robot.SETTING,),
                        default="object",
                        help="robot: many objects reconstructed group by group, grouping on "
                             "and off (docs/robot.md)")
  evaluate.add_argument("--generator", choices=EVALUATION_GENERATORS, default="geometric",
                        help="geometric stand-in (default), or the trained generator in the "
                             "loop (every setting; needs the torch extra)")
  evaluation.add_weights_argument(evaluate)
  evaluate.add_argument("--mesh", action="append", default=None, metavar="NAME_OR_PATH",
                        help="YCB name or mesh path (repeat; default: the setting's "
                             "development set)")
  evaluate.add_argument("--objects-per-scene", type=int, default=None, metavar="K",
                        help="tabletop: meshes drawn per scene (default 3)")
  evaluate.add_argument("--scenes", type=int, default=None, metavar="S",
                        help="without --mesh: the first S development scenes of the "
                             "setting; tabletop, room and robot with --mesh: S scenes "
                             "(layout seeds 0..S-1) drawn from the meshes (default 1)")
  evaluate.add_argument("--split", choices=evaluation.SPLITS, default="dev",
                        help="without --mesh: the development scenes (default) or the test "
                             "scenes of the setting (docs/settings.md; object, tabletop, room)")
  evaluate.add_argument("--initial-views", choices=evaluation.INITIAL_VIEW_RULES, default="uniform",
                        help="how each seed draws the first view: among all valid candidates "
                             "(default) or among those that see every object (object, "
                             "tabletop, room)")
  evaluate.add_argument("--planners", default="all", help="comma-separated planners, or all")
  evaluate.add_argument("--seeds", default="0", help="comma-separated seeds (initial view, "
                                                     "random draws)")
  evaluate.add_argument("--budget", type=int, default=None,
                        help="views per episode (default 5; robot: 19 for all groups)")
  evaluate.add_argument("--tau-occ", type=float, default=None, metavar="TAU",
                        help="termination threshold (default 0.1; 0: termination off, every "
                             "episode spends the whole budget)")
  evaluate.add_argument("--alpha", type=float, default=None,
                        help="evidence prior strength (default 1)")
  evaluate.add_argument("--lam", type=float, default=None,
                        help="exploration strength in [0, 1] (default 0.75)")
  evaluate.add_argument("--batch", type=int, default=None, metavar="E",
                        help="trained generator: episodes that advance together in lockstep, "
                             "one batched generator call and one compiled planning step per "
                             "step (default 32; 1 plays them one by one, with the same views)")
  evaluate.add_argument("--resume", action="store_true",
                        help="trained generator: continue the run recorded in OUT.journal "
                             "(every finished chunk of --batch episodes is journaled; the "
                             "same arguments, --batch included, are required)")
  evaluate.add_argument("--json", required=True, metavar="OUT", help="output JSON path")
  evaluate.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_keyframes(commands) -> None:
  keyframes = commands.add_parser("keyframes",
                                  help="keyframe selection on a spiral of posed frames")
  keyframes.add_argument("--mesh", required=True, metavar="NAME_OR_PATH")
  keyframes.add_argument("--generator", choices=EVALUATION_GENERATORS, default="geometric",
                         help="geometric stand-in (default), or the trained generator in the "
                              "loop (needs the torch extra)")
  evaluation.add_weights_argument(keyframes)
  keyframes.add_argument("--frames", type=int, default=96, metavar="N",
                         help="frames of the spiral (default 96)")
  keyframes.add_argument("--budget", type=int, default=None,
                         help="most keyframes Matisse-G selects (default N / 2)")
  keyframes.add_argument("--width", type=int, default=256, help="image width (default 256)")
  keyframes.add_argument("--height", type=int, default=256, help="image height (default 256)")
  keyframes.add_argument("--json", required=True, metavar="OUT", help="output JSON path")
  keyframes.add_argument("--plot", default=None, metavar="PNG",
                         help="the Chamfer-vs-views plot (default: OUT with .png)")


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog="matisse", description=__doc__.split("\n")[0])
  commands = parser.add_subparsers(dest="command", required=True)
  _add_demo(commands)
  _add_evaluate(commands)
  _add_keyframes(commands)
  sweep_command.add_arguments(commands.add_parser("sweep",
                                                  help="a vectorized hyperparameter sweep"))
  report = commands.add_parser("report", help="the docs' result tables, regenerated from JSON")
  report.add_argument("results", metavar="RESULTS_DIR",
                      help="the directory of the JSON files (e.g. benchmarks/results)")
  report.add_argument("--docs", action="append", default=None, metavar="MD",
                      help="a Markdown file with generated blocks (repeat; default "
                           f"{', '.join(REPORT_DOCS)})")
  report.add_argument("--check", action="store_true",
                      help="write nothing; exit 1 when a block is out of date")
  return parser


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  try:
    return _run(args)
  except ValueError as error:  # bad input: a clear message, no traceback
    parser.exit(2, f"matisse: error: {error}\n")


def _run_demo(args) -> int:
  if args.generator == "geometric":
    return demo_lib.run(args)
  if args.generator == "trained":
    return demo_lib.run_trained(args)
  if args.generator == "sam3d":
    return _run_sam3d_demo(args)
  try:
    torch_demo = importlib.import_module("bridges.demo")
  except ImportError as error:
    print(f"matisse: the torch-reference generator needs the torch extra "
          f"(pip install 'matisse_jax[torch]'): {error}", file=sys.stderr)
    return 2
  torch_demo.run(args)
  return 0


def _run_sam3d_demo(args) -> int:
  """The torch-in-the-loop demo with SAM 3D Objects' SS stage; exit 2 naming what is missing."""
  try:
    sam3d_generator = importlib.import_module("bridges.sam3d_generator")
    torch_demo = importlib.import_module("bridges.demo")
  except ImportError as error:
    print(f"matisse: --generator sam3d needs the torch and sam3d-code extras "
          f"(pip install 'matisse_jax[torch,sam3d-code]'): {error}", file=sys.stderr)
    return 2
  missing = sam3d_generator.sam3d_requirements(args.checkpoint, device=args.device)
  if missing:
    print(f"matisse: --generator sam3d needs {'; '.join(missing)}", file=sys.stderr)
    return 2
  generator = sam3d_generator.SAM3DGenerator(args.checkpoint, device=args.device)
  torch_demo.run(args, generator=generator,
                 label=f"SAM 3D Objects' SS stage from {args.checkpoint} on {args.device}")
  return 0


def bridges_default_batch() -> int:
  import bridges  # pylint: disable=import-outside-toplevel
  return bridges.DEFAULT_BATCH


def _run_evaluate(args) -> int:
  if args.setting == robot.SETTING:
    if args.split != "dev":
      raise ValueError("--split test has no robot layouts (docs/settings.md)")
    if args.initial_views != "uniform":
      raise ValueError("--initial-views applies to the object, tabletop and room settings")
    return robot.run(args)
  args.budget = 5 if args.budget is None else args.budget
  planners = evaluation.parse_planners(args.planners)
  seeds = evaluation.parse_seeds(args.seeds)
  if args.budget < 1:
    raise ValueError(f"--budget must be >= 1, got {args.budget}")
  if args.batch is not None and args.batch < 1:
    raise ValueError(f"--batch must be >= 1, got {args.batch}")
  if args.resume and args.generator != "trained":
    raise ValueError("--resume applies to --generator trained (the stand-in's evaluation "
                     "keeps no journal)")
  if args.batch is not None and args.generator != "trained":
    raise ValueError("--batch applies to --generator trained (the stand-in's episodes are "
                     "one compiled program already)")
  overrides = evaluation.config_overrides(tau_occ=args.tau_occ, alpha=args.alpha, lam=args.lam)
  specs = evaluation.scene_specs(args.setting, args.mesh, objects_per_scene=args.objects_per_scene,
                                 scenes=args.scenes, split=args.split)
  if args.generator == "trained":
    from matisse_jax.app import learned  # pylint: disable=import-outside-toplevel
    if args.planners.strip() == "all":
      planners = [p for p in planners if p != evaluation.REFINED_PLANNER]
    generator = learned.load_trained_generator(args.weights)
    batch = bridges_default_batch() if args.batch is None else args.batch
    journal = Journal(Path(str(args.json) + ".journal"), learned.evaluation_fingerprint(
        specs, planners, seeds, generator, args.budget, overrides, batch,
        initial_views=args.initial_views), resume=args.resume)
    journal.start()
    payload = learned.evaluate(specs, planners, seeds, generator=generator,
                               budget=args.budget, overrides=overrides,
                               progress=not args.no_progress, batch=batch, journal=journal,
                               initial_views=args.initial_views)
  else:
    payload = evaluation.evaluate(specs, planners, seeds, budget=args.budget,
                                  overrides=overrides, progress=not args.no_progress,
                                  initial_views=args.initial_views)
  tau_occ = overrides.get("tau_occ", evaluation.DEFAULT_TAU_OCC)
  payload = dict(**result_format.result_header(planners), setting=args.setting,
                 split=args.split, initial_views=args.initial_views, planners=planners, seeds=seeds, budget=args.budget, tau_occ=tau_occ,
                 config=overrides, **payload)
  path = evaluation.write_json(args.json, payload)
  if args.generator == "trained":
    journal.finish()
  print(evaluation.format_table(payload["summary"], title=(
      f"{args.setting}: {len(specs)} scenes x {len(seeds)} seeds, budget {args.budget}, "
      f"tau_occ {tau_occ:g}; "
      f"{payload['generator']}")))
  print(f"wrote {path}")
  return 0


def _run_keyframes(args) -> int:
  from matisse_jax import sim
  from matisse_jax.sim import keyframes  # pylint: disable=import-outside-toplevel
  from matisse_jax.app import plots  # pylint: disable=import-outside-toplevel
  from matisse_jax.sim.trajectory import trajectory_scene  # pylint: disable=import-outside-toplevel

  if args.frames < 96:
    raise ValueError(f"--frames must be >= 96 (the Stream3D protocol), got {args.frames}")
  budget = args.frames // 2 if args.budget is None else args.budget
  if not 2 <= budget <= args.frames:
    raise ValueError(f"--budget must lie in [2, {args.frames}], got {budget}")
  json_path = Path(args.json)
  plot_path = Path(args.plot) if args.plot else json_path.with_suffix(".png")
  if min(args.width, args.height) < 8:
    raise ValueError(f"--width and --height must be >= 8, got {args.width}x{args.height}")
  generator, label = None, evaluation.STAND_IN
  if args.generator == "trained":
    from matisse_jax.app import learned  # pylint: disable=import-outside-toplevel
    generator = learned.load_trained_generator(args.weights)
    label = learned.generator_label(generator)
  scene = trajectory_scene(args.mesh, num_frames=args.frames, width=args.width,
                           height=args.height)
  arrays = sim.precompute(scene)
  config = evaluation.scene_config(arrays, budget=budget)
  initial = int(next(i for i, ok in enumerate(scene.valid) if ok))
  if generator is None:
    report = keyframes.keyframe_report(arrays, config, initial_frame=initial)
  else:
    report = learned.keyframe_report(scene, arrays, generator, config, initial_frame=initial)
  payload = dict(mesh=args.mesh, frames=args.frames, budget=budget, initial_frame=initial,
                 generator=label, methods=report)
  curves = {name: (list(range(1, len(r["chamfer_mm"]) + 1)), r["chamfer_mm"])
            for name, r in report.items()}
  fits = {name: (r["fit"]["initial"], r["fit"]["plateau"], r["fit"]["scale"])
          for name, r in report.items()}
  plateau = {name: r["fit"]["views_to_plateau"] for name, r in report.items()}
  plots.plot_keyframe_curves(plot_path, curves, fits=fits, plateau_views=plateau,
                             title=f"{Path(args.mesh).stem}: {args.frames}-frame spiral",
                             note=label)
  path = evaluation.write_json(json_path, payload)
  print(f"{args.mesh}: {args.frames} spiral frames ({int(sum(scene.valid))} valid); {label}")
  print(f"{'method':<12} {'views to plateau':>16} {'stability stop':>14} {'CD at stop':>10} "
        f"{'CD plateau':>10} {'CD last':>8}")
  for name, r in report.items():
    stop = r["stop"]
    print(f"{name:<12} {r['fit']['views_to_plateau']:16d} {stop:14d} "
          f"{r['chamfer_mm'][stop - 1]:10.2f} {r['fit']['plateau']:10.2f} "
          f"{r['chamfer_mm'][-1]:8.2f}")
  print(f"wrote {path} and {plot_path}")
  return 0


def _run(args: argparse.Namespace) -> int:
  if args.command in ("demo", "evaluate", "keyframes"):
    evaluation.check_weights_argument(args)
  if args.command == "demo":
    return _run_demo(args)
  if args.command == "evaluate":
    return _run_evaluate(args)
  if args.command == "keyframes":
    return _run_keyframes(args)
  if args.command == "report":
    return _run_report(args)
  return sweep_command.run(args)


def _run_report(args) -> int:
  from matisse_jax.app import report  # pylint: disable=import-outside-toplevel
  stale = []
  for docs in args.docs or REPORT_DOCS:
    if not Path(docs).is_file():
      raise ValueError(f"--docs: no file {docs}")
    changed = report.regenerate(args.results, docs, check=args.check)
    stale += [f"{docs}: {name}" for name in changed]
    verb = "out of date" if args.check else "rewrote"
    print(f"{docs}: {verb} {len(changed)} block(s)" + (f" ({', '.join(changed)})" if changed
                                                        else ""))
  return 1 if args.check and stale else 0


if __name__ == "__main__":
  sys.exit(main())
