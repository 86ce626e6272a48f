"""Live observation of an arbitrary camera pose (host side, Embree).

:func:`matisse_jax.sim.precompute` reduces every *candidate* view to arrays
once per scene. A continuous pose (a refined view, a robot's camera) is not
among them, so :func:`observe` renders it on demand and reduces it with the
same code, to the same three quantities as one row of
:class:`~matisse_jax.sim.SceneArrays`: the geometric stand-in evidence
[O, Q], the packed free cells [O, G^3 / 8] and the observed true surface
samples [O, S]. :func:`~matisse_jax.sim.precompute` calls :func:`observe` for
every valid candidate, so the live observation of a candidate equals its
precomputed row bit for bit.

:func:`run_refined_episode` plays a host-driven episode with continuous
poses: each step plans on the candidates with the jit-compiled scoring
(greedy ``matisse-g`` or receding horizon ``matisse-rh``), refines the chosen
view with :func:`~matisse_jax.refine.refine_view`, renders the pose taken
live, and updates memory, carving and occupancy-stability termination as
:func:`~matisse_jax.run_episode` does.

What is a stand-in: the evidence is the geometric model of
:mod:`matisse_jax.sim.evidence` and the reconstruction is space carving, not
a generator's cross-attention and decoding.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from matisse_jax import _checks
from matisse_jax import deprecation
from matisse_jax import refine as refine_lib
from matisse_jax.camera import Camera
from matisse_jax import planning
from matisse_jax.config import PlannerConfig
from matisse_jax.config import check_scalar_config
from matisse_jax.scene_arrays import SceneArrays
from matisse_jax.sim import carving, evidence as evidence_lib, metrics as metrics_lib
from matisse_jax.sim import render as render_lib
from matisse_jax.sim.scene import Scene

REFINED_PLANNERS = ("matisse-g", "matisse-rh")


@dataclasses.dataclass(frozen=True, eq=False)
class ViewObservation:
  """One view reduced to what an episode needs (NumPy arrays, host side).

  O objects, Q tokens per object, G^3 cells per object, S surface samples
  per object.

  Attributes:
    evidence: [O, Q] float32 geometric evidence ``M_v[q]``.
    free_bits: [O, G^3 / 8] uint8 packed cells the view proves empty.
    observed: [O, S] bool true surface samples the view observes (ground
      truth: coverage and the Oracle only).
  """

  evidence: np.ndarray  # [O, Q]
  free_bits: np.ndarray  # [O, G^3 / 8]
  observed: np.ndarray  # [O, S]


@dataclasses.dataclass(frozen=True, eq=False)
class CubeGeometry:
  """The canonical cubes of a scene's objects, as the reductions use them.

  Attributes:
    origin: [O, 3] float32 minimum corner of each cube.
    cell_size: [O] float32 cell edge of the G^3 grid.
    token_size: [O] float32 token edge.
    corners: [O * 8, 3] float64 cube corners (the cast window).
  """

  origin: np.ndarray  # [O, 3]
  cell_size: np.ndarray  # [O]
  token_size: np.ndarray  # [O]
  corners: np.ndarray  # [O * 8, 3]


def cube_geometry(scene: Scene) -> CubeGeometry:
  """The :class:`CubeGeometry` of ``scene`` (as stored in its SceneArrays)."""
  _checks.check_type("scene", scene, Scene)
  objects = scene.objects
  grid = scene.grid_size
  cell_size = np.array([obj.edge / grid for obj in objects], np.float32)
  origin = np.stack([np.asarray(obj.center, np.float64) - obj.edge / 2 for obj in objects])
  token_size = np.array([obj.token_size for obj in objects], np.float32)
  return CubeGeometry(origin=origin.astype(np.float32), cell_size=cell_size,
                      token_size=token_size, corners=scene.cube_corners())


def default_static_margin(scene: Scene) -> float:
  """Two cells of the coarsest grid: the default depth behind static geometry."""
  return 2.0 * float(cube_geometry(scene).cell_size.max())


def render_observation(scene: Scene, camera: Camera, samples, *,
                       reference_distance: float = evidence_lib.DEFAULT_REFERENCE_DISTANCE,
                       static_margin: float | None = None,
                       geometry: CubeGeometry | None = None) -> ViewObservation:
  """Renders one camera of ``scene`` and reduces it to a :class:`ViewObservation`.

  Only the pixels where some object's canonical cube projects are cast; the
  evidence, the carving and the observed samples depend on nothing else.

  Args:
    scene: a :class:`~matisse_jax.sim.Scene`.
    camera: an unbatched :class:`~matisse_jax.Camera` of the scene's image
      size (any pose; e.g. ``scene.camera(view)`` or a refined view).
    samples: [O, S, 3] true surface samples
      (:func:`~matisse_jax.sim.surface_samples`, or ``arrays.samples``).
    reference_distance: ``d_ref`` of the geometric evidence (metres).
    static_margin: depth behind static geometry that cannot hold an object
      (see :mod:`matisse_jax.sim.carving`); defaults to
      :func:`default_static_margin`.
    geometry: the scene's :func:`cube_geometry`, to skip recomputing it.

  Returns:
    The view's :class:`ViewObservation`.
  """
  _checks.check_type("scene", scene, Scene)
  if not isinstance(camera, Camera) or camera.batch_shape != ():
    raise ValueError("camera must be an unbatched Camera")
  if (camera.width, camera.height) != (scene.width, scene.height):
    raise ValueError(f"camera must have the scene's image size {scene.width}x{scene.height}, "
                     f"got {camera.width}x{camera.height}")
  samples = np.asarray(samples, np.float32)
  if samples.ndim != 3 or samples.shape[0] != scene.num_objects or samples.shape[2] != 3:
    raise ValueError(f"samples must have shape ({scene.num_objects}, S, 3), "
                     f"got {samples.shape}")
  if not reference_distance > 0:
    raise ValueError(f"reference_distance must be > 0, got {reference_distance}")
  geometry = cube_geometry(scene) if geometry is None else geometry
  if static_margin is None:
    static_margin = 2.0 * float(geometry.cell_size.max())
  if not static_margin >= 0:
    raise ValueError(f"static_margin must be >= 0, got {static_margin}")
  num_objects = scene.num_objects
  origin_j, cell_j, token_j = (jnp.asarray(a) for a in (geometry.origin, geometry.cell_size,
                                                         geometry.token_size))
  window = render_lib.cube_window(camera, geometry.corners)
  obs = scene.render(camera, window=window)
  free_bits = np.asarray(carving.view_free_cells(
      camera, obs.depth, obs.object_id, origin_j, cell_j, float(static_margin),
      grid_size=scene.grid_size, num_objects=num_objects))
  evidence = np.asarray(evidence_lib.view_evidence(
      camera, np.nan_to_num(obs.points), obs.object_id, obs.cos_incidence, origin_j, token_j,
      token_grid=scene.token_grid, num_objects=num_objects,
      reference_distance=reference_distance))
  observed = evidence_lib.observed_samples(obs.points, obs.object_id, samples,
                                           geometry.cell_size)
  return ViewObservation(evidence=evidence, free_bits=free_bits, observed=observed)


@dataclasses.dataclass(frozen=True, eq=False)
class RefinedEpisode:
  """The outcome of :func:`run_refined_episode` (NumPy arrays, host side).

  B = ``config.budget`` steps, O objects, G^3 cells. Rows after the stop
  hold -1 (``views``), NaN (``positions``, gains, times) or False (``kept``).

  Attributes:
    views: [B] int32 the candidate each step started from (``views[0]`` is
      the initial view).
    positions: [B, 3] float32 the camera centres actually taken.
    kept: [B] bool whether the step took the refined pose (False at step 0).
    true_gains: [B] float32 true score ``IG_scene * w`` (hard visibility)
      of the pose taken, at planning time (NaN at step 0: not planned).
    discrete_gains: [B] float32 true score of the discrete candidate.
    num_views: number of acquired views (the initial one included).
    deltas: [B, O] float32 occupancy change per step (0 at step 0 and for
      frozen objects).
    active: [O] bool objects not frozen at the end.
    carved: [O, G^3] bool final reconstruction.
    metrics: :class:`~matisse_jax.sim.ReconstructionMetrics` of [O] arrays
      (Chamfer in mm and IoU of ``carved``; coverage from the live
      observations of the poses taken).
    metrics_per_view: the same after each view, [B, O] arrays (NaN after
      the stop); its last filled row equals ``metrics``.
    plan_seconds: [B] float64 wall time of planning (scoring the
      candidates and refining) per step (NaN at step 0).
  """

  views: np.ndarray  # [B]
  positions: np.ndarray  # [B, 3]
  kept: np.ndarray  # [B]
  true_gains: np.ndarray  # [B]
  discrete_gains: np.ndarray  # [B]
  num_views: int
  deltas: np.ndarray  # [B, O]
  active: np.ndarray  # [O]
  carved: np.ndarray  # [O, G^3]
  metrics: metrics_lib.ReconstructionMetrics
  metrics_per_view: metrics_lib.ReconstructionMetrics  # [B, O]
  plan_seconds: np.ndarray  # [B]


def observe(*args, **kwargs) -> ViewObservation:
  """Deprecated alias of :func:`render_observation` (the core's ``observe`` plans a step)."""
  deprecation.warn("matisse_jax.sim.observe", "use matisse_jax.sim.render_observation")
  return render_observation(*args, **kwargs)


@functools.partial(jax.jit, static_argnames=("planner", "max_occupied"))
def _plan(state: planning.PlannerState, arrays: SceneArrays, config: PlannerConfig, *, planner,
          max_occupied) -> tuple[planning.ViewChoice, jax.Array, jax.Array]:
  """The planner's choice, and the [O, Q] token occupancy and uncertainty it planned on.

  Computed in one compiled program, so that refinement reads exactly the
  numbers the choice was made on.
  """
  choice = planning.select_view(state, arrays, config, planner=planner,
                                max_occupied=max_occupied)
  return (choice, planning.token_occupancy(state, arrays),
          planning.evidential_token_uncertainty(state, config))


@jax.jit
def _observe(state: planning.PlannerState, view, evidence, free_bits, pose, tau_occ, scene):
  """:func:`~matisse_jax.observe` of a live view (its evidence and carving)."""
  return planning.observe(state, view, evidence, carving.carve(state.occupancy, free_bits),
                          pose=pose, tau_occ=tau_occ, scene=scene)


def _with_camera(scene: planning.PlanningScene, view: int, camera) -> planning.PlanningScene:
  """``scene`` with candidate ``view``'s camera replaced by the pose actually taken."""
  cameras = scene.cameras
  cameras = dataclasses.replace(
      cameras, intrinsics=cameras.intrinsics.at[view].set(camera.intrinsics),
      world_from_camera=cameras.world_from_camera.at[view].set(camera.world_from_camera))
  return dataclasses.replace(scene, cameras=cameras)


class _Recorder:
  """Host-side per-view records of a refined episode (positions, gains, metrics)."""

  def __init__(self, arrays: SceneArrays, budget: int):
    num_objects = arrays.num_objects
    self.arrays = arrays
    self.views = np.full(budget, -1, np.int32)
    self.positions = np.full((budget, 3), np.nan, np.float32)
    self.kept = np.zeros(budget, bool)
    self.true_gains = np.full(budget, np.nan, np.float32)
    self.discrete_gains = np.full(budget, np.nan, np.float32)
    self.plan_seconds = np.full(budget, np.nan)
    self.observed = np.zeros((budget,) + tuple(arrays.observed.shape[1:]), bool)
    self.per_view = {name: np.full((budget, num_objects), np.nan, np.float32)
                     for name in metrics_lib.METRIC_NAMES}
    self._nothing = jnp.zeros(arrays.num_candidates, bool)

  def view_taken(self, step: int, view: int, position, observed, carved) -> None:
    """Records view ``step``: its pose, its observed samples, the metrics after it."""
    self.views[step], self.positions[step], self.observed[step] = view, position, observed
    # Chamfer and IoU of the carving; coverage from the live observations.
    quality = metrics_lib.reconstruction_metrics(self.arrays, carved, self._nothing, masks=False)
    self.per_view["chamfer_mm"][step] = np.asarray(quality.chamfer_mm)
    self.per_view["iou"][step] = np.asarray(quality.iou)
    # Masks from the candidates whose index no view has taken yet.
    taken = self._nothing.at[jnp.asarray(self.views[:step + 1])].set(True)
    self.per_view["mask_iou"][step] = np.asarray(
        metrics_lib.mask_iou(self.arrays, jnp.asarray(carved), taken))
    self.per_view["coverage"][step] = np.mean(np.any(self.observed[:step + 1], axis=0), axis=-1)

  def episode(self, state: planning.PlannerState) -> RefinedEpisode:
    num_views = int(state.step)
    metrics = metrics_lib.ReconstructionMetrics(
        **{name: values[num_views - 1].copy() for name, values in self.per_view.items()})
    return RefinedEpisode(
        views=self.views, positions=self.positions, kept=self.kept,
        true_gains=self.true_gains, discrete_gains=self.discrete_gains, num_views=num_views,
        deltas=np.asarray(state.deltas), active=np.asarray(state.active),
        carved=np.asarray(state.occupancy), metrics=metrics,
        metrics_per_view=metrics_lib.ReconstructionMetrics(**self.per_view),
        plan_seconds=self.plan_seconds)


def _check_refined_episode(scene, arrays, config, planner, initial_view, space, max_occupied):
  _checks.check_type("scene", scene, Scene)
  _checks.check_type("arrays", arrays, SceneArrays)
  check_scalar_config(config)
  _checks.check_choice("planner", planner, REFINED_PLANNERS)
  if arrays.num_candidates != scene.num_candidates or arrays.num_objects != scene.num_objects:
    raise ValueError("arrays must be the precomputed arrays of scene")
  initial_view = _checks.check_static_int("initial_view", initial_view, minimum=0)
  if initial_view >= arrays.num_candidates or not bool(arrays.valid[initial_view]):
    raise ValueError(f"initial_view must be the index of a valid candidate in "
                     f"[0, {arrays.num_candidates}), got {initial_view}")
  space = refine_lib.action_space(scene) if space is None else space
  total = arrays.num_objects * arrays.num_tokens
  max_occupied = _checks.check_static_int(
      "max_occupied", total if max_occupied is None else max_occupied, minimum=1)
  return initial_view, space, max_occupied


def run_refined_episode(scene: Scene, arrays: SceneArrays, config: PlannerConfig, *,
                        initial_view: int, refine: bool = True, planner: str = "matisse-g",
                        space: refine_lib.ActionSpace | None = None, key=None,
                        steps: int = refine_lib.DEFAULT_STEPS,
                        learning_rate: float = refine_lib.DEFAULT_LEARNING_RATE,
                        max_occupied: int | None = None) -> RefinedEpisode:
  """Plays one episode with continuous view refinement (host-driven loop).

  Step 0 acquires ``initial_view``. Each later step: choose a candidate
  with ``planner`` on the acquired evidence (the exploration factor counts
  the poses actually taken), refine it with
  :func:`~matisse_jax.refine.refine_view` (when ``refine``), render the pose
  taken with :func:`observe`, and play :func:`~matisse_jax.observe` (memory,
  carving and occupancy-stability termination of the active objects; frame
  id: the candidate index). The candidate a step started from counts as
  acquired. The episode stops at the budget, when every object is frozen or
  when no valid candidate is left. With ``refine=False`` it takes the same
  views as ``run_episode(arrays, config, initial_view=..., planner=planner)``.

  Args:
    scene: the :class:`~matisse_jax.sim.Scene` (rendered live).
    arrays: its :class:`~matisse_jax.sim.SceneArrays` (``precompute(scene)``).
    config: scalar :class:`~matisse_jax.PlannerConfig`.
    initial_view: index of a valid candidate.
    refine: refine each chosen view (False: the discrete planner, rendered live).
    planner: ``"matisse-g"`` (greedy) or ``"matisse-rh"`` (receding horizon).
    space: the :class:`~matisse_jax.ActionSpace`; defaults to
      :func:`~matisse_jax.action_space` of ``scene``.
    key: ignored (both planners are deterministic); accepted so that the
      call matches :func:`~matisse_jax.run_episode`'s.
    steps: Adam steps of the refinement.
    learning_rate: Adam learning rate as a fraction of ``space.scale``.
    max_occupied: static bound on the buffer's tokens (default ``O * Q``).

  Returns:
    A :class:`RefinedEpisode`.
  """
  del key
  initial_view, space, max_occupied = _check_refined_episode(
      scene, arrays, config, planner, initial_view, space, max_occupied)
  geometry = cube_geometry(scene)
  samples = np.asarray(arrays.samples)
  record = _Recorder(arrays, config.budget)

  def take(state, view: int, camera, position):
    row = render_observation(scene, camera, samples, geometry=geometry)
    state = _observe(state, jnp.int32(view), jnp.asarray(row.evidence),
                     jnp.asarray(row.free_bits), jnp.asarray(position, jnp.float32),
                     config.tau_occ, _with_camera(arrays.planning_scene, view, camera))
    record.view_taken(int(state.step) - 1, view, position, row.observed, state.occupancy)
    return state

  state = planning.init_state(arrays, memory_depth=config.memory_depth, budget=config.budget)
  state = take(state, initial_view, scene.camera(initial_view),
               np.asarray(arrays.positions[initial_view]))
  while not bool(state.done):
    step = int(state.step)
    start = time.perf_counter()
    choice, occupied, uncertainty = _plan(state, arrays, config, planner=planner,
                                          max_occupied=max_occupied)
    view = int(choice.view)
    if view < 0:
      break
    camera, position, gain = scene.camera(view), np.asarray(arrays.positions[view]), choice.score
    if refine:
      result = refine_lib.refine_view(
          arrays, occupied=occupied, uncertainty=uncertainty, active=state.active,
          acquired=state.poses, acquired_mask=state.taken, start=arrays.positions[view],
          config=config, space=space, steps=steps, learning_rate=learning_rate,
          max_occupied=max_occupied)
      record.kept[step] = bool(result.kept)
      if record.kept[step]:
        camera, position, gain = result.camera, np.asarray(result.position), result.gain
    record.plan_seconds[step] = time.perf_counter() - start
    record.true_gains[step], record.discrete_gains[step] = float(gain), float(choice.score)
    state = take(state, view, camera, position)
  return record.episode(state)
