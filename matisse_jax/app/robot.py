"""``matisse evaluate --setting robot``: the real-robot procedure, grouping on and off.

Every layout seed builds the robot setting twice (:func:`~matisse_jax.sim.robot.robot_scene`):
with the paper's grouping (radius 0.5 m, one candidate set per group) and
with grouping off (one group of all objects, one candidate set centred on
all of them); a third arm keeps the grouped scene's candidates with grouping
off (:data:`GROUPINGS`). Every planner plays one compiled multi-group episode
(:func:`~matisse_jax.run_grouped_episode`) per seed on each, with the
demonstration's budget (19 frames for 11 objects by default). The seed picks
the initial view (a seeded draw among the first group's valid candidates,
the rule of :func:`~matisse_jax.sim.sweep.initial_view`) and the ``random``
planner's key.

Reported per run: CD, IoU and coverage of every object, their means, and
the frames taken for each group. The generator is the geometric stand-in
(compiled episodes), or with ``--generator trained`` the trained generator in
a host loop of the same grouped step (:func:`run_arm_trained`).
"""

from __future__ import annotations

import functools
import math
import sys
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from matisse_jax import grouping
from matisse_jax.app import evaluation
from matisse_jax.app import result_format
from matisse_jax.episode import PLANNERS
from matisse_jax.sim.metrics import METRIC_NAMES
from matisse_jax.sim.metrics import reconstruction_metrics
from matisse_jax.sim.precompute import precompute
from matisse_jax.sim.robot import ROBOT_BUDGET
from matisse_jax.sim.robot import ROBOT_OBJECTS
from matisse_jax.sim.robot import SETTING
from matisse_jax.sim.robot import one_group
from matisse_jax.sim.robot import robot_scene

GROUPINGS = ("on", "off", "pooled")
"""The arms. ``on``: the paper's grouping (radius 0.5 m), one candidate set per group.
``off``: one group of all objects, one candidate set centred on all of them (as a
single-group setting builds it). ``pooled``: one group of all objects whose candidates are
the ``on`` arm's sets together (:func:`~matisse_jax.sim.robot.one_group`): it changes the
grouping alone."""


@functools.lru_cache(maxsize=None)
def _batched_episode(planner: str):
  """A jitted grouped episode vmapped over (initial view, key), one per planner."""
  def episode(arrays, config, object_groups, candidate_groups, start, key):
    return grouping.run_grouped_episode(arrays, config, object_groups=object_groups,
                                        candidate_groups=candidate_groups, initial_view=start,
                                        planner=planner, key=key)

  return jax.jit(jax.vmap(episode, in_axes=(None, None, None, None, 0, 0)))


def first_group_view(starts, seed: int) -> int:
  """The initial view of ``seed``: a seeded draw among the ``starts`` [N] bool candidates
  (the first group's valid ones, :func:`start_pool`)."""
  indices = np.flatnonzero(np.asarray(starts))
  if indices.size == 0:
    raise ValueError("the first group has no valid candidate")
  return int(indices[np.random.default_rng(seed).integers(len(indices))])


def start_pool(robot) -> np.ndarray:
  """[N] bool the candidates the initial view is drawn from: the first group's valid ones."""
  return np.asarray(robot.scene.valid) & (np.asarray(robot.candidate_groups) == 0)


