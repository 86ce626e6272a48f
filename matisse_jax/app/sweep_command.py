"""``matisse sweep``: a vectorized hyperparameter sweep in one compiled call per planner.

Reproduces the layout of the paper's alpha-sensitivity table (Table 5: one
row per alpha, columns Chamfer distance, IoU, coverage) on the development
set::

  matisse sweep --setting object --grid alpha=0.01,0.1,1,10 --json alpha.json

Every planner, grid point (the Cartesian product of the ``--grid`` axes),
scene and seed is one episode; :func:`matisse_jax.sim.sweep.sweep` runs them as
one sharded ``jit``/``vmap`` program per planner, in chunks of
``--chunk-size`` episodes, with an optional orbax checkpoint after every
chunk (``--checkpoint DIR``, ``--resume`` to continue). The seed picks the
initial view (:func:`matisse_jax.sim.sweep.initial_view`: a seeded uniform draw
among the valid candidates) and the key of the random planner
(``jax.random.PRNGKey(seed)``).

Outputs: a table on the terminal, the JSON (``runs``: one entry per planner,
configuration, scene and seed with ``config``, ``planner``, ``scene``,
``seed``, ``views`` (initial view first) and ``metrics``; ``summary``: the
mean metrics of each planner and configuration) and a PNG plot next to it
(same name, ``.png``). Both are written atomically. The numbers come from
the geometric stand-in generator (space carving and geometric evidence),
not from SAM 3D.

Bad arguments and unreadable or degenerate meshes exit with code 2 and one
message, before anything is written. Every argument (the grid values
against the planner configuration's checks, and every given mesh) is
checked before the first scene is built.

Several processes (``--coordinator HOST:PORT --num-processes N --process-id
I``, or the environment: ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
``JAX_PROCESS_ID``, SLURM, Open MPI; :mod:`matisse_jax.sim.processes`) run
the same command: each builds only the scenes of its share of the episodes
(:func:`matisse_jax.sim.sweep.process_scenes`), the results are gathered
once, and process 0 alone shows progress and writes the JSON, the table and
the PNG. When another process stops, a process exits with code 1 and one
message (or JAX's heartbeat ends it); ``--resume`` then continues from the
last checkpoint that every process completed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from matisse_jax.app import result_format
from matisse_jax.app.evaluation import STAND_IN, add_weights_argument, check_weights_argument
from matisse_jax.sim.io import atomic_write_all
from matisse_jax.episode import PLANNERS
from matisse_jax.sim import checkpoint as checkpoint_lib
from matisse_jax.sim import processes
from matisse_jax.sim import sweep as sweep_lib
from matisse_jax.sim.scene import SETTINGS

SWEEP_SETTINGS = tuple(setting for setting in SETTINGS if setting != "room")
"""The settings of :data:`matisse_jax.sim.SETTINGS` that ``matisse sweep`` builds scenes
for (object and tabletop; not the room)."""
_METRICS = (("chamfer_mm", "CD (mm)"), ("iou", "IoU"), ("coverage", "coverage"))


class UsageError(ValueError):
  """A bad argument or input: exit code 2 with one message."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
  """Adds the options of ``matisse sweep`` to ``parser``."""
  parser.add_argument("--setting", choices=SWEEP_SETTINGS, default="object",
                      help="object: one mesh per scene; tabletop: each --mesh is a "
                           "comma-separated group of YCB names (default: the 12 development "
                           "scenes)")
  parser.add_argument("--mesh", action="append", default=None, metavar="NAME_OR_PATH",
                      help="a YCB name or mesh path (repeat; default: the 30 single-object "
                           "development objects)")
  parser.add_argument("--grid", action="append", default=None, metavar="NAME=V1,V2,...",
                      help=f"values of one swept parameter, one of {', '.join(sweep_lib.SWEPT)} "
                           "(repeat for a Cartesian product)")
  parser.add_argument("--planners", default="matisse-g",
                      help=f"comma-separated planners from {', '.join(PLANNERS)}")
  parser.add_argument("--seeds", default="0", help="comma-separated non-negative seeds")
  parser.add_argument("--generator", choices=("geometric", "trained"), default="geometric",
                      help="geometric stand-in (default; one compiled program per planner), "
                           "or the trained generator in the loop (torch; episodes in "
                           "lockstep, --chunk-size at a time, each process with its own "
                           "generator)")
  add_weights_argument(parser)
  parser.add_argument("--json", required=True, metavar="OUT", help="output JSON (PNG beside it)")
  parser.add_argument("--checkpoint", default=None, metavar="DIR",
                      help="save the sweep state after every chunk (orbax)")
  parser.add_argument("--resume", action="store_true",
                      help="continue from the last complete checkpoint in --checkpoint")
  parser.add_argument("--keep", type=int, default=2, help="checkpoints kept")
  parser.add_argument("--chunk-size", type=int, default=sweep_lib.DEFAULT_CHUNK_SIZE,
                      help="episodes per compiled call")
  parser.add_argument("--compile-cache", default=None, metavar="DIR",
                      help=f"persistent compilation cache (default ${sweep_lib.CACHE_ENV} or "
                           f"{sweep_lib.DEFAULT_CACHE_DIR})")
  parser.add_argument("--no-compile-cache", action="store_true",
                      help="do not use the persistent compilation cache")
  parser.add_argument("--budget", type=int, default=5, help="views per episode")
  parser.add_argument("--horizon", type=int, default=4, help="receding-horizon depth L")
  parser.add_argument("--resolution", type=int, default=None,
                      help="image width (height = width, 3/4 of it on the tabletop); "
                           "default 256 (object) or 640 (tabletop)")
  parser.add_argument("--grid-size", type=int, default=64, help="occupancy grid G")
  parser.add_argument("--token-grid", type=int, default=16, help="token grid T (Q = T^3)")
  parser.add_argument("--samples", type=int, default=4096, help="true surface samples")
  parser.add_argument("--exact-buffer", action="store_true",
                      help="always size the depth buffer for every token (bit-identical to "
                           "run_episode); default: max_occupied='auto', a smaller buffer with "
                           "an exact fallback (see matisse_jax.sim.sweep.sweep)")
  parser.add_argument("--no-progress", action="store_true", help="no progress bars")
  group = parser.add_argument_group(
      "several processes", "the same command in every process; default: the process group "
      "of the environment (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID; "
      "SLURM; Open MPI), else one process")
  group.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                     help="address of process 0's coordinator")
  group.add_argument("--num-processes", type=int, default=None, metavar="N",
                     help="number of processes")
  group.add_argument("--process-id", type=int, default=None, metavar="I",
                     help="this process, in [0, N)")
  group.add_argument("--heartbeat-timeout", type=int,
                     default=processes.DEFAULT_HEARTBEAT_TIMEOUT, metavar="SECONDS",
                     help="a process that hears nothing from another for this long stops "
                          "(JAX's heartbeat; default %(default)s)")


