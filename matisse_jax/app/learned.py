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
from matisse_jax.memory import memory_init, memory_update
from matisse_jax.sim.generator_views import view_renderer as sim_view_renderer
from matisse_jax.sim.batch import stack_scenes
from matisse_jax.sim.metrics import DEFAULT_CHUNK, DEFAULT_MAX_POINTS, METRIC_NAMES
from matisse_jax.sim.metrics import reconstruction_metrics_unchecked, reconstruction_metrics
from matisse_jax.sim.precompute import precompute
from matisse_jax.sim.scene import Scene
from matisse_jax.sim.sweep import initial_view

TRAINED = "trained"
DEFAULT_WEIGHTS = "learned-small"


def generator_label(generator, evaluated: Sequence[str] = ()) -> str:
  """What produced the numbers, for every table, plot and JSON of a trained-generator run.

  ``evaluated``: the scene labels of the run (``025_mug``, ``tabletop0:a+b+c``,
  ``room0:a``); the label names those of their meshes the generator was
  trained on (its manifest's ``data.ycb``).
  """
  manifest = getattr(generator, "manifest", {}) or {}
  name = manifest.get("name", "untrained")
  trained_on = set((manifest.get("data") or {}).get("ycb", ()))
  meshes = {mesh for label in evaluated for mesh in str(label).split(":")[-1].split("+")}
  seen = sorted(meshes & trained_on)
  which = (f"of the evaluated meshes, trained on {', '.join(seen)}" if seen
           else "none of the evaluated meshes" if meshes or not trained_on
           else "the evaluated meshes unnamed")
  network = ("bridges.GroundedGenerator" if manifest.get("architecture") == "learned-grounded"
             else "bridges.LearnedGenerator")
  return (f"trained generator '{name}' ({network}; trained on procedural "
          f"solids and {len(trained_on) or 13} YCB objects, {which}), not SAM 3D Objects")


def load_trained_generator(name: str | None = DEFAULT_WEIGHTS):
  """A trained generator: shipped weights by name (None: ``learned-small``) or a ``.pt``
  path (imports torch; needs the ``torch`` extra)."""
  try:
    import bridges  # pylint: disable=import-outside-toplevel
  except ImportError as error:
    raise ValueError("the trained generator needs the torch extra "
                     f"(pip install 'matisse_jax[torch]'): {error}") from None
  return bridges.load_generator(DEFAULT_WEIGHTS if name is None else name)


def _check_scene(scene: Scene) -> None:
  """The plots and keyframes read one object."""
  if scene.num_objects != 1:
    raise ValueError("this reads one object's generator fields; the scene has "
                     f"{scene.num_objects} (use plan_scene for a scene of several)")


def view_renderer(scene: Scene, *, object_index: int = 0, crop_size: int = 64):
  """``render_view(index) -> bridges.RenderedView`` of candidate ``index`` for the generator
  (:func:`matisse_jax.sim.view_renderer`'s views as RenderedViews)."""
  import bridges  # pylint: disable=import-outside-toplevel

  render = sim_view_renderer(scene, object_index=object_index, crop_size=crop_size)

  def render_view(index: int):
    return bridges.protocol.as_rendered_view(render(int(index)))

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


def _stack_configs(configs: Sequence[PlannerConfig]) -> PlannerConfig:
  # Stacked on the host: an eager jnp.stack would compile once per number of configs.
  return jax.tree_util.tree_map(lambda *x: jnp.asarray(np.stack([np.asarray(v) for v in x])),
                                *configs)


def _scene_cubes(scenes: Sequence[Scene], num_objects: int) -> tuple[np.ndarray, np.ndarray]:
  """[S, O, 3] cube centres and [S, O] edges, padded objects repeating the last real one."""
  centers = np.zeros((len(scenes), num_objects, 3), np.float32)
  edges = np.ones((len(scenes), num_objects), np.float32)
  for s, scene in enumerate(scenes):
    for o in range(num_objects):
      obj = scene.objects[min(o, scene.num_objects - 1)]
      centers[s, o], edges[s, o] = obj.center, obj.edge
  return centers, edges