def run_arm(robot, arrays, planner: str, seeds: Sequence[int], config, *,
            starts=None) -> list[dict]:
  """One planner on one robot scene (one arm), every seed in one compiled call.

  ``starts`` ([N] bool, default :func:`start_pool`) are the candidates the
  initial views are drawn from (the ``pooled`` arm starts where ``on`` does).

  Returns:
    One dict per seed: ``planner``, ``seed``, ``views``, ``view_groups``,
    ``frames_per_group`` (views taken for each group), ``per_object``
    (metric -> one value per object), ``metrics`` (their object means); the
    first also ``batch_s``, the wall seconds of the seeds' one call (compilation
    included; the robot results report no planning time).
  """
  starts = start_pool(robot) if starts is None else starts
  starts = jnp.asarray([first_group_view(starts, s) for s in seeds], jnp.int32)
  keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
  start = time.perf_counter()
  result = jax.block_until_ready(_batched_episode(planner)(
      arrays, config, jnp.asarray(robot.object_groups), jnp.asarray(robot.candidate_groups),
      starts, keys))
  episode_s = time.perf_counter() - start
  runs = []
  for i, seed in enumerate(seeds):
    count = int(result.episode.num_views[i])
    runs.append(run_record(
        robot, arrays, planner=planner, seed=seed,
        views=np.asarray(result.episode.views[i])[:count],
        view_groups=np.asarray(result.view_groups[i])[:count],
        occupancy=result.episode.occupancy[i]))
  runs[0]["batch_s"] = episode_s
  return runs


def run_record(robot, arrays, *, planner, seed, views, view_groups, occupancy,
               **extra) -> dict:
  """One run's record: views, their groups, frames per group and the metrics of the final
  reconstruction ``occupancy`` ([O, G^3] bool, or packed cells) per object and their means."""
  view_groups = np.asarray(view_groups)
  acquired = np.zeros(arrays.num_candidates, bool)
  acquired[np.asarray(views, np.int64)] = True
  metrics = reconstruction_metrics(arrays, occupancy, jnp.asarray(acquired))
  per_object = {name: [float(v) for v in np.asarray(getattr(metrics, name))]
                for name in METRIC_NAMES}
  return dict(
      planner=planner, seed=seed, views=[int(v) for v in views],
      view_groups=[int(g) for g in view_groups],
      frames_per_group=[int(np.sum(view_groups == g)) for g in range(robot.num_groups)],
      per_object=per_object,
      metrics={name: float(np.mean(values)) for name, values in per_object.items()}, **extra)


def run_arm_trained(robot, generator, arrays, planner: str, seeds: Sequence[int], config,
                    *, starts=None) -> list[dict]:
  """:func:`run_arm` with the trained generator in the loop (one host episode per seed,
  :func:`~matisse_jax.app.learned.plan_scene` with the groups)."""
  from matisse_jax.app import learned  # pylint: disable=import-outside-toplevel

  starts = start_pool(robot) if starts is None else starts
  runs = []
  for seed in seeds:
    result = learned.plan_scene(
        robot.scene, arrays, generator, config, planner=planner,
        first=first_group_view(starts, seed), key=jax.random.PRNGKey(seed),
        object_groups=robot.object_groups, candidate_groups=robot.candidate_groups)
    runs.append(run_record(
        robot, arrays, planner=planner, seed=seed, views=result["views"],
        view_groups=result["view_groups"],
        occupancy=jnp.asarray(result["occupancy"][-1]).reshape(arrays.num_objects, -1),
        stop_reason=result["stop_reason"], generator_time_s=result["generator_s"]))
  return runs


def summarize(runs: Sequence[dict]) -> dict:
  """``{arm: {planner: means}}`` over runs: object-mean metrics, ``per_object`` metric
  means, mean ``frames_per_group`` and ``views``, and ``runs``."""
  summary: dict = {}
  for run in runs:
    summary.setdefault(run["grouping"], {}).setdefault(run["planner"], []).append(run)
  for arm, planners in summary.items():
    for planner, members in planners.items():
      row = {name: float(np.mean([m["metrics"][name] for m in members])) for name in METRIC_NAMES}
      row["frames_per_group"] = [float(v) for v in
                                 np.mean([m["frames_per_group"] for m in members], axis=0)]
      row["views"] = float(np.mean([len(m["views"]) for m in members]))
      row["per_object"] = {name: [float(v) for v in np.mean(
          [m["per_object"][name] for m in members], axis=0)] for name in METRIC_NAMES}
      row["runs"] = len(members)
      planners[planner] = row
  return summary


