"""``matisse evaluate --setting robot``: the real-robot procedure, grouping on and off.

Every layout seed builds the robot setting twice (:func:`~matisse_jax.sim.robot.robot_scene`):
with the paper's grouping (radius 0.5 m, one candidate set per group) and
with grouping off (one group of all objects, one candidate set centred on
all of them). Every planner plays one compiled multi-group episode
(:func:`~matisse_jax.run_grouped_episode`) per seed on each, with the
demonstration's budget (19 frames for 11 objects by default). The seed picks
the initial view (a seeded draw among the first group's valid candidates,
the rule of :func:`~matisse_jax.sim.sweep.initial_view`) and the ``random``
planner's key.

Reported per run: CD, IoU and coverage of every object, their means, and
the frames taken for each group. The generator is the geometric stand-in.
"""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from matisse_jax import grouping
from matisse_jax.app import evaluation
from matisse_jax.episode import PLANNERS
from matisse_jax.sim.metrics import METRIC_NAMES
from matisse_jax.sim.metrics import reconstruction_metrics
from matisse_jax.sim.precompute import precompute
from matisse_jax.sim.robot import ROBOT_BUDGET
from matisse_jax.sim.robot import ROBOT_OBJECTS
from matisse_jax.sim.robot import SETTING
from matisse_jax.sim.robot import robot_scene

GROUPINGS = {"on": grouping.DEFAULT_GROUP_RADIUS, "off": math.inf}
"""The two arms: the paper's grouping radius, and one group of all objects."""
ROBOT_PLANNERS = ("matisse-g", "occupancy-f", "random")
"""The planners the robot results report (docs/robot.md)."""


@functools.lru_cache(maxsize=None)
def _batched_episode(planner: str):
  """A jitted grouped episode vmapped over (initial view, key), one per planner."""
  def episode(arrays, config, object_groups, candidate_groups, start, key):
    return grouping.run_grouped_episode(arrays, config, object_groups=object_groups,
                                        candidate_groups=candidate_groups, initial_view=start,
                                        planner=planner, key=key)

  return jax.jit(jax.vmap(episode, in_axes=(None, None, None, None, 0, 0)))


def first_group_view(valid, candidate_groups, seed: int) -> int:
  """The initial view of ``seed``: a seeded draw among the first group's valid candidates."""
  indices = np.flatnonzero(np.asarray(valid) & (np.asarray(candidate_groups) == 0))
  if indices.size == 0:
    raise ValueError("the first group has no valid candidate")
  return int(indices[np.random.default_rng(seed).integers(len(indices))])


def run_arm(robot, arrays, planner: str, seeds: Sequence[int], config) -> list[dict]:
  """One planner on one robot scene (one arm), every seed in one compiled call.

  Returns:
    One dict per seed: ``planner``, ``seed``, ``views``, ``view_groups``,
    ``frames_per_group`` (views taken for each group), ``per_object``
    (metric -> one value per object), ``metrics`` (their object means) and
    ``compile_s``.
  """
  starts = jnp.asarray([first_group_view(arrays.valid, robot.candidate_groups, s)
                        for s in seeds], jnp.int32)
  keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
  fn = _batched_episode(planner)
  result, compile_s, _ = evaluation._timed_call(
      fn, arrays, config, jnp.asarray(robot.object_groups), jnp.asarray(robot.candidate_groups),
      starts, keys)
  runs = []
  for i, seed in enumerate(seeds):
    count = int(result.episode.num_views[i])
    view_groups = np.asarray(result.view_groups[i])[:count]
    metrics = reconstruction_metrics(arrays, result.episode.carved[i],
                                     result.episode.acquired[i])
    per_object = {name: [float(v) for v in np.asarray(getattr(metrics, name))]
                  for name in METRIC_NAMES}
    runs.append(dict(
        planner=planner, seed=seed,
        views=[int(v) for v in np.asarray(result.episode.views[i])[:count]],
        view_groups=[int(g) for g in view_groups],
        frames_per_group=[int(np.sum(view_groups == g)) for g in range(robot.num_groups)],
        per_object=per_object,
        metrics={name: float(np.mean(values)) for name, values in per_object.items()},
        compile_s=compile_s if i == 0 else 0.0))
  return runs