def _parse_grid(items) -> dict[str, list[float]]:
  grid = {}
  for item in items or ():
    name, sep, text = item.partition("=")
    name = name.strip()
    if not sep or not text.strip():
      raise UsageError(f"--grid must look like NAME=V1,V2,..., got {item!r}")
    if name not in sweep_lib.SWEPT:
      raise UsageError(f"--grid: cannot sweep {name!r}; choose from {', '.join(sweep_lib.SWEPT)}")
    if name in grid:
      raise UsageError(f"--grid: {name} is given twice")
    try:
      values = [float(v) for v in text.split(",")]
    except ValueError:
      raise UsageError(f"--grid {name}: values must be numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
      raise UsageError(f"--grid {name}: values must be finite, got {text!r}")
    grid[name] = values
  if not grid:
    raise UsageError("give at least one --grid NAME=V1,V2,...")
  return grid


def _parse_list(option: str, text: str, parse, allowed=None) -> list:
  items = [t.strip() for t in text.split(",") if t.strip()]
  if not items:
    raise UsageError(f"{option} must not be empty")
  try:
    values = [parse(t) for t in items]
  except ValueError:
    raise UsageError(f"{option}: cannot parse {text!r}") from None
  if allowed is not None:
    for value in values:
      if value not in allowed:
        raise UsageError(f"{option}: {value!r} is not one of {', '.join(allowed)}")
  if len(set(values)) != len(values):
    raise UsageError(f"{option}: {text!r} repeats a value")
  return values


def _check_args(args):
  """Checks every argument before any heavy work: nothing is built, loaded or written on a bad one.

  Returns:
    ``(grid, planners, seeds, specs)``: the parsed ``--grid``, ``--planners``
    and ``--seeds``, and the scenes to build (:func:`_scene_specs`).

  Raises:
    UsageError: naming the bad argument.
  """
  try:
    check_weights_argument(args)
  except ValueError as error:
    raise UsageError(str(error)) from None
  grid = _parse_grid(args.grid)
  planners = _parse_list("--planners", args.planners, str, PLANNERS)
  seeds = _parse_list("--seeds", args.seeds, int)
  if any(seed < 0 for seed in seeds):
    raise UsageError(f"--seeds must be non-negative, got {args.seeds!r}")
  for option, value, minimum in (("--budget", args.budget, 1), ("--horizon", args.horizon, 1),
                                 ("--chunk-size", args.chunk_size, 1), ("--keep", args.keep, 1),
                                 ("--grid-size", args.grid_size, 1),
                                 ("--token-grid", args.token_grid, 1),
                                 ("--samples", args.samples, 1)):
    if value < minimum:
      raise UsageError(f"{option} must be >= {minimum}, got {value}")
  if args.resolution is not None and args.resolution < 8:
    raise UsageError(f"--resolution must be >= 8, got {args.resolution}")
  if args.grid_size % args.token_grid:
    raise UsageError(f"--grid-size ({args.grid_size}) must be a multiple of --token-grid "
                     f"({args.token_grid})")
  if args.resume and not args.checkpoint:
    raise UsageError("--resume needs --checkpoint DIR")
  for option, directory in (("--checkpoint", args.checkpoint),
                            ("--compile-cache", None if args.no_compile_cache
                             else args.compile_cache)):
    if directory and Path(directory).exists() and not Path(directory).is_dir():
      raise UsageError(f"{option} {directory!r}: exists and is not a directory")
  out = Path(args.json)
  if out.is_dir() or not out.parent.is_dir():
    raise UsageError(f"--json {args.json!r}: must be a file in an existing directory")
  if out.suffix.lower() == ".png":
    raise UsageError(f"--json {args.json!r}: must not end with .png (the plot is written "
                     "beside it with that suffix)")
  _check_grid_values(args, grid)
  specs = _scene_specs(args)
  return grid, planners, seeds, specs


def _check_grid_values(args, grid) -> None:
  """The swept values against the planner configuration's own checks.

  :func:`~matisse_jax.sim.sweep.config_grid` on a base with the command's
  sizes checks every value as the sweep will (alpha > 0, ell > 0, lam in
  [0, 1], gamma in (0, 1], tau_occ >= 0). The base's unswept floats here are
  the defaults, so only the swept values can fail.
  """
  from matisse_jax.config import planner_config  # noqa: PLC0415

  try:
    base = planner_config(budget=args.budget, horizon=args.horizon)
    sweep_lib.config_grid(base, **grid)
  except ValueError as error:
    raise UsageError(f"--grid: {error}") from None


def _scene_specs(args) -> list[tuple[str, Callable]]:
  """``(name, build)`` of every scene; ``build()`` makes its Scene later.

  Checks the scenes without building them: the given meshes load (and are
  not degenerate), no tabletop group is empty, and no scene is given twice.
  """
  from matisse_jax import sim  # noqa: PLC0415 (heavy: trimesh, embree)

  options = dict(grid_size=args.grid_size, token_grid=args.token_grid)
  if args.setting == "object":
    meshes = args.mesh or list(sim.SINGLE_OBJECT_DEV_SET)
    width = args.resolution or 256
    specs = [(Path(m).stem if os.sep in m or "." in m else m,
              lambda m=m: sim.object_scene(m, width=width, height=width, **options))
             for m in meshes]
    given = list(args.mesh or ())
  else:
    width = args.resolution or 640
    height = max(8, width * 3 // 4)
    if args.mesh:
      groups = [tuple(n.strip() for n in m.split(",") if n.strip()) for m in args.mesh]
      if not all(groups):
        raise UsageError(f"--mesh: a tabletop group names no mesh, got {args.mesh!r}")
      layout = [(g, i) for i, g in enumerate(groups)]
    else:
      layout = list(sim.TABLETOP_DEV_SPECS)
    specs = [("+".join(Path(n).stem for n in names) + f"@{seed}",
              lambda names=names, seed=seed: sim.tabletop_scene(
                  names, seed=seed, width=width, height=height, **options))
             for names, seed in layout]
    given = list(dict.fromkeys(n for names, _ in layout for n in names)) if args.mesh else []
  names = [name for name, _ in specs]
  if len(set(names)) != len(names):
    raise UsageError("--mesh: the same scene is given twice")
  for mesh in given:
    try:
      sim.load_mesh(mesh)
    except ValueError as error:
      raise UsageError(f"--mesh {mesh!r}: {error}") from None
  return specs


def _build_scenes(specs, num_samples: int, progress, scenes=None):
  """(names, SceneArrays list) of the :func:`_scene_specs`; a degenerate scene raises
  UsageError. The Scenes are appended to ``scenes`` when it is given (a list)."""
  from matisse_jax import sim  # noqa: PLC0415 (heavy: trimesh, embree)

  names, arrays = [], []
  for name, build in progress(specs, desc="precompute scenes"):
    try:
      scene = build()
      if scenes is not None:
        scenes.append(scene)
      arrays.append(sim.precompute(scene, num_samples=num_samples, progress=False))
    except (ValueError, OSError) as error:
      raise UsageError(f"scene {name!r}: {error}") from None
    if not np.any(np.asarray(arrays[-1].valid)):
      raise UsageError(f"scene {name!r}: no valid camera position (degenerate mesh?)")
    names.append(name)
  return names, arrays


def _finite(value):
  value = float(value)
  return value if math.isfinite(value) else None


def _payload(args, names, points, grid, result, generator=STAND_IN):
  runs, summary = [], []
  metrics = {name: np.asarray(getattr(result.metrics, name)) for name, _ in _METRICS}
  for p, planner in enumerate(result.planners):
    for c, point in enumerate(points):
      for s, scene in enumerate(names):
        for k, seed in enumerate(result.seeds):
          count = int(result.num_views[p, c, s, k])
          runs.append(dict(config=point, planner=planner, scene=scene, seed=int(seed),
                           views=[int(v) for v in result.views[p, c, s, k, :count]],
                           metrics={m: _finite(metrics[m][p, c, s, k]) for m, _ in _METRICS}))
      means = {m: _finite(np.mean(metrics[m][p, c])) for m, _ in _METRICS}
      summary.append(dict(config=point, planner=planner, episodes=len(names) * len(result.seeds),
                          **means))
  return dict(**result_format.result_header(result.planners), command="sweep",
              setting=args.setting, grid=grid, planners=list(result.planners),
              seeds=list(result.seeds), scenes=names, budget=args.budget,
              generator=generator, runs=runs, summary=summary)


def format_table(payload) -> str:
  """The summary as a text table: one row per planner and configuration."""
  swept = list(payload["grid"])
  header = ["planner"] + swept + [label for _, label in _METRICS]
  rows = [[entry["planner"]] + [f"{entry['config'][n]:g}" for n in swept]
          + ["n/a" if entry[m] is None else f"{entry[m]:.4g}" for m, _ in _METRICS]
          for entry in payload["summary"]]
  widths = [max(len(str(x)) for x in column) for column in zip(header, *rows)]
  lines = ["  ".join(str(x).rjust(w) for x, w in zip(row, widths)) for row in [header] + rows]
  lines.insert(1, "  ".join("-" * w for w in widths))
  title = (f"{payload['setting']}: {len(payload['scenes'])} scenes x {len(payload['seeds'])} "
           f"seeds, budget {payload['budget']}; {payload['generator']}")
  return "\n".join([title] + lines)


def _render_plot(payload, stream) -> None:
  """Mean metrics against the configurations, one line per planner, as a PNG to ``stream``.

  Rendered with matplotlib's Agg canvas (no pyplot, no global state).
  """
  from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
  from matplotlib.figure import Figure  # noqa: PLC0415

  swept = list(payload["grid"])
  single = len(swept) == 1
  figure = Figure(figsize=(13.5, 3.8), dpi=100)
  FigureCanvasAgg(figure)
  for index, (metric, label) in enumerate(_METRICS):
    axes = figure.add_subplot(1, 3, index + 1)
    for planner in payload["planners"]:
      entries = [e for e in payload["summary"] if e["planner"] == planner]
      y = [np.nan if e[metric] is None else e[metric] for e in entries]
      if single:
        x = [e["config"][swept[0]] for e in entries]
        order = np.argsort(x)
        axes.plot(np.asarray(x)[order], np.asarray(y)[order], "o-", label=planner)
      else:
        axes.plot(range(len(entries)), y, "o-", label=planner)
    if single:
      values = np.asarray(payload["grid"][swept[0]])
      if np.all(values > 0) and values.max() >= 10 * values.min():
        axes.set_xscale("log")
      axes.set_xlabel(swept[0])
    else:
      axes.set_xlabel("configuration (" + ", ".join(swept) + ")")
    axes.set_ylabel(f"mean {label}")
    axes.grid(alpha=0.3, which="both")
    if index == 0:
      axes.legend(fontsize=8)
  figure.suptitle(f"sweep on {payload['setting']} ({len(payload['scenes'])} scenes); "
                  f"{payload['generator']}", fontsize=9)
  figure.tight_layout(rect=(0, 0, 1, 0.93))
  figure.savefig(stream, format="png")


def _write_outputs(payload, json_path: Path) -> Path:
  """Writes the PNG and the JSON atomically; on any failure neither is left behind."""
  png_path = json_path.with_suffix(".png")
  text = json.dumps(payload, indent=1, allow_nan=False) + "\n"
  atomic_write_all([(png_path, lambda stream: _render_plot(payload, stream)),
                    (json_path, lambda stream: stream.write(text.encode()))])
  return png_path


def run(args) -> int:
  """Runs ``matisse sweep`` from parsed arguments; returns the exit code (2: bad input).

  In a group of several processes, a process whose peer stopped prints one
  message and ends at once with code 1 (``os._exit``: JAX's shutdown would
  wait for the lost process).
  """
  try:
    return _run(args)
  except UsageError as error:
    print(f"matisse sweep: error: {error}", file=sys.stderr)
    return 2
  except processes.ProcessGroupError as error:
    print(f"matisse sweep: error: {error}; the checkpoint keeps the last chunk that every "
          "process saved: start every process again with --resume", file=sys.stderr)
    import jax  # noqa: PLC0415

    if jax.distributed.is_initialized():
      sys.stdout.flush()
      sys.stderr.flush()
      os._exit(1)
    return 1


def _join_group(args) -> tuple[int, int]:
  """Joins the process group of the arguments or the environment: ``(process, count)``."""
  if args.heartbeat_timeout < 1:
    raise UsageError(f"--heartbeat-timeout must be >= 1, got {args.heartbeat_timeout}")
  try:
    group = processes.process_group(args.coordinator, args.num_processes, args.process_id)
  except ValueError as error:
    raise UsageError(str(error)) from None
  if group is None:
    return 0, 1
  processes.initialize(group, heartbeat_timeout=args.heartbeat_timeout)
  return group.process_id, group.num_processes


def _run(args) -> int:
  process, count = _join_group(args)  # before any JAX computation
  grid, planners, seeds, specs = _check_args(args)
  from tqdm import tqdm  # noqa: PLC0415

  from matisse_jax.config import planner_config  # noqa: PLC0415

  quiet = args.no_progress or process != 0

  def progress(items, desc):
    return tqdm(items, desc=desc, disable=quiet, file=sys.stderr)

  num_configs = math.prod(len(values) for values in grid.values())
  if args.generator != "geometric":
    try:
      sweep_lib.process_episodes(num_configs, len(specs), len(seeds), count, process)
    except ValueError as error:
      raise UsageError(str(error)) from None
    return _run_with_generator(args, grid, planners, seeds, specs, process, count, progress)
  try:
    own = sweep_lib.process_scenes(num_configs, len(specs), len(seeds), count, process)
    if args.resume:  # before the scenes are built
      checkpoint_lib.check_process_count(args.checkpoint)
  except ValueError as error:
    raise UsageError(str(error)) from None
  if not args.no_compile_cache:
    sweep_lib.enable_compilation_cache(args.compile_cache)
  names = [name for name, _ in specs]
  _, built = _build_scenes([specs[s] for s in own], args.samples, progress)
  arrays = [None] * len(specs)
  for s, scene in zip(own, built):
    arrays[s] = scene
  try:
    base = planner_config(ell=float(built[0].ell), budget=args.budget,
                          horizon=args.horizon)
    configs, points = sweep_lib.config_grid(base, **grid)
  except ValueError as error:
    raise UsageError(f"--grid: {error}") from None
  episodes = len(planners) * len(sweep_lib.process_episodes(num_configs, len(specs), len(seeds),
                                                            count, process))
  desc = "episodes" if count == 1 else f"episodes of process {process} (of {count})"
  bar = tqdm(total=episodes, desc=desc, disable=quiet, file=sys.stderr)
  try:
    result = sweep_lib.sweep(arrays, configs, planners=planners, seeds=seeds,
                             chunk_size=args.chunk_size, checkpoint_dir=args.checkpoint,
                             resume=args.resume, max_to_keep=args.keep, progress=bar.update,
                             scene_names=names,
                             max_occupied=None if args.exact_buffer else "auto")
  except ValueError as error:
    raise UsageError(str(error)) from None
  finally:
    bar.close()
  if process != 0:
    return 0
  payload = _payload(args, names, points, grid, result)
  json_path = Path(args.json)
  png_path = _write_outputs(payload, json_path)
  print(format_table(payload))
  print(f"wrote {json_path} and {png_path}")
  return 0


def _run_with_generator(args, grid, planners, seeds, specs, process, count, progress) -> int:
  """The sweep with the trained generator in the loop (:func:`matisse_jax.app.learned.play`).

  Every process plays the episodes :func:`~matisse_jax.sim.sweep.process_episodes`
  gives it (contiguous scene blocks, as the stand-in's sweep), with its own
  generator, in chunks of ``--chunk-size`` episodes in lockstep; with
  ``--checkpoint DIR`` each finished chunk is journaled there
  (:mod:`matisse_jax.app.journal`, one journal per process) and ``--resume``
  skips the journaled chunks. Process 0 gathers every process's runs and
  writes the outputs.
  """
  import bridges  # noqa: PLC0415
  import jax  # noqa: PLC0415
  from tqdm import tqdm  # noqa: PLC0415

  from matisse_jax.app import learned  # noqa: PLC0415
  from matisse_jax.app.journal import Journal, JournalError  # noqa: PLC0415
  from matisse_jax.config import planner_config  # noqa: PLC0415

  try:
    generator = learned.load_trained_generator(args.weights)
  except ValueError as error:
    raise UsageError(str(error)) from None
  if (args.grid_size, args.token_grid) != (generator.grid_size, generator.token_grid):
    raise UsageError(f"--grid-size {args.grid_size} and --token-grid {args.token_grid} must be "
                     f"the generator's ({generator.grid_size} and {generator.token_grid})")
  num_configs = math.prod(len(values) for values in grid.values())
  mine = sweep_lib.process_episodes(num_configs, len(specs), len(seeds), count, process)
  config_of, scene_of, seed_of = np.unravel_index(mine, (num_configs, len(specs), len(seeds)))
  own = sorted(set(int(s) for s in scene_of))
  names = [name for name, _ in specs]
  manifest = getattr(generator, "manifest", {}) or {}
  journal = None
  if args.checkpoint:
    fingerprint = dict(setting=args.setting, scenes=names, grid=grid, planners=planners,
                       seeds=seeds, budget=args.budget, horizon=args.horizon,
                       chunk_size=args.chunk_size, samples=args.samples,
                       resolution=args.resolution, generator=manifest.get("name"),
                       weights=manifest.get("checksum"), processes=count)
    try:
      journal = Journal(Path(args.checkpoint) / f"generator-journal-{process}.jsonl",
                        fingerprint, resume=args.resume)
      journal.start()
    except JournalError as error:
      raise UsageError(str(error)) from None
  scenes: list = []
  _, built = _build_scenes([specs[s] for s in own], args.samples, progress, scenes)
  local = {s: i for i, s in enumerate(own)}
  try:
    base = planner_config(ell=float(built[0].ell), budget=args.budget, horizon=args.horizon)
    configs, points = sweep_lib.config_grid(base, **grid)
  except ValueError as error:
    raise UsageError(f"--grid: {error}") from None
  starts = {s: {seed: sweep_lib.initial_view(built[local[s]], seed) for seed in seeds}
            for s in own}
  stacked = learned.stack_scenes(built)
  cache = bridges.EncodingCache()
  size = min(args.chunk_size, len(mine))
  desc = "episodes" if count == 1 else f"episodes of process {process} (of {count})"
  runs = []
  with tqdm(total=len(planners) * len(mine), desc=desc, disable=args.no_progress or process,
            file=sys.stderr) as bar:
    for planner in planners:
      for c, start in enumerate(range(0, len(mine), size)):
        part = range(start, min(start + size, len(mine)))
        chunk = f"{planner}/{c}"
        rows = None if journal is None else journal.get(chunk)
        if rows is None:
          episodes = [bridges.Episode(
              scene=local[int(scene_of[e])], config=int(config_of[e]),
              first=starts[int(scene_of[e])][seeds[seed_of[e]]],
              key=jax.random.PRNGKey(seeds[seed_of[e]]),
              label=(f"scene {names[scene_of[e]]}, planner {planner}, config "
                     f"{points[config_of[e]]}, seed {seeds[seed_of[e]]}")) for e in part]
          try:
            records, _ = learned.play(scenes, built, generator, configs, episodes,
                                      planner=planner, batch=size, cache=cache,
                                      on_done=lambda *_: bar.update(1))
          except bridges.GeneratorOutputError as error:
            raise UsageError(str(error)) from None
          rows = []
          for e, episode, record in zip(part, episodes, records):
            per_view = learned.episode_metrics(stacked, episode.scene, record, args.budget)
            rows.append(dict(planner=planner, config=int(config_of[e]),
                             scene=int(scene_of[e]), seed=int(seeds[seed_of[e]]),
                             views=list(record.views),
                             metrics={m: values[-1] for m, values in per_view.items()}))
          if journal is not None:
            journal.append(chunk, rows)
        else:
          bar.update(len(rows))
        runs.extend(rows)
  gathered = [row for rows in processes.allgather_json(runs) for row in rows]
  if process != 0:
    return 0
  result = _generator_result(gathered, planners, seeds, num_configs, len(specs), args.budget)
  payload = _payload(args, names, points, grid, result,
                     generator=learned.generator_label(generator, names))
  json_path = Path(args.json)
  png_path = _write_outputs(payload, json_path)
  if journal is not None:
    journal.finish()
  print(format_table(payload))
  print(f"wrote {json_path} and {png_path}")
  return 0


class _GeneratorResult:
  """The fields of :func:`~matisse_jax.sim.sweep.sweep`'s result that the outputs read."""

  def __init__(self, planners, seeds, views, num_views, metrics):
    self.planners, self.seeds = tuple(planners), tuple(seeds)
    self.views, self.num_views = views, num_views
    self.metrics = type("Metrics", (), metrics)


def _generator_result(runs, planners, seeds, num_configs, num_scenes, budget):
  shape = (len(planners), num_configs, num_scenes, len(seeds))
  views = np.full(shape + (budget,), -1, np.int32)
  num_views = np.zeros(shape, np.int32)
  metrics = {name: np.full(shape, np.nan) for name, _ in _METRICS}
  for run in runs:
    index = (planners.index(run["planner"]), run["config"], run["scene"],
             seeds.index(run["seed"]))
    views[index][:len(run["views"])] = run["views"]
    num_views[index] = len(run["views"])
    for name, _ in _METRICS:
      metrics[name][index] = run["metrics"][name]
  return _GeneratorResult(planners, seeds, views, num_views, metrics)


def main(argv=None) -> int:
  """``python -m matisse_jax.app.sweep_command ...`` (the same as ``matisse sweep ...``)."""
  parser = argparse.ArgumentParser(prog="matisse sweep", description=__doc__.split("\n")[0])
  add_arguments(parser)
  try:
    args = parser.parse_args(argv)
  except SystemExit as exit_:
    return int(exit_.code or 0)
  return run(args)


if __name__ == "__main__":
  sys.exit(main())