def format_table(summary: dict, *, title: str = "") -> str:
  """Rows are (grouping, planner): CD (mm), IoU, coverage, views, frames per group."""
  lines = [title] if title else []
  lines.append(f"{'grouping':<9} {'planner':<12} {'CD mm':>8} {'IoU':>7} {'coverage':>9} "
               f"{'views':>6}  frames per group")
  for arm, planners in summary.items():
    for planner, row in planners.items():
      frames = " ".join(f"{v:.1f}" for v in row["frames_per_group"])
      lines.append(f"{arm:<9} {planner:<12} {row['chamfer_mm']:8.2f} {row['iou']:7.3f} "
                   f"{row['coverage']:9.3f} {row['views']:6.1f}  {frames}")
  return "\n".join(lines)


def arms(names, layout: int, *, progress: bool = False, **scene_options):
  """Yields ``(arm, robot scene, its SceneArrays, initial-view pool [N] bool)`` for every
  arm of :data:`GROUPINGS` on layout seed ``layout`` (:func:`arms_of`)."""
  built = {}
  for arm, radius in (("on", grouping.DEFAULT_GROUP_RADIUS), ("off", math.inf)):
    if progress:
      print(f"robot layout {layout}, grouping {arm}: scene", file=sys.stderr, flush=True)
    robot = robot_scene(names, seed=layout, group_radius=radius, **scene_options)
    built[arm] = (robot, precompute(robot.scene, progress=False))
  return arms_of(built["on"], built["off"])


def arms_of(grouped, ungrouped) -> list:
  """The arms of :data:`GROUPINGS` from the ``(robot, arrays)`` of a layout built with
  grouping on and off: ``pooled`` is ``on``'s scene in one group, its initial views drawn
  where ``on``'s are."""
  (robot, arrays), (robot_off, arrays_off) = grouped, ungrouped
  return [("on", robot, arrays, start_pool(robot)),
          ("off", robot_off, arrays_off, start_pool(robot_off)),
          ("pooled", one_group(robot), arrays, start_pool(robot))]


def describe(robot, **labels) -> dict:
  """One arm's scene for the JSON: objects, groups, tables, candidates per group."""
  radius = robot.group_radius
  return dict(
      **labels, group_radius=radius if math.isfinite(radius) else None,
      objects=[str(n) for n in robot.scene.object_names],
      object_groups=robot.object_groups.tolist(), tables=robot.table_of_object.tolist(),
      candidates=[int(np.sum(robot.candidate_groups == g)) for g in range(robot.num_groups)],
      valid_candidates=[int(np.sum(robot.scene.valid & (robot.candidate_groups == g)))
                        for g in range(robot.num_groups)])


def format_object_table(summary: dict, objects: Sequence[str], metric: str) -> str:
  """One metric per object: rows (grouping, planner), columns the objects (name prefixes)."""
  lines = [f"{metric} per object"]
  lines.append(f"{'grouping':<9} {'planner':<12} " + " ".join(f"{n[:7]:>7}" for n in objects))
  for arm, planners in summary.items():
    for planner, row in planners.items():
      lines.append(f"{arm:<9} {planner:<12} " + " ".join(
          f"{v:7.3g}" for v in row["per_object"][metric]))
  return "\n".join(lines)