def scene_renderer(scenes: Sequence[Scene], *, crop_size: int = 64):
  """``render(scene_index, object_index, view) -> bridges.RenderedView``: the generator's
  crop of one object of one of ``scenes`` (:func:`view_renderer`)."""
  renderers = {}

  def render(scene_index: int, object_index: int, view: int):
    key = (scene_index, object_index)
    if key not in renderers:
      renderers[key] = view_renderer(scenes[scene_index], object_index=object_index,
                                     crop_size=crop_size)
    return renderers[key](int(view))

  return render


def play(scenes: Sequence[Scene], arrays: Sequence, generator, configs: Sequence[PlannerConfig],
         episodes, *, planner: str, batch: int | None = None, cache=None, object_groups=None,
         candidate_groups=None, on_done=None):
  """:func:`bridges.play_episodes` on simulated scenes: stacked, padded, rendered here.

  Args:
    scenes: the :class:`~matisse_jax.sim.Scene` s.
    arrays: their :class:`~matisse_jax.sim.SceneArrays`.
    generator: a torch generator (:class:`bridges.SparseStructureGenerator`).
    configs: the configurations the episodes index (a sequence, or one stacked
      :class:`~matisse_jax.PlannerConfig` with leaves [C]).
    episodes: :class:`bridges.Episode` s (their ``scene`` indexes ``scenes``).
    planner: a name of :data:`~matisse_jax.PLANNERS`.
    batch: episodes in lockstep (default :data:`bridges.DEFAULT_BATCH`).
    cache: a :class:`bridges.EncodingCache` shared across calls.
    object_groups, candidate_groups: [S, O] and [S, N] groups (the robot setting).
    on_done: ``on_done(index, record)`` as each episode ends.

  Returns:
    ``(records, timings)`` of :func:`bridges.play_episodes`.
  """
  import bridges  # pylint: disable=import-outside-toplevel

  stacked = stack_scenes(list(arrays))
  centers, edges = _scene_cubes(scenes, stacked.token_centers.shape[1])
  crop_size = int(getattr(generator, "crop_size", 64))
  return bridges.play_episodes(
      generator, stacked,
      configs if isinstance(configs, PlannerConfig) else _stack_configs(configs), episodes,
      planner=planner,
      render=scene_renderer(scenes, crop_size=crop_size), cube_centers=centers,
      cube_edges=edges, batch=bridges.DEFAULT_BATCH if batch is None else batch,
      object_groups=object_groups, candidate_groups=candidate_groups, cache=cache,
      on_done=on_done, name=generator_name(generator))


def generator_name(generator) -> str:
  manifest = getattr(generator, "manifest", {}) or {}
  return f"generator '{manifest.get('name', type(generator).__name__)}'"


def _plan_result(record, timings) -> dict:
  return dict(views=list(record.views), occupancy=list(record.occupancy),
              updated=record.updated, stop_reason=record.stop_reason,
              view_groups=list(record.view_groups), plan_s=record.plan_s,
              generator_s=record.generator_s, uncertainty=record.uncertainty,
              token_occupancy=record.token_occupancy, compile_s=timings["compile_s"],
              episode_s=record.episode_s)


def plan_scene(scene: Scene, arrays, generator, config: PlannerConfig, *, planner: str,
               first: int, key, object_groups=None, candidate_groups=None) -> dict:
  """One episode of ``planner`` on every object of ``scene`` with the generator in the loop.

  One episode of :func:`bridges.play_episodes` (see :func:`play`): after
  every view the generator runs on each active object's crops of all views
  so far (each view encoded once), each object's memory is rebuilt from those
  views' evidence (:func:`~matisse_jax.observe_views`) and its
  reconstruction is the decoded occupancy. An object freezes when its
  occupancy changed by less than ``config.tau_occ`` (not after the first
  view) and keeps its memory and reconstruction from then on; the episode
  stops when every object froze, the budget is spent or no candidate is
  left. The next view is :func:`~matisse_jax.select_view` of ``planner``,
  static boxes occluding.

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
    group of each view; all 0 without groups), ``plan_s`` (JAX seconds per
    planning step, compilation apart), ``compile_s``, ``generator_s`` (torch
    seconds per object and step), ``episode_s``, and at the end
    ``uncertainty`` and ``token_occupancy`` ([O, Q] NumPy).
  """
  import bridges  # pylint: disable=import-outside-toplevel

  grouped = object_groups is not None
  groups = dict(object_groups=np.asarray(object_groups, np.int32)[None],
                candidate_groups=np.asarray(candidate_groups, np.int32)[None]) if grouped else {}
  (record,), timings = play([scene], [arrays], generator, [config],
                            [bridges.Episode(scene=0, first=int(first), key=key)],
                            planner=planner, batch=1, **groups)
  return _plan_result(record, timings)


