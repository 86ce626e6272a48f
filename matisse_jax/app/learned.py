"""Planning with the trained generator in the loop (``--generator trained``).

After every acquired view the trained generator (:class:`bridges.LearnedGenerator`,
the shipped ``learned-small`` weights) runs in torch on all views acquired so
far, once per active object (:func:`plan_scene`): each object's memory takes
its mass-relative attention evidence, its reconstruction is its decoded 64^3
occupancy, and termination reads the change of that occupancy, object by
object. Planning stays in JAX (the public planning step of
:mod:`matisse_jax.planning`, every planner of the registry, static geometry
occluding). Each view reaches the generator as the simulator renders it: a
64 x 64 crop around the object's cube (canonical depth, mask, known mask;
:func:`~matisse_jax.sim.generator_views.generator_view`). On one object this
is :func:`bridges.plan_with_generator` (a test checks that they agree).

Metrics are the stand-in's (:func:`~matisse_jax.sim.reconstruction_metrics`)
applied to the generator's occupancy after every view, averaged over the
objects. Every setting runs: single objects, tabletops and rooms.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from matisse_jax import _checks
from matisse_jax.config import PlannerConfig
from matisse_jax.episode import PLANNERS
from matisse_jax.grouping import group_deadlines, group_view, next_group
from matisse_jax.memory import memory_init, memory_update
from matisse_jax.planning import evidential_token_uncertainty, init_state, select_view
from matisse_jax.planning import token_occupancy
from matisse_jax.termination import occupancy_change
from matisse_jax.sim.generator_views import generator_view
from matisse_jax.sim.metrics import DEFAULT_MAX_POINTS, METRIC_NAMES, reconstruction_metrics
from matisse_jax.sim.precompute import precompute
from matisse_jax.sim.scene import Scene
from matisse_jax.sim.sweep import initial_view

TRAINED = "trained"
DEFAULT_WEIGHTS = "learned-small"


def generator_label(generator) -> str:
  """What produced the numbers, for every table, plot and JSON of a trained-generator run."""
  manifest = getattr(generator, "manifest", {}) or {}
  name = manifest.get("name", "untrained")
  return (f"trained generator '{name}' (bridges.LearnedGenerator; trained on procedural "
          "solids and 13 YCB objects, none of the evaluated meshes), not SAM 3D Objects")


def load_trained_generator(name: str = DEFAULT_WEIGHTS):
  """The shipped trained generator (imports torch; needs the ``torch`` extra)."""
  try:
    import bridges  # pylint: disable=import-outside-toplevel
  except ImportError as error:
    raise ValueError("the trained generator needs the torch extra "
                     f"(pip install 'matisse_jax[torch]'): {error}") from None
  return bridges.load_generator(name)


def _check_scene(scene: Scene) -> None:
  """The plots and keyframes read one object."""
  if scene.num_objects != 1:
    raise ValueError("this reads one object's generator fields; the scene has "
                     f"{scene.num_objects} (use plan_scene for a scene of several)")


def view_renderer(scene: Scene, *, object_index: int = 0, crop_size: int = 64):
  """``render_view(index) -> bridges.RenderedView`` of candidate ``index`` for the generator."""
  import bridges  # pylint: disable=import-outside-toplevel

  obj = scene.objects[object_index]

  def render_view(index: int):
    view = generator_view(scene.raycaster, scene.camera(int(index)), object_id=object_index,
                          cube_center=obj.center, cube_edge=obj.edge, size=crop_size)
    return bridges.RenderedView(image=view.image, mask=view.mask, depth=view.depth,
                                known=view.known, intrinsics=view.intrinsics)

  return render_view


def view_metrics(arrays, occupancy, views, *, max_points: int = DEFAULT_MAX_POINTS) -> dict:
  """``{chamfer_mm, iou, coverage}`` object means of a reconstruction [O, G^3] (or one
  object's [G, G, G]) from candidates ``views`` (coverage counts what those views observed)."""
  acquired = np.zeros(arrays.num_candidates, bool)
  acquired[list(views)] = True
  metrics = reconstruction_metrics(arrays, np.reshape(occupancy, (arrays.num_objects, -1)),
                                   acquired, max_points=max_points)
  return {name: float(np.nanmean(np.asarray(getattr(metrics, name)))) for name in METRIC_NAMES}


def _per_view(steps, arrays, max_points) -> dict[str, list[float]]:
  """Metric lists, one entry per :class:`bridges.PlanStep` (its views and occupancy)."""
  rows = [view_metrics(arrays, step.occupancy, step.views, max_points=max_points)
          for step in steps]
  return {name: [row[name] for row in rows] for name in METRIC_NAMES}


class SceneGenerator:
  """The generator on every object of a scene: one call per object on all views so far.

  Each (view, object) crop is rendered once and kept. Calling it with an
  object and the views gives that object's ``(evidence [V, Q], occupancy
  [G^3])`` as NumPy arrays (float32, bool), and the torch seconds it took.
  """

  def __init__(self, scene: Scene, generator):
    self.scene, self.generator = scene, generator
    crop_size = int(getattr(generator, "crop_size", 64))
    self._renderers = [view_renderer(scene, object_index=o, crop_size=crop_size)
                       for o in range(scene.num_objects)]
    self._rendered: dict[tuple[int, int], object] = {}

  def __call__(self, object_index: int, views: Sequence[int]):
    import torch  # pylint: disable=import-outside-toplevel

    rendered = []
    for view in views:
      key = (int(view), object_index)
      if key not in self._rendered:
        self._rendered[key] = self._renderers[object_index](int(view))
      rendered.append(self._rendered[key])
    batch = view_batch(self.scene, rendered, views, object_index=object_index)
    start = time.perf_counter()
    with torch.no_grad():
      output = self.generator(batch)
    seconds = time.perf_counter() - start
    return (output.evidence.numpy().astype(np.float32),
            (output.occupancy_logits.numpy() > 0).reshape(-1), seconds)


@functools.lru_cache(maxsize=None)
def _select(planner: str):
  def select(state, scene, config, key):
    return select_view(state, scene, config, key, planner=planner,
                       max_occupied=scene.num_objects * scene.num_tokens).view

  return jax.jit(select)


@functools.lru_cache(maxsize=None)
def _select_in_group(planner: str):
  """The grouped episode's step (:func:`~matisse_jax.run_grouped_episode`): the group the
  episode is on, and its view (-1 when every group is finished)."""
  def select(state, scene, config, key, object_groups, candidate_groups, group, deadlines):
    group = next_group(state, scene, object_groups, candidate_groups, group, deadlines=deadlines)
    view_state, view_scene = group_view(state, scene, object_groups, candidate_groups, group)
    view = select_view(view_state, view_scene, config, key, planner=planner,
                       max_occupied=scene.num_objects * scene.num_tokens).view
    return group, jnp.where(group < scene.num_objects, view, -1)

  return jax.jit(select)


def _memory(evidence: np.ndarray, frames: Sequence[int], memory_depth: int):
  """One object's [Q, D] memory rebuilt from its evidence rows [V, Q] of ``frames``."""
  memory = memory_init(evidence.shape[1], memory_depth)
  for row, frame in zip(evidence, frames):
    memory = memory_update(memory, jnp.asarray(row[None]), jnp.asarray([frame], jnp.int32))
  return memory


def _state(arrays, config, views, evidence, frames, occupancy, active):
  """The :class:`~matisse_jax.PlannerState` of the views taken, every object's memory
  rebuilt from its evidence rows."""
  budget = int(config.budget)
  state = init_state(arrays, memory_depth=config.memory_depth, budget=budget)
  taken = np.full(budget, -1, np.int32)
  taken[:len(views)] = views
  poses = np.zeros((budget, 3), np.float32)
  poses[:len(views)] = np.asarray(arrays.positions)[views]
  memories = [_memory(evidence[o], frames[o], config.memory_depth)
              for o in range(arrays.num_objects)]
  return dataclasses.replace(
      state, memory=jax.tree_util.tree_map(lambda *x: jnp.stack(x), *memories),
      occupancy=jnp.asarray(occupancy), active=jnp.asarray(active), views=jnp.asarray(taken),
      poses=jnp.asarray(poses), acquired=state.acquired.at[np.asarray(views)].set(True),
      step=jnp.int32(len(views)))


def plan_scene(scene: Scene, arrays, generator, config: PlannerConfig, *, planner: str,
               first: int, key, object_groups=None, candidate_groups=None) -> dict:
  """One episode of ``planner`` on every object of ``scene`` with the generator in the loop.

  The host loop of the public planning step: after every view the generator
  runs on each active object's crops of all views so far (its evidence is
  re-read for every view, as in :func:`bridges.plan_with_generator`), each
  object's memory is rebuilt from those views' evidence and its
  reconstruction is the decoded occupancy. An object freezes when its
  occupancy changed by less than ``config.tau_occ`` (not after the first
  view) and keeps its memory and reconstruction from then on; the episode
  stops when every object froze, the budget is spent or no candidate is
  left. The next view is :func:`~matisse_jax.select_view` of ``planner`` on
  the :class:`~matisse_jax.PlannerState` of all objects, static boxes
  occluding.

  With ``object_groups`` [O] and ``candidate_groups`` [N] (the robot
  setting, docs/robot.md) the groups are played in sequence as in
  :func:`~matisse_jax.run_grouped_episode`: each step is on the group that
  :func:`~matisse_jax.next_group` gives, its view is chosen on
  :func:`~matisse_jax.group_view`, every active object takes the view and only
  the group's objects may freeze. ``first`` is taken for group 0.

  Returns:
    ``views`` (candidate indices, ``first`` first), ``occupancy`` (one [O,
    G^3] bool array per view), ``updated`` ([V, O] bool), ``stop_reason``
    (``"stable"``, ``"budget"`` or ``"no_candidates"``), ``view_groups`` (the
    group of each view; all 0 without groups), ``plan_s`` (JAX
    seconds per planning step, steady state: steps that compiled are left
    out; 0 when every step compiled), ``generator_s`` (torch seconds per call),
    and at the end ``uncertainty`` and ``token_occupancy`` ([O, Q] NumPy).
  """
  objects = SceneGenerator(scene, generator)
  budget = int(config.budget)
  num_objects = arrays.num_objects
  active = np.asarray(arrays.real_objects).copy()
  evidence = [np.zeros((0, arrays.num_tokens), np.float32)] * num_objects
  frames: list[list[int]] = [[] for _ in range(num_objects)]
  occupancy = np.zeros((num_objects, arrays.num_cells), bool)
  views, history, updated, plan_s, generator_s = [int(first)], [], [], [], []
  grouped = object_groups is not None
  if grouped:
    object_groups = jnp.asarray(object_groups, jnp.int32)
    candidate_groups = jnp.asarray(candidate_groups, jnp.int32)
    deadlines = group_deadlines(object_groups, budget)
  freezable = np.ones(num_objects, bool)
  group, view_groups = 0, [0]
  while True:
    update = active.copy()
    previous = occupancy.copy()
    for o in np.flatnonzero(update):
      evidence[o], occupancy[o], seconds = objects(int(o), views)
      frames[o] = list(views)
      generator_s.append(seconds)
    if len(views) > 1:
      change = np.asarray(occupancy_change(previous, occupancy, batch_dims=1))
      active &= ~(update & freezable & (change < float(config.tau_occ)))
    history.append(occupancy.copy())
    updated.append(update)
    stop = ("stable" if not active.any() else "budget" if len(views) >= budget else None)
    start = time.perf_counter()
    state = _state(arrays, config, views, evidence, frames, occupancy, active)
    if stop is None:
      select = _select_in_group(planner) if grouped else _select(planner)
      compiled = select._cache_size()  # pylint: disable=protected-access
      if grouped:
        group, choice = select(state, arrays, config, key, object_groups, candidate_groups,
                               group, deadlines)
        group, choice = int(group), int(choice)
        freezable = np.asarray(object_groups) == group
      else:
        choice = int(select(state, arrays, config, key))
      if select._cache_size() == compiled:  # pylint: disable=protected-access
        plan_s.append(time.perf_counter() - start)  # steady state: compiling calls left out
      stop = "no_candidates" if choice < 0 else None
    if stop is not None:
      return dict(views=views, occupancy=history, updated=np.asarray(updated),
                  stop_reason=stop, view_groups=view_groups,
                  plan_s=float(np.mean(plan_s)) if plan_s else 0.0,
                  generator_s=float(np.mean(generator_s)),
                  uncertainty=np.asarray(evidential_token_uncertainty(state, config)),
                  token_occupancy=np.asarray(token_occupancy(state, arrays)))
    views.append(choice)
    view_groups.append(group)


def run_episode(scene: Scene, arrays, generator, config: PlannerConfig, *, planner: str,
                seed: int, max_points: int = DEFAULT_MAX_POINTS, return_result: bool = False):
  """One episode of ``planner`` with the generator in the loop (:func:`plan_scene`), as a run.

  Args:
    scene: a :class:`~matisse_jax.sim.Scene` of any setting.
    arrays: its :class:`~matisse_jax.sim.SceneArrays` (candidates, truth for the
      metrics and the oracle).
    generator: a :class:`bridges.LearnedGenerator` (or any generator that
      reads :class:`bridges.RenderedView` crops).
    config: the :class:`~matisse_jax.PlannerConfig`.
    planner: a name of :data:`~matisse_jax.PLANNERS`.
    seed: picks the initial view (like the stand-in's runs) and the key.
    max_points: reconstruction points per object for the metrics.

  Returns:
    ``planner``, ``seed``, ``views``, ``metrics`` (final object means),
    ``metrics_per_view``, ``stop_reason``, ``plan_time_s`` (mean JAX
    planning seconds per step), ``generator_time_s`` (mean torch seconds per
    call) and ``episode_s``; with ``return_result``, ``(record, plan_scene's
    result)``.
  """
  _checks.check_choice("planner", planner, tuple(PLANNERS))
  start = time.perf_counter()
  result = plan_scene(scene, arrays, generator, config, planner=planner,
                      first=initial_view(arrays, seed), key=jax.random.PRNGKey(seed))
  episode_s = time.perf_counter() - start
  rows = [view_metrics(arrays, occupancy, result["views"][:t + 1], max_points=max_points)
          for t, occupancy in enumerate(result["occupancy"])]
  per_view = {name: [row[name] for row in rows] for name in METRIC_NAMES}
  record = dict(planner=planner, seed=seed, views=result["views"],
                metrics={name: values[-1] for name, values in per_view.items()},
                metrics_per_view=per_view, stop_reason=result["stop_reason"],
                plan_time_s=result["plan_s"], generator_time_s=result["generator_s"],
                episode_s=episode_s, compile_s=0.0)
  return (record, result) if return_result else record


def generator_fields(scene: Scene, generator, views: Sequence[int], *, alpha: float = 1.0):
  """The generator's evidence, uncertainty and occupancy after ``views`` (the plots).

  Returns:
    ``(evidence [V, Q], uncertainty [Q], token occupancy [Q], occupancy [G, G, G])``
    as NumPy arrays; the uncertainty is ``1 / (1 + E / alpha)`` of the summed
    evidence (the memory holds every view when ``memory_depth >= V``).
  """
  _check_scene(scene)
  render_view = view_renderer(scene)
  batch = view_batch(scene, [render_view(int(v)) for v in views], views)
  output = generator(batch)
  evidence = output.evidence.numpy()
  occupancy = output.occupancy_logits.numpy() > 0
  grid, tokens = occupancy.shape[0], scene.token_grid
  pool = grid // tokens
  token_occupancy = occupancy.reshape(tokens, pool, tokens, pool, tokens, pool).any(
      axis=(1, 3, 5)).reshape(-1)
  uncertainty = 1.0 / (1.0 + evidence.sum(axis=0) / alpha)
  return evidence, uncertainty, token_occupancy, occupancy


def evaluate(specs: Sequence, planners: Sequence[str], seeds: Sequence[int], *, generator,
             budget: int = 5, overrides: dict | None = None, progress: bool = True,
             max_points: int = DEFAULT_MAX_POINTS) -> dict:
  """:func:`matisse_jax.app.evaluation.evaluate` with the trained generator in the loop."""
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel
  from matisse_jax.app import evaluation  # pylint: disable=import-outside-toplevel

  unknown = [p for p in planners if p not in PLANNERS]
  if unknown:
    raise ValueError(f"--generator trained runs the compiled planners only ({', '.join(PLANNERS)}); "
                     f"not {', '.join(unknown)}")
  runs = []
  with tqdm(total=len(specs) * len(planners) * len(seeds), disable=not progress, unit="episode",
            file=sys.stderr, dynamic_ncols=True) as bar:
    for spec in specs:
      scene = spec.build()
      arrays = precompute(scene, progress=False)
      config = evaluation.scene_config(arrays, budget=budget, **(overrides or {}))
      for planner in planners:
        bar.set_description(f"{spec.label}: {planner}")
        for seed in seeds:
          run = run_episode(scene, arrays, generator, config, planner=planner, seed=seed,
                            max_points=max_points)
          runs.append(dict(scene=spec.label, setting=scene.setting, **run))
          bar.update(1)
  return dict(generator=generator_label(generator), runs=runs,
              summary=evaluation.summarize(runs))


def keyframe_report(scene: Scene, arrays, generator, config: PlannerConfig, *,
                    initial_frame: int = 0, memory_depth: int = 5, num_keyframes: int = 8,
                    max_points: int = DEFAULT_MAX_POINTS, progress: bool = True) -> dict:
  """:func:`matisse_jax.sim.keyframes.keyframe_report` with the trained generator.

  * Matisse-G: :func:`bridges.plan_with_generator` over the frames (the
    candidates), never stopping early (``tau_occ = 0``) so that the curve
    covers the whole budget; the reconstruction after ``n`` keyframes is the
    generator's occupancy from those ``n`` frames; ``stop`` is where the
    occupancy-stability rule with ``config.tau_occ`` would have ended it.
  * Stream3D's sequential memory: each frame's evidence is the generator's
    evidence of that frame alone (one call per frame); the frames enter the
    memory in order, and after frame ``t`` the memory votes ``K`` frames, from
    which the generator reconstructs.

  Returns:
    ``{"matisse-g": record, "sequential": record}`` as the stand-in's report.
  """
  import torch  # pylint: disable=import-outside-toplevel
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel
  import bridges  # pylint: disable=import-outside-toplevel
  from matisse_jax.memory import memory_vote  # pylint: disable=import-outside-toplevel
  from matisse_jax.sim.keyframes import fit_plateau  # pylint: disable=import-outside-toplevel

  obj = scene.objects[0]
  render_view = view_renderer(scene)
  frames = arrays.num_candidates
  valid = np.asarray(arrays.valid)
  rendered = {}

  def view(index):
    if index not in rendered:
      rendered[index] = render_view(index)
    return rendered[index]

  def reconstruct(selected):
    batch = view_batch(scene, [view(int(v)) for v in selected], selected)
    with torch.no_grad():
      occupancy = generator(batch).occupancy_logits.numpy() > 0
    return view_metrics(arrays, occupancy, selected, max_points=max_points)

  unstoppable = dataclasses.replace(config, tau_occ=jnp.zeros_like(config.tau_occ))
  result = bridges.plan_with_generator(
      generator, view, arrays.cameras, cube_center=obj.center, cube_edge=obj.edge,
      config=unstoppable, first=initial_frame, valid=arrays.valid, metric=scene.metric,
      center=scene.target, scene=arrays, on_copy="allow")
  greedy = _per_view(result.steps, arrays, max_points)
  changes = [s.occupancy_change for s in result.steps[1:]]
  stop = next((i + 2 for i, change in enumerate(changes) if change < float(config.tau_occ)),
              len(result.steps))

  sequential = {name: [] for name in METRIC_NAMES}
  memory = memory_init(arrays.num_tokens, memory_depth)
  for frame in tqdm(range(frames), disable=not progress, file=sys.stderr, unit="frame",
                    desc="sequential memory (trained generator)", dynamic_ncols=True):
    if valid[frame]:
      batch = view_batch(scene, [view(frame)], [frame])
      with torch.no_grad():
        evidence = generator(batch).evidence.numpy()
      memory = memory_update(memory, jnp.asarray(evidence), jnp.asarray([frame], jnp.int32))
    selected = [int(v) for v in np.asarray(memory_vote(memory, num_keyframes,
                                                       num_frames=frames)) if v >= 0]
    metrics = reconstruct(selected) if selected else None
    for name in METRIC_NAMES:
      sequential[name].append(float("nan") if metrics is None else metrics[name])

  report = {}
  for name, curve, views, stop_at in (
      ("matisse-g", greedy, list(result.selected), stop),
      ("sequential", sequential, list(range(frames)), frames)):
    counts = np.arange(1, len(curve["chamfer_mm"]) + 1)
    fit = fit_plateau(counts, np.asarray(curve["chamfer_mm"]))
    report[name] = dict(
        views=[int(v) for v in views], stop=int(stop_at), **curve,
        fit=dict(initial=float(fit.initial), plateau=float(fit.plateau),
                 scale=float(fit.scale), views_to_plateau=int(fit.views_to_plateau),
                 rms_error=float(fit.rms_error)))
  return report


def view_batch(scene: Scene, rendered, views, *, object_index: int = 0):
  """The :class:`bridges.ViewBatch` of rendered crops of candidates ``views`` (one object)."""
  import torch  # pylint: disable=import-outside-toplevel
  import bridges  # pylint: disable=import-outside-toplevel

  obj = scene.objects[object_index]
  poses = np.stack([np.asarray(scene.camera(int(v)).world_from_camera, np.float64)
                    for v in views])
  poses[:, :3, 3] = (poses[:, :3, 3] - np.asarray(obj.center, np.float64)) / obj.edge

  def stack(name):
    return torch.from_numpy(np.stack([np.asarray(getattr(r, name)) for r in rendered]))

  return bridges.ViewBatch(images=stack("image").to(torch.float32),
                           world_from_camera=torch.from_numpy(poses.astype(np.float32)),
                           intrinsics=stack("intrinsics").to(torch.float32),
                           masks=stack("mask"), depths=stack("depth").to(torch.float32),
                           known=stack("known"))
