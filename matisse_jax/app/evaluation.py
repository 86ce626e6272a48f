"""Evaluating planners on simulated scenes: the work behind ``matisse evaluate``.

For every scene, every planner runs one compiled episode per seed (one
``vmap`` over the seeds' initial views and keys), and the reconstruction
metrics are computed after every acquired view. The seed picks the initial
view (:func:`initial_view`) and the ``random`` planner's key
(``jax.random.PRNGKey(seed)``), so every planner of a scene starts from the
same view for the same seed.

Timing: ``plan_time_s`` is the steady-state wall time of the compiled
episode batch (planning, observing, memory and carving updates) divided by
its planning steps; compilation is measured separately (``compile_s``) and
never included. For ``matisse-g+refine`` (a host loop) it is the mean wall
time of planning and refining per step, as measured by
:func:`~matisse_jax.sim.live.run_refined_episode` (its first episode on a
scene size includes compilation).

The generator is the geometric stand-in of :mod:`matisse_jax.sim` (space
carving and geometric evidence); the numbers compare planners on it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from matisse_jax import _checks
from matisse_jax.sim.io import atomic_write
from matisse_jax.config import DEFAULT_TAU_OCC
from matisse_jax.config import PlannerConfig
from matisse_jax.config import planner_config
from matisse_jax.episode import PLANNERS
from matisse_jax.episode import run_episode
from matisse_jax.scene_arrays import SceneArrays
from matisse_jax.sim.metrics import DEFAULT_MAX_POINTS
from matisse_jax.sim.metrics import METRIC_NAMES
from matisse_jax.sim.metrics import metrics_per_view
from matisse_jax.sim.precompute import precompute
from matisse_jax.sim.scene import SETTINGS
from matisse_jax.sim.scene import SINGLE_OBJECT_DEV_SET
from matisse_jax.sim.scene import SINGLE_OBJECT_TEST_SET
from matisse_jax.sim.scene import TABLETOP_DEV_SPECS
from matisse_jax.sim.scene import TABLETOP_TEST_SPECS
from matisse_jax.sim.scene import Scene
from matisse_jax.sim.scene import object_scene
from matisse_jax.sim.scene import room_scene
from matisse_jax.sim.scene import tabletop_scene
from matisse_jax.sim.sweep import INITIAL_VIEW_RULES  # pylint: disable=unused-import
from matisse_jax.sim.sweep import initial_view
from matisse_jax.sim.voxelize import load_mesh

REFINED_PLANNER = "matisse-g+refine"
EVALUATION_PLANNERS = tuple(PLANNERS) + (REFINED_PLANNER,)
"""The planners of ``matisse evaluate``: the compiled episodes of
:data:`~matisse_jax.episode.PLANNERS` and Matisse-G with continuous view
refinement (:func:`~matisse_jax.sim.live.run_refined_episode`, a host-driven
loop that renders each refined pose live)."""
STAND_IN = "geometric stand-in generator (space carving + geometric evidence), not SAM 3D Objects"
"""What generated the numbers, in every output of the ``matisse`` commands (tables, JSON,
plot captions)."""


def add_weights_argument(parser) -> None:
  """``--weights``: which trained generator ``--generator trained`` loads."""
  parser.add_argument("--weights", default=None, metavar="NAME_OR_PT",
                      help="--generator trained: the weights, a name under bridges/weights "
                           "(learned-small, the default, or learned-grounded) or a .pt path "
                           "with its .json manifest beside it")


def check_weights_argument(args) -> None:
  """Refuses ``--weights`` without ``--generator trained`` (ValueError)."""
  if getattr(args, "weights", None) is not None and args.generator != "trained":
    raise ValueError(f"--weights applies to --generator trained, not {args.generator}")


def scene_config(arrays: SceneArrays, **overrides) -> PlannerConfig:
  """The paper's configuration for a scene (with the scene's ell)."""
  options = dict(ell=float(arrays.ell))
  options.update(overrides)
  return planner_config(**options)


@functools.lru_cache(maxsize=None)
def batched_episode(planner: str) -> Callable:
  """A jitted episode vmapped over (initial view, key), one per planner."""
  def episode(arrays, config, start, key):
    return run_episode(arrays, config, initial_view=start, planner=planner, key=key)

  return jax.jit(jax.vmap(episode, in_axes=(None, None, 0, 0)))


def _timed_call(fn, *args) -> tuple[object, float, float]:
  """(result, compile seconds, steady seconds): a compiling call is timed again."""
  before = fn._cache_size()
  start = time.perf_counter()
  result = jax.block_until_ready(fn(*args))
  first = time.perf_counter() - start
  if fn._cache_size() == before:
    return result, 0.0, first
  start = time.perf_counter()
  result = jax.block_until_ready(fn(*args))
  steady = time.perf_counter() - start
  return result, max(first - steady, 0.0), steady


def run_planner(arrays: SceneArrays, planner: str, seeds: Sequence[int], *,
                config: PlannerConfig | None = None, scene: Scene | None = None,
                max_points: int = DEFAULT_MAX_POINTS,
                initial_views: str = "uniform") -> list[dict]:
  """Runs one planner on one scene for every seed (one compiled, vmapped call).

  Args:
    arrays: the scene's :class:`~matisse_jax.sim.SceneArrays`.
    planner: one of :data:`EVALUATION_PLANNERS`.
    seeds: non-negative ints; each picks the initial view and the key.
    config: the :class:`~matisse_jax.PlannerConfig` (default
      :func:`scene_config`).
    scene: the :class:`~matisse_jax.sim.Scene` of ``arrays``, needed by
      ``"matisse-g+refine"`` (it renders the refined poses live).
    max_points: reconstruction points per object for the metrics.
    initial_views: the rule of :func:`~matisse_jax.sim.sweep.initial_view`.

  Returns:
    One dict per seed: ``planner``, ``seed``, ``views`` (candidate indices,
    the initial view first), ``metrics`` (final object-mean ``chamfer_mm``,
    ``iou``, ``coverage``), ``metrics_per_view`` (lists per metric, one
    entry per acquired view), ``plan_time_s`` (steady seconds per planning
    step) and ``compile_s`` (seconds spent compiling in this call, 0 when
    the program was cached).
  """
  _checks.check_choice("planner", planner, EVALUATION_PLANNERS)
  seeds = [_checks.check_static_int("seeds", s, minimum=0) for s in seeds]
  if not seeds:
    raise ValueError("seeds must not be empty")
  config = scene_config(arrays) if config is None else config
  if planner == REFINED_PLANNER:
    if scene is None:
      raise ValueError(f"planner {REFINED_PLANNER!r} needs the scene (it renders live)")
    return [_refined_run(scene, arrays, config, seed, initial_views) for seed in seeds]
  starts = jnp.asarray([initial_view(arrays, s, rule=initial_views) for s in seeds], jnp.int32)
  keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
  fn = batched_episode(planner)
  result, compile_s, steady = _timed_call(fn, arrays, config, starts, keys)
  steps = max(len(seeds) * (config.budget - 1), 1)
  runs = []
  for i, seed in enumerate(seeds):
    views = np.asarray(result.views[i])
    per_view = metrics_per_view(arrays, views, updated=result.updated[i],
                                max_points=max_points)
    count = int(result.num_views[i])
    per_view = {name: [float(v) for v in np.asarray(values)[:count]]
                for name, values in per_view.items()}
    runs.append(dict(planner=planner, seed=seed, views=[int(v) for v in views[:count]],
                     metrics={name: values[-1] for name, values in per_view.items()},
                     metrics_per_view=per_view, plan_time_s=steady / steps,
                     compile_s=compile_s if i == 0 else 0.0))
  return runs


def _refined_run(scene, arrays, config, seed, initial_views="uniform") -> dict:
  """One ``matisse-g+refine`` episode as a run record."""
  from matisse_jax.sim import live  # pylint: disable=import-outside-toplevel

  start = time.perf_counter()
  episode = live.run_refined_episode(scene, arrays, config,
                                     initial_view=initial_view(arrays, seed, rule=initial_views))
  total = time.perf_counter() - start
  count = int(episode.num_views)
  final = {name: float(np.mean(getattr(episode.metrics, name))) for name in METRIC_NAMES}
  per_view = {name: [float(v) for v in np.mean(np.asarray(
      getattr(episode.metrics_per_view, name))[:count], axis=-1)] for name in METRIC_NAMES}
  plan = np.asarray(episode.plan_seconds)[1:count]
  return dict(planner=REFINED_PLANNER, seed=seed,
              views=[int(v) for v in np.asarray(episode.views)[:count]],
              positions=np.asarray(episode.positions)[:count].round(5).tolist(),
              kept=[bool(k) for k in np.asarray(episode.kept)[:count]],
              metrics=final, metrics_per_view=per_view,
              plan_time_s=float(np.mean(plan)) if plan.size else 0.0,
              episode_s=total, compile_s=0.0)


def summarize(runs: Sequence[dict], *, key: str = "planner") -> dict[str, dict[str, float]]:
  """Per ``key`` value (in first-seen order), the mean of each metric and of ``plan_time_s``.

  A metric is summarized when every run of the group records it; the mask IoU
  is averaged over the runs that had a held-out view (NaN otherwise).
  """
  groups: dict[str, list[dict]] = {}
  for run in runs:
    groups.setdefault(run[key], []).append(run)
  summary = {}
  for name, members in groups.items():
    row = {metric: float((np.nanmean if metric == "mask_iou" else np.mean)(
        [m["metrics"][metric] for m in members]))
           for metric in METRIC_NAMES if all(metric in m["metrics"] for m in members)}
    row["plan_time_s"] = float(np.mean([m["plan_time_s"] for m in members]))
    row["runs"] = len(members)
    summary[name] = row
  return summary


def format_table(summary: dict[str, dict[str, float]], *, title: str = "") -> str:
  """A plain-text table: rows are planners, columns CD (mm), IoU, coverage, time per step."""
  lines = [title] if title else []
  lines.append(f"{'planner':<16} {'CD mm':>8} {'IoU':>7} {'coverage':>9} {'ms/step':>9} "
               f"{'runs':>5}")
  for name, row in summary.items():
    lines.append(f"{name:<16} {row['chamfer_mm']:8.2f} {row['iou']:7.3f} "
                 f"{row['coverage']:9.3f} {1000 * row['plan_time_s']:9.2f} {row['runs']:5d}")
  return "\n".join(lines)


def parse_planners(text: str) -> list[str]:
  """Planner names from a comma-separated list (``"all"``: every planner)."""
  if text.strip() == "all":
    return list(EVALUATION_PLANNERS)
  names = [name.strip() for name in text.split(",") if name.strip()]
  if not names:
    raise ValueError("--planners must name at least one planner")
  for name in names:
    if name not in EVALUATION_PLANNERS:
      raise ValueError(f"--planners: unknown planner {name!r} (choose from "
                       f"{', '.join(EVALUATION_PLANNERS)})")
  if len(set(names)) != len(names):
    raise ValueError(f"--planners names a planner twice: {text!r}")
  return names


def parse_seeds(text: str) -> list[int]:
  """Non-negative integer seeds from a comma-separated list."""
  try:
    seeds = [int(seed) for seed in text.split(",") if seed.strip()]
  except ValueError:
    raise ValueError(f"--seeds must be comma-separated integers, got {text!r}") from None
  if not seeds or min(seeds) < 0:
    raise ValueError(f"--seeds must be non-negative integers, got {text!r}")
  if len(set(seeds)) != len(seeds):
    raise ValueError(f"--seeds names a seed twice: {text!r}")
  return seeds


def write_json(path, payload) -> Path:
  """Writes ``payload`` as JSON atomically (a temporary file, then a rename)."""
  path = Path(path)
  if path.is_dir():
    raise ValueError(f"the JSON output {str(path)!r} is a directory")
  text = json.dumps(payload, indent=1, allow_nan=True) + "\n"
  return atomic_write(path, lambda stream: stream.write(text.encode()))


ROOM_DEV_SCENES = (("006_mustard_bottle", 0), ("025_mug", 1), ("035_power_drill", 2),
                   ("003_cracker_box", 3), ("021_bleach_cleanser", 4), ("024_bowl", 5),
                   ("010_potted_meat_can", 6), ("019_pitcher_base", 7))
"""The room development scenes: (YCB object, layout seed)."""

ROOM_TEST_SCENES = (("072-c_toy_airplane", 100), ("072-d_toy_airplane", 101),
                    ("072-b_toy_airplane", 102), ("056_tennis_ball", 103),
                    ("058_golf_ball", 104), ("032_knife", 105))
"""The room test scenes: (test object, layout seed), 6 test objects drawn
once after the tabletop test scenes with the same generator (docs/settings.md)."""

SPLITS = ("dev", "test")
"""``matisse evaluate --split``: the development scenes, or the test scenes."""


@dataclasses.dataclass(frozen=True)
class SceneSpec:
  """A named scene to evaluate, built on demand (``build()`` returns a :class:`~matisse_jax.sim.Scene`)."""

  label: str
  build: Callable[[], Scene]


def _stem(name) -> str:
  return Path(str(name)).stem


def scene_specs(setting: str, meshes: Sequence[str] | None = None, *,
                objects_per_scene: int | None = None, scenes: int | None = None,
                split: str = "dev") -> list[SceneSpec]:
  """The scenes of ``matisse evaluate`` (meshes are loaded and checked here).

  * ``object``: one scene per mesh (default: the 30 single-object
    development meshes; ``scenes``: the first that many of them).
  * ``tabletop``: without meshes, the 12 development scenes (``scenes``: the
    first that many); with meshes, ``scenes`` (default 1) scenes, scene ``s``
    drawing ``objects_per_scene`` distinct meshes with
    ``numpy.random.default_rng(s)`` and layout seed ``s``.
  * ``room``: without meshes, :data:`ROOM_DEV_SCENES` (``scenes``: the first
    that many); with meshes, each mesh in ``scenes`` (default 1) rooms (layout
    seeds ``0 .. scenes - 1``).

  ``split="test"`` takes the test scenes instead of the development ones
  where no meshes are given: :data:`~matisse_jax.sim.scene.SINGLE_OBJECT_TEST_SET`,
  :data:`~matisse_jax.sim.scene.TABLETOP_TEST_SPECS`, :data:`ROOM_TEST_SCENES`.

  Raises:
    ValueError: for an unknown setting or split, a bad count (``scenes``
      above the scenes the split has, or with ``object`` meshes, which are
      one scene each), a split with meshes, or a mesh that cannot be read or
      is degenerate.
  """
  _checks.check_choice("--setting", setting, SETTINGS)
  _checks.check_choice("--split", split, SPLITS)
  if meshes and split != "dev":
    raise ValueError("--split selects the built-in scenes; it does not apply with --mesh")
  if scenes is not None:
    scenes = _checks.check_static_int("--scenes", scenes, minimum=1)
  meshes = list(meshes) if meshes else None
  for mesh in meshes or ():
    load_mesh(mesh)  # fails early, before any work, on a bad mesh
  if meshes is None:
    dev = {("object", "dev"): SINGLE_OBJECT_DEV_SET, ("room", "dev"): ROOM_DEV_SCENES,
           ("tabletop", "dev"): TABLETOP_DEV_SPECS,
           ("object", "test"): SINGLE_OBJECT_TEST_SET, ("room", "test"): ROOM_TEST_SCENES,
           ("tabletop", "test"): TABLETOP_TEST_SPECS}[setting, split]
    if scenes is not None and scenes > len(dev):
      kind = "development" if split == "dev" else "test"
      raise ValueError(f"--scenes ({scenes}) exceeds the {len(dev)} {setting} {kind} scenes")
    dev = list(dev)[:scenes]
  elif setting == "object" and scenes is not None:
    raise ValueError("--scenes does not apply to --setting object with --mesh (one scene "
                     "per mesh)")
  if setting == "object":
    return [SceneSpec(_stem(m), functools.partial(object_scene, m)) for m in (meshes or dev)]
  count_of_scenes = 1 if scenes is None else scenes
  if setting == "room":
    pairs = dev if meshes is None else [(m, s) for m in meshes for s in range(count_of_scenes)]
    return [SceneSpec(f"room{s}:{_stem(m)}", functools.partial(room_scene, m, seed=s))
            for m, s in pairs]
  if meshes is None:
    return [SceneSpec(f"tabletop{s}:" + "+".join(names),
                      functools.partial(tabletop_scene, names, seed=s))
            for names, s in dev]
  count = min(3, len(meshes)) if objects_per_scene is None else objects_per_scene
  count = _checks.check_static_int("objects_per_scene", count, minimum=1)
  if count > len(meshes):
    raise ValueError(f"--objects-per-scene ({count}) exceeds the {len(meshes)} meshes given")
  specs = []
  for s in range(count_of_scenes):
    chosen = sorted(np.random.default_rng(s).choice(len(meshes), count, replace=False))
    names = tuple(meshes[i] for i in chosen)
    specs.append(SceneSpec(f"tabletop{s}:" + "+".join(_stem(n) for n in names),
                           functools.partial(tabletop_scene, names, seed=s)))
  return specs


def config_overrides(*, tau_occ: float | None = None, alpha: float | None = None,
                     lam: float | None = None) -> dict:
  """The planner_config fields given (not None), checked, for :func:`scene_config`.

  ``tau_occ = 0`` turns termination off: an object freezes when its
  occupancy change is below tau_occ, which a change of 0 never is, so every
  episode spends the whole budget (the paper's fixed-budget protocol).
  Unset fields keep the paper's values (:data:`~matisse_jax.config.DEFAULT_TAU_OCC`,
  alpha 1, the default lam).
  """
  given = {name: float(value) for name, value in
           dict(tau_occ=tau_occ, alpha=alpha, lam=lam).items() if value is not None}
  planner_config(**given)  # its checks, before any scene is built
  return given


def evaluate(specs: Sequence[SceneSpec], planners: Sequence[str], seeds: Sequence[int], *,
             budget: int = 5, overrides: dict | None = None, progress: bool = True,
             max_points: int = DEFAULT_MAX_POINTS, initial_views: str = "uniform") -> dict:
  """Runs every planner on every scene for every seed.

  Args:
    specs: scenes (:func:`scene_specs`).
    planners: names from :data:`EVALUATION_PLANNERS`.
    seeds: non-negative ints.
    budget: views per episode, the initial one included.
    overrides: configuration fields other than the paper's, from
      :func:`config_overrides` (``tau_occ = 0`` turns termination off).
    progress: show a progress bar on stderr.
    max_points: reconstruction points per object for the metrics.
    initial_views: the rule of :func:`~matisse_jax.sim.sweep.initial_view`.

  Returns:
    ``{"generator", "runs", "summary"}``: ``runs`` as from
    :func:`run_planner` plus ``scene`` and ``setting``; ``summary`` per
    planner (:func:`summarize`).
  """
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel

  runs = []
  with tqdm(total=len(specs) * (len(planners) + 1), disable=not progress, unit="step",
            file=sys.stderr, dynamic_ncols=True) as bar:
    for spec in specs:
      bar.set_description(f"{spec.label}: precompute")
      scene = spec.build()
      arrays = precompute(scene, progress=False)
      config = scene_config(arrays, budget=budget, **(overrides or {}))
      bar.update(1)
      for planner in planners:
        bar.set_description(f"{spec.label}: {planner}")
        for run in run_planner(arrays, planner, seeds, config=config, scene=scene,
                               max_points=max_points, initial_views=initial_views):
          runs.append(dict(scene=spec.label, setting=scene.setting, **run))
        bar.update(1)
  return dict(generator=STAND_IN, runs=runs, summary=summarize(runs))