@functools.lru_cache(maxsize=None)
def _metrics_program(max_points: int):
  """Metrics of one episode's views [B, O, G^3] on a stacked scene (one compile per shape)."""
  def one(stacked, scene_index, occupancy, acquired):
    arrays = jax.tree_util.tree_map(lambda x: x[scene_index], stacked)
    metrics = reconstruction_metrics_unchecked(arrays, occupancy, acquired, max_points,
                                               DEFAULT_CHUNK)
    return {name: jnp.nanmean(getattr(metrics, name)) for name in METRIC_NAMES}

  return jax.jit(jax.vmap(one, in_axes=(None, None, 0, 0)))


def episode_metrics(stacked, scene_index: int, record, budget: int, *,
                    max_points: int = DEFAULT_MAX_POINTS) -> dict[str, list[float]]:
  """Object-mean metrics after each view of an :class:`bridges.EpisodeRecord` (its views
  padded to the budget, so that one program serves every episode)."""
  num = len(record.views)
  occupancy = np.zeros((budget,) + record.occupancy.shape[1:], bool)
  occupancy[:num] = record.occupancy
  occupancy[num:] = record.occupancy[-1]
  acquired = np.zeros((budget, stacked.positions.shape[1]), bool)
  for t in range(budget):
    acquired[t, list(record.views[:min(t, num - 1) + 1])] = True
  values = _metrics_program(max_points)(stacked, scene_index, jnp.asarray(occupancy),
                                        jnp.asarray(acquired))
  return {name: [float(v) for v in np.asarray(values[name])[:num]] for name in METRIC_NAMES}


def _record(planner: str, seed: int, record, per_view: dict, compile_s: float) -> dict:
  return dict(planner=planner, seed=seed, views=list(record.views),
              metrics={name: values[-1] for name, values in per_view.items()},
              metrics_per_view=per_view, stop_reason=record.stop_reason,
              plan_time_s=record.plan_s, generator_time_s=record.generator_s,
              episode_s=record.episode_s, compile_s=compile_s)