def summarize(runs: Sequence[dict]) -> dict:
  """``{arm: {planner: means}}``: metric means, mean frames per group and views, over runs."""
  summary: dict = {}
  for run in runs:
    summary.setdefault(run["grouping"], {}).setdefault(run["planner"], []).append(run)
  for arm, planners in summary.items():
    for planner, members in planners.items():
      row = {name: float(np.mean([m["metrics"][name] for m in members])) for name in METRIC_NAMES}
      row["frames_per_group"] = [float(v) for v in
                                 np.mean([m["frames_per_group"] for m in members], axis=0)]
      row["views"] = float(np.mean([len(m["views"]) for m in members]))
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


def evaluate(planners: Sequence[str], seeds: Sequence[int], *, budget: int = ROBOT_BUDGET,
             meshes: Sequence[str] | None = None, layouts: int = 1,
             overrides: dict | None = None, progress: bool = True, **scene_options) -> dict:
  """Every planner, grouping on and off, on ``layouts`` robot scenes, for every seed.

  Args:
    planners: names in :data:`~matisse_jax.PLANNERS` (compiled episodes).
    seeds: non-negative ints (initial view and key).
    budget: the episode's views (all groups, the initial one included).
    meshes: the objects (default :data:`~matisse_jax.sim.robot.ROBOT_OBJECTS`).
    layouts: layout seeds ``0 .. layouts - 1``.
    overrides: configuration fields from :func:`~matisse_jax.app.evaluation.config_overrides`.
    progress: one line per step on stderr.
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
  scenes, runs = [], []
  for layout in range(layouts):
    for arm, radius in GROUPINGS.items():
      if progress:
        print(f"robot layout {layout}, grouping {arm}: precompute", file=sys.stderr, flush=True)
      robot = robot_scene(names, seed=layout, group_radius=radius, **scene_options)
      arrays = precompute(robot.scene, progress=False)
      config = evaluation.scene_config(arrays, budget=budget, **(overrides or {}))
      scenes.append(dict(
          layout=layout, grouping=arm, group_radius=radius if math.isfinite(radius) else None,
          objects=[str(n) for n in robot.scene.object_names],
          object_groups=robot.object_groups.tolist(), tables=robot.table_of_object.tolist(),
          candidates=[int(np.sum(robot.candidate_groups == g)) for g in range(robot.num_groups)],
          valid_candidates=[int(np.sum(robot.scene.valid & (robot.candidate_groups == g)))
                            for g in range(robot.num_groups)]))
      for planner in planners:
        if progress:
          print(f"robot layout {layout}, grouping {arm}: {planner}", file=sys.stderr, flush=True)
        for run in run_arm(robot, arrays, planner, seeds, config):
          runs.append(dict(layout=layout, grouping=arm, **run))
  return dict(generator=evaluation.STAND_IN, scenes=scenes, runs=runs, summary=summarize(runs))


def run(args) -> int:
  """``matisse evaluate --setting robot``: parses the evaluate arguments, writes the JSON."""
  if args.generator != "geometric":
    raise ValueError("--setting robot runs the geometric stand-in only (--generator geometric)")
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
  if args.scenes < 1:
    raise ValueError(f"--scenes must be >= 1, got {args.scenes}")
  overrides = evaluation.config_overrides(tau_occ=args.tau_occ, alpha=args.alpha, lam=args.lam)
  for mesh in args.mesh or ():
    evaluation.load_mesh(mesh)  # fails early, before any work, on a bad mesh
  payload = evaluate(planners, seeds, budget=budget, meshes=args.mesh, layouts=args.scenes,
                     overrides=overrides, progress=not args.no_progress)
  tau_occ = overrides.get("tau_occ", evaluation.DEFAULT_TAU_OCC)
  payload = dict(setting=SETTING, planners=planners, seeds=seeds, budget=budget,
                 tau_occ=tau_occ, config=overrides, **payload)
  path = evaluation.write_json(args.json, payload)
  print(format_table(payload["summary"], title=(
      f"robot: {args.scenes} layouts x {len(seeds)} seeds, budget {budget}, tau_occ {tau_occ:g}; "
      f"{payload['generator']}")))
  print(f"wrote {path}")
  return 0