def evaluate(planners: Sequence[str], seeds: Sequence[int], *, budget: int = ROBOT_BUDGET,
             meshes: Sequence[str] | None = None, layouts: int = 1,
             overrides: dict | None = None, progress: bool = True, generator=None,
             layout_arms=None, **scene_options) -> dict:
  """Every planner on every arm of :data:`GROUPINGS`, ``layouts`` robot scenes, every seed.

  Args:
    planners: names in :data:`~matisse_jax.PLANNERS` (compiled episodes).
    seeds: non-negative ints (initial view and key).
    budget: the episode's views (all groups, the initial one included).
    meshes: the objects (default :data:`~matisse_jax.sim.robot.ROBOT_OBJECTS`).
    layouts: layout seeds ``0 .. layouts - 1``.
    overrides: configuration fields from :func:`~matisse_jax.app.evaluation.config_overrides`.
    progress: one line per step on stderr.
    generator: None (the geometric stand-in, compiled episodes), or the trained
      generator (:func:`~matisse_jax.app.learned.load_trained_generator`) in the loop.
    layout_arms: ``layout -> arms`` (default :func:`arms` of ``meshes`` and
      ``scene_options``; a test passes its cached scenes through :func:`arms_of`).
    **scene_options: options of :func:`~matisse_jax.sim.robot.robot_scene`.

  Returns:
    ``{"generator", "scenes", "runs", "summary"}``; ``scenes`` describes each
    layout and arm (object names, groups, tables, candidates), ``runs`` are
    :func:`run_arm`'s records plus ``layout`` and ``grouping``.
  """
  for planner in planners:
    if planner not in PLANNERS:
      raise ValueError(f"--planners: the robot setting runs compiled planners only "
                       f"({', '.join(PLANNERS)}), got {planner!r}")
  names = tuple(meshes) if meshes else ROBOT_OBJECTS
  if layout_arms is None:
    layout_arms = functools.partial(arms, names, progress=progress, **scene_options)
  scenes, runs = [], []
  for layout in range(layouts):
    for arm, robot, arrays, starts in layout_arms(layout):
      config = evaluation.scene_config(arrays, budget=budget, **(overrides or {}))
      scenes.append(describe(robot, layout=layout, grouping=arm))
      for planner in planners:
        if progress:
          print(f"robot layout {layout}, grouping {arm}: {planner}", file=sys.stderr, flush=True)
        if generator is None:
          arm_runs = run_arm(robot, arrays, planner, seeds, config, starts=starts)
        else:
          arm_runs = run_arm_trained(robot, generator, arrays, planner, seeds, config,
                                     starts=starts)
        runs.extend(dict(layout=layout, grouping=arm, **run) for run in arm_runs)
  if generator is None:
    label = evaluation.STAND_IN
  else:
    from matisse_jax.app import learned  # pylint: disable=import-outside-toplevel
    label = learned.generator_label(generator)
  return dict(generator=label, scenes=scenes, runs=runs, summary=summarize(runs))


def run(args) -> int:
  """``matisse evaluate --setting robot``: parses the evaluate arguments, writes the JSON."""
  if args.objects_per_scene is not None:
    raise ValueError("--objects-per-scene does not apply to --setting robot (it places every "
                     "--mesh)")
  if args.planners.strip() == "all":
    planners = list(PLANNERS)
  else:
    planners = evaluation.parse_planners(args.planners)
  seeds = evaluation.parse_seeds(args.seeds)
  budget = ROBOT_BUDGET if args.budget is None else args.budget
  if budget < 1:
    raise ValueError(f"--budget must be >= 1, got {budget}")
  layouts = 1 if args.scenes is None else args.scenes
  if layouts < 1:
    raise ValueError(f"--scenes must be >= 1, got {layouts}")
  overrides = evaluation.config_overrides(tau_occ=args.tau_occ, alpha=args.alpha, lam=args.lam)
  for mesh in args.mesh or ():
    evaluation.load_mesh(mesh)  # fails early, before any work, on a bad mesh
  generator = None
  if args.generator == "trained":
    from matisse_jax.app import learned  # pylint: disable=import-outside-toplevel
    generator = learned.load_trained_generator(args.weights)
  payload = evaluate(planners, seeds, budget=budget, meshes=args.mesh, layouts=layouts,
                     overrides=overrides, progress=not args.no_progress, generator=generator)
  tau_occ = overrides.get("tau_occ", evaluation.DEFAULT_TAU_OCC)
  payload = dict(**result_format.result_header(planners), setting=SETTING, planners=planners,
                 seeds=seeds, budget=budget,
                 tau_occ=tau_occ, config=overrides, **payload)
  path = evaluation.write_json(args.json, payload)
  print(format_table(payload["summary"], title=(
      f"robot: {layouts} layouts x {len(seeds)} seeds, budget {budget}, tau_occ {tau_occ:g}; "
      f"{payload['generator']}")))
  for metric in METRIC_NAMES:
    print(format_object_table(payload["summary"], payload["scenes"][0]["objects"], metric))
  print(f"wrote {path}")
  return 0