def run_episode(scene: Scene, arrays, generator, config: PlannerConfig, *, planner: str,
                seed: int, max_points: int = DEFAULT_MAX_POINTS, return_result: bool = False,
                initial_views: str = "uniform"):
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
    return_result: also return :func:`plan_scene`'s result.
    initial_views: the rule of :func:`~matisse_jax.sim.sweep.initial_view`.

  Returns:
    ``planner``, ``seed``, ``views``, ``metrics`` (final object means),
    ``metrics_per_view``, ``stop_reason``, ``plan_time_s`` (mean JAX
    planning seconds per step), ``generator_time_s`` (mean torch seconds per
    object and step), ``episode_s`` and ``compile_s``; with ``return_result``,
    ``(record, plan_scene's result)``.
  """
  _checks.check_choice("planner", planner, tuple(PLANNERS))
  result = plan_scene(scene, arrays, generator, config, planner=planner,
                      first=initial_view(arrays, seed, rule=initial_views),
                      key=jax.random.PRNGKey(seed))
  rows = [view_metrics(arrays, occupancy, result["views"][:t + 1], max_points=max_points)
          for t, occupancy in enumerate(result["occupancy"])]
  per_view = {name: [row[name] for row in rows] for name in METRIC_NAMES}
  record = dict(planner=planner, seed=seed, views=result["views"],
                metrics={name: values[-1] for name, values in per_view.items()},
                metrics_per_view=per_view, stop_reason=result["stop_reason"],
                plan_time_s=result["plan_s"], generator_time_s=result["generator_s"],
                episode_s=result["episode_s"], compile_s=result["compile_s"])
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


def evaluation_fingerprint(specs, planners, seeds, generator, budget, overrides, batch,
                           initial_views: str = "uniform") -> dict:
  """The arguments a resumed evaluation must share with the journal's run.

  ``initial_views`` enters only when it is not the default (journals written
  before it existed stay resumable).
  """
  manifest = getattr(generator, "manifest", {}) or {}
  rule = {} if initial_views == "uniform" else dict(initial_views=initial_views)
  return dict(scenes=[spec.label for spec in specs], planners=list(planners),
              seeds=[int(s) for s in seeds], budget=int(budget), config=dict(overrides or {}),
              batch=int(batch), generator=manifest.get("name", type(generator).__name__),
              weights=manifest.get("checksum"), **rule)


def evaluate(specs: Sequence, planners: Sequence[str], seeds: Sequence[int], *, generator,
             budget: int = 5, overrides: dict | None = None, progress: bool = True,
             max_points: int = DEFAULT_MAX_POINTS, batch: int | None = None,
             journal=None, initial_views: str = "uniform") -> dict:
  """:func:`matisse_jax.app.evaluation.evaluate` with a torch generator in the loop.

  Every planner's episodes (scenes x seeds, in that order) are played in
  chunks of ``batch`` in lockstep (:func:`play`); the planners share one
  cache of view encodings. With a :class:`~matisse_jax.app.journal.Journal`
  each finished chunk is recorded, and chunks it already holds are not
  played again (a resumed run). Runs are listed scene by scene, then
  planner, then seed, as the stand-in's. ``initial_views``: the rule of
  :func:`~matisse_jax.sim.sweep.initial_view`.
  """
  import bridges  # pylint: disable=import-outside-toplevel
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel
  from matisse_jax.app import evaluation  # pylint: disable=import-outside-toplevel

  unknown = [p for p in planners if p not in PLANNERS]
  if unknown:
    raise ValueError(f"--generator trained runs the compiled planners only ({', '.join(PLANNERS)}); "
                     f"not {', '.join(unknown)}")
  batch = bridges.DEFAULT_BATCH if batch is None else batch
  size = min(batch, len(specs) * len(seeds))
  scenes, arrays = [], []
  for spec in tqdm(specs, disable=not progress, unit="scene", file=sys.stderr,
                   dynamic_ncols=True, desc="scenes"):
    scenes.append(spec.build())
    arrays.append(precompute(scenes[-1], progress=False))
  configs = [evaluation.scene_config(a, budget=budget, **(overrides or {})) for a in arrays]
  stacked = stack_scenes(arrays)
  cache = bridges.EncodingCache()
  by_key = {}
  with tqdm(total=len(specs) * len(planners) * len(seeds), disable=not progress, unit="episode",
            file=sys.stderr, dynamic_ncols=True) as bar:
    for planner in planners:
      bar.set_description(planner)
      order = [(s, seed) for s in range(len(specs)) for seed in seeds]
      for c, start in enumerate(range(0, len(order), size)):
        part = order[start:start + size]
        chunk = f"{planner}/{c}"
        rows = None if journal is None else journal.get(chunk)
        if rows is None:
          episodes = [bridges.Episode(
              scene=s, first=initial_view(arrays[s], seed, rule=initial_views),
              key=jax.random.PRNGKey(seed),
              config=s, label=f"scene {specs[s].label}, planner {planner}, seed {seed}")
                      for s, seed in part]
          records, timings = play(scenes, arrays, generator, configs, episodes,
                                  planner=planner, batch=size, cache=cache,
                                  on_done=lambda *_: bar.update(1))
          rows = [dict(scene=specs[s].label, setting=scenes[s].setting,
                       **_record(planner, seed, record,
                                 episode_metrics(stacked, s, record, budget,
                                                 max_points=max_points),
                                 timings["compile_s"]))
                  for (s, seed), record in zip(part, records)]
          if journal is not None:
            journal.append(chunk, rows)
        else:
          bar.update(len(rows))
        for (s, seed), row in zip(part, rows):
          by_key[(s, planner, seed)] = row
  runs = [by_key[(s, planner, seed)] for s in range(len(specs)) for planner in planners
          for seed in seeds]
  return dict(generator=generator_label(generator, [spec.label for spec in specs]), runs=runs,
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
