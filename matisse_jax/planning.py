"""The planning step: one state, small pure sub-steps, a registry of planners.

Every driver of the library (:func:`~matisse_jax.run_episode`, the live and
refined episodes of the simulator, keyframe selection, the robot loop, the
torch bridge) and a user's own loop (their renderer, their generator) plays
the same step on a :class:`PlannerState`::

    state = init_state(scene, memory_depth=5, budget=5, occupancy=grid)
    state = observe(state, first_view, evidence, occupancy, pose=..., tau_occ=0.1)
    while not state.done:
      choice = select_view(state, scene, config, planner="matisse-g")
      evidence, occupancy = my_generator(choice.view)   # [O, Q], [O, G^3]
      state = observe(state, choice.view, evidence, occupancy, pose=...,
                      tau_occ=config.tau_occ, occluders=choice.occluders)

The sub-steps (see docs/math.md for the equations):

* observe: :func:`observe` inserts the view's evidence into the memory of
  every active object, replaces its reconstruction, measures the occupancy
  change and freezes the objects that changed by less than ``tau_occ``
  (termination, :func:`update_active`).
* candidate scores: :func:`candidate_gains` (the planner's gain of every
  candidate), :func:`exploration` (the factor ``w(c; S)``) and
  :func:`candidate_scores` (their product, the one-step score).
* selection: :func:`select_view`, greedy on the scores or the receding-horizon
  search on the gains, or a uniform draw, as the planner's entry says.

A planner is a :class:`Planner` value (its gain, its search, its static
options); :data:`PLANNERS` names the built-in ones, and :func:`register_planner`
adds a name. Every ``planner=`` takes a name or a value.

Everything here is pure and jit-able: no Python loops over tokens, candidates
or branches, and no checks (the public entry points, e.g. ``run_episode``,
check their inputs once). ``vmap`` over states, scenes or configurations.
The exported functions are ``jax.jit``-compiled, so a loop of the user's own
that calls them one by one dispatches one compiled program per call (with
its static arguments, and the scene's and config's static fields, as keys)
instead of one per array operation; inside a caller's ``jit`` they inline.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from matisse_jax import _checks
from matisse_jax import occupancy as occupancy_lib
from matisse_jax import occupancy_map
from matisse_jax import scoring
from matisse_jax import search
from matisse_jax import termination
from matisse_jax import visibility as visibility_lib
from matisse_jax.camera import Camera
from matisse_jax.config import PlannerConfig
from matisse_jax.memory import EvidenceMemory
from matisse_jax.memory import memory_init
from matisse_jax.memory import accumulated_evidence_unchecked
from matisse_jax.memory import memory_update_unchecked
from matisse_jax.memory import memory_vote_unchecked
from matisse_jax.uncertainty import evidential_uncertainty
from matisse_jax.visibility import exposed_tokens


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class PlanningScene:
  """What a planner knows of a scene: candidate views and token layout (a pytree).

  N candidates, O objects, Q = T^3 tokens per object, G^3 reconstruction
  cells per object. Build it from your own geometry (no simulator needed);
  the simulator's :class:`~matisse_jax.SceneArrays` is a subclass that adds
  the precomputed observations and the ground truth (``arrays.planning_scene``
  drops them).

  Attributes:
    positions: [N, 3] float32 candidate camera centres.
    cameras: :class:`~matisse_jax.Camera` of batch shape [N].
    valid: [N] bool, candidates the planner may choose.
    token_centers: [O, Q, 3] float32 token centres (world coordinates).
    token_size: [O] float32 token edge lengths.
    target: [3] float32 the point the cameras look at (the centre of the
      angular pose distance).
    metric: static pose distance, ``"euclidean"`` or ``"angular"``.
    grid_size: static G, the edge of the reconstruction grid.
    token_grid: static T, the edge of the token grid (divides G).
    object_mask: [O] bool real (not padded) objects, or None (all real).
    occluder_boxes: [K, 2, 3] float32 (min, max) corners of the static boxes
      (table top, walls, furniture) that occlude the tokens in every gain, or
      None (nothing static). They are never gain.
  """

  positions: jax.Array  # [N, 3]
  cameras: Camera  # [N]
  valid: jax.Array  # [N]
  token_centers: jax.Array  # [O, Q, 3]
  token_size: jax.Array  # [O]
  target: jax.Array  # [3]
  metric: str = dataclasses.field(metadata=dict(static=True))
  grid_size: int = dataclasses.field(metadata=dict(static=True))
  token_grid: int = dataclasses.field(metadata=dict(static=True))
  object_mask: jax.Array | None = None  # [O]
  occluder_boxes: jax.Array | None = None  # [K, 2, 3]

  @property
  def num_candidates(self) -> int:
    return self.positions.shape[0]

  @property
  def num_objects(self) -> int:
    return self.token_centers.shape[0]

  @property
  def num_tokens(self) -> int:
    return self.token_grid ** 3

  @property
  def num_cells(self) -> int:
    return self.grid_size ** 3

  @property
  def real_objects(self) -> jax.Array:
    """[O] bool, the real (not padded) objects."""
    if self.object_mask is None:
      return jnp.ones(self.num_objects, bool)
    return jnp.asarray(self.object_mask)

  @property
  def planning_scene(self) -> "PlanningScene":
    """Itself (as ``SceneArrays.planning_scene``)."""
    return self


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class PlannerState:
  """An episode between two planning steps (a pytree; leading axes under ``vmap``).

  B = budget views, O objects, N candidates, Q tokens, G^3 cells, D memory
  slots.

  Attributes:
    memory: :class:`~matisse_jax.EvidenceMemory` with fields [O, Q, D], the
      evidence memory of every object.
    occupancy: [O, G^3] bool the current reconstruction of every object
      (the stand-in's carved grid, or a generator's decoded occupancy).
    acquired: [N] bool the candidates acquired (never chosen again).
    poses: [B, 3] float32 the camera centres taken, in order (rows past
      ``step`` are 0); the exploration factor measures distances to them.
    active: [O] bool objects still reconstructed (not frozen).
    step: [] int32 views acquired so far.
    done: [] bool the episode has stopped (budget spent, every object
      frozen, or no candidate left); later steps change nothing.
    views: [B] int32 acquired candidates in order, -1 where none.
    deltas: [B, O] float32 occupancy change of each object at each step (0 at
      step 0, for frozen objects and after the stop).
    updated: [B, O] bool the objects each view updated.
    max_occluders: [] int32 the most occluding tokens a depth buffer had
      to hold at a planning step (see ``EpisodeResult.max_occluders``).
    mapped: [O, Q] bool the occupancy baselines' persistent map: token cells
      (free or occupied) some view taken has seen through the reconstruction
      as it stood then (:mod:`~matisse_jax.occupancy_map`); kept when
      :func:`observe` is given the scene.
  """

  memory: EvidenceMemory  # [O, Q, D]
  occupancy: jax.Array  # [O, G^3]
  acquired: jax.Array  # [N]
  poses: jax.Array  # [B, 3]
  active: jax.Array  # [O]
  step: jax.Array  # []
  done: jax.Array  # []
  views: jax.Array  # [B]
  deltas: jax.Array  # [B, O]
  updated: jax.Array  # [B, O]
  max_occluders: jax.Array  # []
  mapped: jax.Array  # [O, Q]

  @property
  def budget(self) -> int:
    """B, the most views of the episode (the initial one included)."""
    return self.views.shape[-1]

  @property
  def taken(self) -> jax.Array:
    """[B] bool, the rows of ``poses`` and ``views`` that hold a view."""
    return self.views >= 0


@functools.partial(jax.jit, static_argnames=("memory_depth", "budget"))
def init_state(scene: PlanningScene, *, memory_depth: int, budget: int,
               occupancy: ArrayLike | None = None) -> PlannerState:
  """The state before any view: empty memories, every real object active.

  Args:
    scene: a :class:`PlanningScene` (or :class:`~matisse_jax.SceneArrays`).
    memory_depth: static D, evidence slots per token.
    budget: static B, the most views (the first one included).
    occupancy: [O, G^3] bool initial reconstruction; default: every cell of
      a real object occupied (nothing seen yet, the stand-in's start),
      padded objects empty (they occlude nothing).

  Returns:
    A :class:`PlannerState` at step 0.
  """
  real = scene.real_objects
  num_objects = scene.num_objects
  if occupancy is None:
    occupancy = jnp.broadcast_to(real[:, None], (num_objects, scene.num_cells))
  empty = memory_init(scene.num_tokens, memory_depth)
  memory = jax.tree_util.tree_map(
      lambda x: jnp.broadcast_to(x, (num_objects,) + x.shape), empty)
  return PlannerState(
      memory=memory, occupancy=jnp.asarray(occupancy, bool),
      acquired=jnp.zeros(scene.num_candidates, bool),
      poses=jnp.zeros((budget, 3), jnp.float32), active=real, step=jnp.int32(0),
      done=jnp.asarray(False), views=jnp.full(budget, -1, jnp.int32),
      deltas=jnp.zeros((budget, num_objects), jnp.float32),
      updated=jnp.zeros((budget, num_objects), bool), max_occluders=jnp.int32(0),
      mapped=jnp.zeros((num_objects, scene.num_tokens), bool))


@jax.jit
def update_active(active: ArrayLike, deltas: ArrayLike, updated: ArrayLike, *, tau_occ: ArrayLike,
                  has_previous: ArrayLike) -> jax.Array:
  """Occupancy-stability termination: freeze the objects that stopped changing.

  The stability test is :func:`~matisse_jax.is_stable`'s (``has_previous and
  Delta < tau_occ``), applied to the changes ``deltas`` already measured.

  Args:
    active: [O] bool objects active before the view.
    deltas: [O] float32 occupancy change the view caused.
    updated: [O] bool objects the view updated.
    tau_occ: scalar threshold; an object freezes when ``Delta < tau_occ``.
    has_previous: [] bool, a previous reconstruction exists (False for the
      first view, which never freezes anything).

  Returns:
    [O] bool objects still active.
  """
  stable = termination.stable_change_unchecked(deltas, tau_occ=tau_occ, has_previous=has_previous)
  return active & ~(updated & stable)


@jax.jit
def observe(state: PlannerState, view: ArrayLike, evidence: ArrayLike, occupancy: ArrayLike, *,
            pose: ArrayLike, tau_occ: ArrayLike, occluders: ArrayLike = 0,
            freezable: ArrayLike | None = None,
            scene: PlanningScene | None = None) -> PlannerState:
  """The state after acquiring ``view``: memory, reconstruction, termination.

  The view updates the active objects only: their memories take the view's
  evidence (frame id ``view``) and their reconstruction becomes
  ``occupancy``; frozen objects keep theirs. A ``view`` of -1 (no candidate
  left) or a finished state stops the episode and changes nothing else.

  Args:
    state: the :class:`PlannerState` before the view.
    view: [] int candidate index (-1: none).
    evidence: [O, Q] float32 the view's evidence ``M_v[q]`` per object.
    occupancy: [O, G^3] bool the reconstruction after the view (e.g.
      :func:`~matisse_jax.carve` of ``state.occupancy``, or a generator's
      decoded grid).
    pose: [3] float camera centre taken (exploration distances).
    tau_occ: scalar occupancy-stability threshold.
    occluders: [] int the depth buffer's occluder count of the planning step
      that chose the view (its running maximum is kept).
    freezable: [O] bool the objects the termination test may freeze, or None
      (every object). The view still updates every active object; the
      multi-group episode (:func:`~matisse_jax.run_grouped_episode`) freezes
      only the objects of the group being reconstructed.
    scene: the :class:`PlanningScene` of ``view``, or None. With it, the
      view's camera also maps the cells it sees through the new
      reconstruction into ``state.mapped``, the map of the occupancy
      baselines (``"occupancy-f"``, ``"occupancy-rh"``); without it the map
      stays as it was. Every driver of the library passes it.

  Returns:
    The next :class:`PlannerState`.
  """
  evidence = jnp.asarray(evidence, state.memory.evidence.dtype)
  index = jnp.reshape(jnp.maximum(jnp.asarray(view, jnp.int32), 0), (1,))
  update = jax.vmap(memory_update_unchecked, in_axes=(0, 0, None))
  memory = update(state.memory, evidence[:, None, :], index)
  return _take_view(state, view, memory, occupancy, pose=pose, tau_occ=tau_occ,
                    occluders=occluders, freezable=freezable, scene=scene)


@jax.jit
def observe_views(state: PlannerState, view: ArrayLike, evidence: ArrayLike, occupancy: ArrayLike,
                  *, pose: ArrayLike, tau_occ: ArrayLike, occluders: ArrayLike = 0,
                  freezable: ArrayLike | None = None,
                  scene: PlanningScene | None = None) -> PlannerState:
  """:func:`observe` for a generator that re-reads every view taken so far.

  A multi-view generator (a torch generator in the loop, SAM 3D's
  sparse-structure stage) gives at every step the evidence of all views
  acquired so far, and Stream3D's mass-relative evidence of an earlier view
  changes when a view is added. So the memory of every object the view
  updates is rebuilt from those rows (frame ids: the views in acquisition
  order, this one last), instead of inserting one row; everything else
  (reconstruction, termination, the record of the views) is :func:`observe`'s.
  With one view this is :func:`observe`.

  Args:
    state: the :class:`PlannerState` before the view.
    view: [] int candidate index (-1: none).
    evidence: [O, B, Q] float32 each object's evidence of every view taken,
      this one included: row ``i < state.step`` is ``state.views[i]``'s, row
      ``state.step`` this view's; later rows are ignored (B = the budget).
    occupancy: [O, G^3] bool the reconstruction after the view.
    pose, tau_occ, occluders, freezable, scene: as in :func:`observe`.

  Returns:
    The next :class:`PlannerState`.
  """
  num_tokens, depth = state.memory.evidence.shape[-2:]
  row = jnp.minimum(state.step, state.budget - 1)
  frames = state.views.at[row].set(jnp.asarray(view, jnp.int32))
  frames = jnp.where(jnp.arange(state.budget) <= state.step, frames, -1)
  empty = memory_init(num_tokens, depth, state.memory.evidence.dtype)
  evidence = jnp.asarray(evidence, state.memory.evidence.dtype)
  memory = jax.vmap(lambda rows: memory_update_unchecked(empty, rows, frames))(evidence)
  return _take_view(state, view, memory, occupancy, pose=pose, tau_occ=tau_occ,
                    occluders=occluders, freezable=freezable, scene=scene)


def _mapped_after(state: PlannerState, scene: PlanningScene | None, view, occupancy,
                  take) -> jax.Array:
  """[O, Q] bool ``state.mapped`` with the cells ``view`` sees through ``occupancy`` added."""
  if scene is None:
    return state.mapped
  tokens = occupancy_lib.token_occupancy_unchecked(occupancy, grid_size=scene.grid_size,
                                                   token_grid=scene.token_grid)
  mapped = occupancy_map.integrate_view(
      state.mapped, scene.cameras[jnp.maximum(view, 0)], tokens, scene.token_centers,
      scene.token_size, scene.occluder_boxes, token_grid=scene.token_grid)
  return jnp.where(take, mapped, state.mapped)


def _take_view(state: PlannerState, view, new_memory: EvidenceMemory, occupancy, *, pose,
               tau_occ, occluders, freezable, scene=None) -> PlannerState:
  """The state after ``view``, the updated objects' memories replaced by ``new_memory``."""
  view = jnp.asarray(view, jnp.int32)
  occupancy = jnp.asarray(occupancy, bool)
  take = ~state.done & (view >= 0)
  index = jnp.maximum(view, 0)
  update = state.active & take
  memory = jax.tree_util.tree_map(
      lambda new, old: jnp.where(update.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
      new_memory, state.memory)
  occupancy = jnp.where(update[:, None], occupancy, state.occupancy)
  has_previous = state.step > 0
  change = termination.occupancy_change_unchecked(state.occupancy, occupancy, batch_dims=1)
  delta = jnp.where(update & has_previous, change, 0.0)
  testable = update if freezable is None else update & jnp.asarray(freezable, bool)
  active = update_active(state.active, delta, testable, tau_occ=tau_occ,
                         has_previous=has_previous)
  step = state.step + take.astype(jnp.int32)
  row = jnp.minimum(state.step, state.budget - 1)

  def record(values, value):
    return values.at[row].set(jnp.where(take, value, values[row]))

  return PlannerState(
      memory=memory, occupancy=occupancy,
      acquired=state.acquired.at[index].set(state.acquired[index] | take),
      poses=record(state.poses, jnp.asarray(pose, jnp.float32)), active=active, step=step,
      done=state.done | ~take | ~jnp.any(active) | (step >= state.budget),
      views=record(state.views, view), deltas=record(state.deltas, delta),
      updated=record(state.updated, update),
      max_occluders=jnp.maximum(state.max_occluders,
                                jnp.where(state.done, 0, occluders).astype(jnp.int32)),
      mapped=_mapped_after(state, scene, view, occupancy, take))


# --- Candidate scores --------------------------------------------------------------


def token_occupancy(state: PlannerState, scene: PlanningScene) -> jax.Array:
  """[O, Q] bool token occupancy of the state's reconstruction (max-pool of the cells)."""
  return occupancy_lib.token_occupancy_unchecked(state.occupancy, grid_size=scene.grid_size,
                                                 token_grid=scene.token_grid)


def voted_evidence(state: PlannerState, config: PlannerConfig) -> jax.Array:
  """[O, Q] accumulated evidence ``E_t[q]`` over the voted views ``V*_t`` (Eq. 3).

  Each object's memory votes its ``config.num_selected`` (K) frames
  (:func:`~matisse_jax.memory_vote`) and each token sums its retained slots
  of those frames. While the memory holds at most K distinct frames (every
  episode of at most K views) this is the sum of every retained slot.
  """
  num_frames = state.acquired.shape[0]
  votes = jax.vmap(lambda memory: memory_vote_unchecked(memory, config.num_selected,
                                                        num_frames))(state.memory)
  return accumulated_evidence_unchecked(state.memory, votes)


def evidential_token_uncertainty(state: PlannerState, config: PlannerConfig) -> jax.Array:
  """[O, Q] evidential uncertainty ``U = 1 / (1 + E / alpha)`` of the voted evidence (Eq. 5)."""
  return evidential_uncertainty(voted_evidence(state, config), config.alpha)


@functools.partial(jax.jit, static_argnames=("max_occupied",))
def observed_tokens(state: PlannerState, scene: PlanningScene, *,
                    max_occupied: int | None = None) -> jax.Array:
  """[O, Q] bool tokens of the current reconstruction that an acquired view sees.

  The occupancy baselines' notion of "observed": geometric, the same for
  every generator. Each acquired candidate's camera renders the current
  token occupancy (every object and the static boxes occlude; one buffer per object),
  so a token counts as observed when some view taken so far sees it as the
  reconstruction stands now. Evidence is not read: a learned generator's
  attention gives every token some evidence from any view, which would mark
  everything observed after the first view.

  Args:
    state: the :class:`PlannerState` (its ``views`` are the acquired candidates).
    scene: the :class:`PlanningScene` of those candidates.
    max_occupied: static bound on the depth buffer's occluders (default
      ``O * Q``, which drops none).
  """
  return _seen_tokens(state, scene, state.views, max_occupied=max_occupied)


def _seen_tokens(state: PlannerState, scene: PlanningScene, views: jax.Array, *,
                 max_occupied: int | None) -> jax.Array:
  """[O, Q] bool tokens of the state's reconstruction that one of ``views`` [B] (-1: none) sees."""
  occupied = token_occupancy(state, scene)
  grid = scene.token_grid
  occluders = exposed_tokens(occupied.reshape(-1, grid, grid, grid)).reshape(-1)
  num_points = occluders.shape[0]
  sizes = jnp.broadcast_to(jnp.reshape(scene.token_size, (-1, 1)), occupied.shape).reshape(-1)
  cameras = scene.cameras[jnp.maximum(views, 0)]  # [B]
  num_objects = occupied.shape[0]
  index, visible = visibility_lib.compact_visibility(
      cameras, scene.token_centers.reshape(-1, 3), occluders, sizes, scene.occluder_boxes,
      visibility_lib.object_blocks(num_objects, occupied.shape[1]), max_occupied=max_occupied,
      buffer_size=visibility_lib.DEFAULT_BUFFER_SIZE,
      splats=visibility_lib.resolve_splats(None, max_occupied or num_points),
      num_objects=num_objects)
  seen = jnp.any(visible & (views >= 0)[:, None], axis=0)  # [M]
  # Unused compact slots carry index P and land in the dropped last entry.
  observed = jnp.zeros(num_points + 1, bool).at[index].max(seen)[:num_points]
  return observed.reshape(occupied.shape)


@functools.partial(jax.jit, static_argnames=("max_occupied",))
def seen_objects(state: PlannerState, scene: PlanningScene, view: ArrayLike, *,
                 max_occupied: int | None = None) -> jax.Array:
  """[O] bool objects of which a view taken so far, or ``view``, sees an occupied token.

  What the termination test may freeze: an object that no view has seen does
  not change, so it would pass the stability test and freeze unseen. Pass
  ``freezable=seen_objects(state, scene, view)`` (and any other condition)
  to :func:`observe`. Seen is judged by the planner's visibility on the
  reconstruction as it stands before ``view`` (every object and the static
  boxes occlude), the notion of :func:`observed_tokens`.

  Args:
    state: the :class:`PlannerState` before the view.
    scene: the :class:`PlanningScene`.
    view: [] int the candidate about to be taken (-1: none).
    max_occupied: static bound on the depth buffer's occluders (default
      ``O * Q``, which drops none).
  """
  row = jnp.minimum(state.step, state.budget - 1)
  views = state.views.at[row].set(jnp.where(state.done, state.views[row],
                                            jnp.asarray(view, jnp.int32)))
  return jnp.any(_seen_tokens(state, scene, views, max_occupied=max_occupied), axis=1)


def unobserved_tokens(state: PlannerState, scene: PlanningScene, *,
                      max_occupied: int | None = None) -> jax.Array:
  """[O, Q] float32 1 on tokens no acquired view sees (:func:`observed_tokens`), 0 elsewhere."""
  return (~observed_tokens(state, scene, max_occupied=max_occupied)).astype(jnp.float32)


def visible_uncertainty_gains(scene: PlanningScene, occupied, uncertainty, active, *,
                              max_occupied: int, **visibility) -> tuple[jax.Array, jax.Array]:
  """[N] object-balanced sums of ``U`` over the tokens each candidate sees, and [] occluders.

  The depth buffer holds the exposed occupied tokens of every object
  (interior tokens are never seen first, so dropping them is exact) and the
  scene's static boxes occlude them. ``visibility``: the depth buffer's
  static options (``buffer_size``, ``splats``) of
  :func:`~matisse_jax.scene_gains`.
  """
  grid = scene.token_grid
  occluders = exposed_tokens(occupied.reshape(-1, grid, grid, grid)).reshape(occupied.shape)
  gains = scoring.scene_gains(scene.cameras, scene.token_centers, occupied, uncertainty, active,
                              token_size=scene.token_size, occluders=occluders,
                              occluder_boxes=scene.occluder_boxes, max_occupied=max_occupied,
                              **visibility)
  return gains, jnp.sum(occluders).astype(jnp.int32)


def evidential_gains(state, scene, config, *, max_occupied, **visibility):
  """Matisse's gain: the object-balanced sum of ``U`` over the visible tokens (Eq. 7).

  ``visibility``: static options of the depth buffer (``buffer_size``, ``splats``).
  """
  return visible_uncertainty_gains(scene, token_occupancy(state, scene),
                                   evidential_token_uncertainty(state, config), state.active,
                                   max_occupied=max_occupied, **visibility)


def unobserved_gains(state, scene, config, *, max_occupied):
  """The coverage planners' gain: visible occupied tokens no acquired view sees."""
  del config
  return visible_uncertainty_gains(scene, token_occupancy(state, scene),
                                   unobserved_tokens(state, scene, max_occupied=max_occupied),
                                   state.active, max_occupied=max_occupied)


def unmapped_gains(state, scene, config, *, max_occupied):
  """The occupancy baselines' gain: unmapped cells a candidate sees (NBVP's volumetric gain).

  Counted over the active objects' token cells, through the token occupancy
  of the reconstruction (:func:`~matisse_jax.occupancy_map.unmapped_gains`).
  """
  del config, max_occupied
  gains = occupancy_map.unmapped_gains(scene.cameras, state.mapped, token_occupancy(state, scene),
                                       state.active, scene.token_centers, scene.token_size,
                                       scene.occluder_boxes, token_grid=scene.token_grid)
  return gains, jnp.int32(0)


def last_pose(state: PlannerState) -> tuple[jax.Array, jax.Array]:
  """[3] the centre of the last view taken and [] bool whether there is one."""
  return state.poses[jnp.clip(state.step - 1, 0, state.budget - 1)], state.step > 0


def path_discounted_unmapped_gains(state, scene, config, *, max_occupied):
  """Occupancy-F's score: :func:`unmapped_gains` times NBVP's ``exp(-0.25 * path metres)``."""
  gains, occluders = unmapped_gains(state, scene, config, max_occupied=max_occupied)
  start, has_start = last_pose(state)
  return gains * occupancy_map.path_discount(scene.positions, start, has_start), occluders


def uniform_gains(state, scene, config, *, max_occupied):
  """A gain of 1 for every candidate: the score is the exploration factor alone."""
  del state, config, max_occupied
  return jnp.ones(scene.num_candidates, jnp.float32), jnp.int32(0)


def coverage_gains(state, scene, config, *, max_occupied):
  """The oracle's gain: true surface samples a candidate observes that no view has.

  Reads ground truth (``scene.observed``, [N, O, S]): needs a
  :class:`~matisse_jax.SceneArrays`.
  """
  del config, max_occupied
  seen = jnp.any(scene.observed & state.acquired[:, None, None], axis=0)  # [O, S]
  gains = jnp.sum(scene.observed & ~seen[None], axis=(1, 2)).astype(jnp.float32)
  return gains, jnp.int32(0)


SEARCHES = ("greedy", "receding-horizon", "random", "random-walk", "path-cost-horizon")
RANDOM_SEARCHES = ("random", "random-walk")
"""The searches that draw the view (they need a key and have no gains)."""
RANDOM_WALK_NEIGHBOURS = 4
"""A random-walk step draws among this many allowed candidates nearest the last view."""

GainFunction = Callable[..., tuple[jax.Array, jax.Array]]


class Planner(NamedTuple):
  """A planner, as a value: its gain, its search and its static options (hashable).

  The registry :data:`PLANNERS` names the built-in ones; every function that
  takes ``planner=`` takes a name or a value, e.g.
  ``PLANNERS["matisse-g"].with_options(max_occupied=256)``, which the
  planning step reads instead of separate static arguments.

  Attributes:
    gains: ``gains(state, scene, config, *, max_occupied) -> ([N] gains, []
      occluders)``, the planner's gain of every candidate; None for the
      random searches.
    explore: whether the score multiplies the gain by the exploration
      factor ``w(c; S)`` (the receding-horizon search always does).
    search: ``"greedy"`` (best score), ``"receding-horizon"`` (the first view
      of the best discounted branch, :func:`~matisse_jax.receding_horizon`),
      ``"random"`` (uniform over the allowed candidates; needs a key) or
      ``"random-walk"`` (uniform over the :data:`RANDOM_WALK_NEIGHBOURS`
      allowed candidates whose centres lie nearest the last view's; the first
      step after no view is uniform; needs a key) or ``"path-cost-horizon"``
      (the first view of the best branch under NBVP's path-discounted gain,
      :func:`~matisse_jax.occupancy_map.path_cost_horizon`, from the last view).
    description: one line for the docs and the CLI.
    version: the version of the entry's definition; it changes when a name
      comes to mean another planner, and result files record it.
    max_occupied: static bound on the depth buffer's occluders, or None
      (``O * Q``, which drops none; see :func:`~matisse_jax.scene_gains`).
    method: static method of the receding-horizon search
      (:func:`~matisse_jax.receding_horizon`).
  """

  gains: GainFunction | None
  explore: bool
  search: str
  description: str = ""
  version: int = 1
  max_occupied: int | None = None
  method: str = "auto"

  def with_options(self, *, max_occupied: int | None = None,
                   method: str | None = None) -> "Planner":
    """This planner with the given static options set (None keeps an option).

    Raises:
      ValueError: on a ``max_occupied`` that is not a Python int >= 1 or an
        unknown ``method``.
    """
    planner = self
    if max_occupied is not None:
      planner = planner._replace(
          max_occupied=_checks.check_static_int("max_occupied", max_occupied, minimum=1))
    if method is not None:
      _checks.check_choice("method", method, search.METHODS)
      planner = planner._replace(method=method)
    return planner


_REGISTRY: dict[str, Planner] = {
    "matisse-g": Planner(evidential_gains, True, "greedy",
                         "greedy on IG_scene(c) * w(c; S)"),
    "matisse-rh": Planner(evidential_gains, True, "receding-horizon",
                          "receding-horizon search on the evidential gains"),
    "random": Planner(None, False, "random", "uniform over the allowed candidates"),
    "random-walk": Planner(None, False, "random-walk",
                           "uniform over the 4 allowed candidates nearest the last view"),
    "occupancy-f": Planner(path_discounted_unmapped_gains, False, "greedy",
                           "greedy on the unmapped cells of the predicted-occupancy map a view "
                           "sees, times exp(-0.25 * metres) (Bircher et al. 2016)", version=2),
    "occupancy-rh": Planner(unmapped_gains, False, "path-cost-horizon",
                            "the first view of the best branch of path-discounted unmapped "
                            "cells (Bircher et al. 2016)", version=2),
    "coverage-f": Planner(unobserved_gains, True, "greedy",
                          "greedy on visible occupied tokens no acquired view sees, times w"),
    "coverage-rh": Planner(unobserved_gains, True, "receding-horizon",
                           "receding-horizon search on the coverage gains"),
    "no-ig": Planner(uniform_gains, True, "greedy", "the exploration factor alone"),
    "no-exploration": Planner(evidential_gains, False, "greedy", "the scene gain alone"),
    "oracle": Planner(coverage_gains, False, "greedy",
                      "true surface samples not yet observed (ground truth)"),
}

class PlannerRegistry(Mapping):
  """The planner registry, name -> :class:`Planner` (read-only; see :func:`register_planner`).

  Iterates in registration order; ``",".join(PLANNERS)`` lists the names.
  """

  def __getitem__(self, name: str) -> Planner:
    return _REGISTRY[name]

  def __iter__(self):
    return iter(_REGISTRY)

  def __len__(self) -> int:
    return len(_REGISTRY)

  def __repr__(self) -> str:
    return f"PlannerRegistry({tuple(_REGISTRY)})"


PLANNERS = PlannerRegistry()
"""The planner registry, name -> :class:`Planner` (see :class:`PlannerRegistry`)."""


def register_planner(name: str, planner: Planner) -> None:
  """Adds a planner to :data:`PLANNERS` (every driver accepts it by name).

  Raises:
    ValueError: on a taken name or a malformed entry.
  """
  if not isinstance(name, str) or not name:
    raise ValueError(f"name must be a non-empty string, got {name!r}")
  if name in _REGISTRY:
    raise ValueError(f"planner {name!r} is already registered")
  _REGISTRY[name] = _check_planner(planner)


def _check_planner(planner: Planner) -> Planner:
  _checks.check_type("planner", planner, Planner)
  _checks.check_choice("planner.search", planner.search, SEARCHES)
  if (planner.gains is None) != (planner.search in RANDOM_SEARCHES):
    raise ValueError("planner.gains must be None exactly when planner.search is 'random' or "
                     "'random-walk'")
  _checks.check_choice("planner.method", planner.method, search.METHODS)
  if planner.max_occupied is not None:
    _checks.check_static_int("planner.max_occupied", planner.max_occupied, minimum=1)
  return planner


def as_planner(planner: str | Planner, *, max_occupied: int | None = None,
               method: str | None = None) -> Planner:
  """The :class:`Planner` a name of :data:`PLANNERS` or a value stands for, options set.

  Args:
    planner: a registered name or a :class:`Planner`.
    max_occupied, method: static options that override the planner's own
      (None keeps them); see :meth:`Planner.with_options`.

  Raises:
    ValueError: on an unknown name, a value that is not a well-formed
      :class:`Planner`, or a bad option.
  """
  if isinstance(planner, str):
    _checks.check_choice("planner", planner, PLANNERS)
    planner = _REGISTRY[planner]
  else:
    _check_planner(planner)
  return planner.with_options(max_occupied=max_occupied, method=method)


def _buffer_bound(scene, max_occupied: int | None) -> int:
  """The depth buffer's bound: ``max_occupied``, by default every token (drops none)."""
  return scene.num_objects * scene.num_tokens if max_occupied is None else max_occupied


def _static_items(options) -> tuple | None:
  """Static options (a dict or its items) as a hashable, ordered tuple of items, or None."""
  return None if options is None else tuple(sorted(dict(options).items()))


def candidate_gains(state: PlannerState, scene: PlanningScene, config: PlannerConfig, *,
                    planner: str | Planner, max_occupied: int | None = None,
                    visibility: Mapping[str, int] | None = None) -> tuple[jax.Array, jax.Array]:
  """[N] the planner's gain of every candidate, and [] the depth buffer's occluders.

  ``planner``: a name in :data:`PLANNERS` or a :class:`Planner` value.
  ``max_occupied``: static bound on the buffer's occluders (overrides the
  planner's own); default ``O * Q``.
  ``visibility``: optional static depth-buffer options (``buffer_size``,
  ``splats``; a dict or its items) for a gain that takes them (Matisse's).
  """
  return _candidate_gains(state, scene, config,
                          planner=as_planner(planner, max_occupied=max_occupied),
                          visibility=_static_items(visibility))


@functools.partial(jax.jit, static_argnames=("planner", "visibility"))
def _candidate_gains(state, scene, config, *, planner: Planner, visibility):
  return planner.gains(state, scene, config,
                       max_occupied=_buffer_bound(scene, planner.max_occupied),
                       **dict(visibility or ()))


def exploration(state: PlannerState, scene: PlanningScene, config: PlannerConfig) -> jax.Array:
  """[N] exploration factor ``w(c; S)`` of every candidate, given the poses taken.

  One compiled kernel keyed by the shapes and the metric only (not by the
  config's or the scene's other static fields).
  """
  return scoring.exploration_factor_unchecked(scene.positions,
                                              exploration_terms(state, scene, config))


def exploration_terms(state: PlannerState, scene: PlanningScene,
                      config: PlannerConfig) -> scoring.ExplorationTerms:
  """The exploration factor's terms of a state: the poses taken, lam, ell, the metric."""
  return scoring.ExplorationTerms(acquired=state.poses, acquired_mask=state.taken,
                                  lam=config.lam, ell=config.ell, center=scene.target,
                                  metric=scene.metric)


def candidate_scores(state: PlannerState, scene: PlanningScene, config: PlannerConfig, *,
                     planner: str | Planner,
                     max_occupied: int | None = None) -> tuple[jax.Array, jax.Array]:
  """[N] one-step scores (gain, times ``w`` when the planner explores) and [] occluders."""
  return _candidate_scores(state, scene, config,
                           planner=as_planner(planner, max_occupied=max_occupied))


@functools.partial(jax.jit, static_argnames=("planner",))
def _candidate_scores(state, scene, config, *, planner: Planner):
  gains, occluders = _candidate_gains(state, scene, config, planner=planner, visibility=None)
  if planner.explore:
    gains = gains * exploration(state, scene, config)
  return gains, occluders


def allowed_candidates(state: PlannerState, scene: PlanningScene) -> jax.Array:
  """[N] bool valid candidates not acquired yet."""
  return scene.valid & ~state.acquired


def random_walk_candidates(state: PlannerState, scene: PlanningScene,
                           allowed: jax.Array) -> jax.Array:
  """[N] bool the next step of a random walk: the allowed candidates nearest the last view.

  The :data:`RANDOM_WALK_NEIGHBOURS` allowed candidates whose centres lie
  nearest (Euclidean) the centre of the last view taken (all of them when
  fewer are allowed; ties at the last distance all count); before any view,
  every allowed candidate.
  """
  last = state.views[jnp.clip(state.step - 1, 0, state.budget - 1)]
  origin = scene.positions[jnp.maximum(last, 0)]
  distance = jnp.where(allowed, jnp.linalg.norm(scene.positions - origin, axis=-1), jnp.inf)
  count = min(RANDOM_WALK_NEIGHBOURS, distance.shape[0])
  bound = jnp.sort(distance)[count - 1]
  near = allowed & (distance <= bound)
  return jnp.where((state.step > 0) & (last >= 0), near, allowed)


class ViewChoice(NamedTuple):
  """The outcome of :func:`select_view`.

  Attributes:
    view: [] int32 the chosen candidate, -1 when none is left.
    score: [] the chosen candidate's one-step score (NaN for ``"random"``).
    occluders: [] int32 the depth buffer's occluder count (0 without one).
    gains: [N] the planner's gain of every candidate (NaN for ``"random"``).
    exploration: [N] the exploration factor ``w(c; S)`` of every candidate
      (computed for every planner; the score uses it when the planner
      explores).
    scores: [N] the one-step scores, ``gains * exploration`` for a planner
      that explores (and the receding-horizon search), ``gains`` otherwise
      (NaN for ``"random"``). Under ``jit`` whatever a caller does not read
      is never computed.
  """

  view: jax.Array
  score: jax.Array
  occluders: jax.Array
  gains: jax.Array
  exploration: jax.Array
  scores: jax.Array


def select_view(state: PlannerState, scene: PlanningScene, config: PlannerConfig,
                key: jax.Array | None = None, *, planner: str | Planner,
                max_occupied: int | None = None, method: str | None = None,
                visibility: Mapping[str, int] | None = None) -> ViewChoice:
  """The next view of ``planner``: greedy, receding horizon or random, as it says.

  Args:
    state: the current :class:`PlannerState`.
    scene: the :class:`PlanningScene` (the oracle needs a SceneArrays).
    config: a scalar :class:`~matisse_jax.PlannerConfig`.
    key: a PRNG key (the random searches only; folded with the step).
    planner: static, a name in :data:`PLANNERS` or a :class:`Planner` value
      (with its options).
    max_occupied: static bound on the depth buffer's occluders; overrides
      the planner's own (default ``O * Q``, which drops none; smaller is
      faster, see :func:`~matisse_jax.scene_gains`).
    method: static method of the receding-horizon search; overrides the
      planner's own (``"auto"`` for the registry's).
    visibility: optional static depth-buffer options of the gain
      (:func:`candidate_gains`).

  Returns:
    A :class:`ViewChoice`.
  """
  return _select_view(state, scene, config, key,
                      planner=as_planner(planner, max_occupied=max_occupied, method=method),
                      visibility=_static_items(visibility))


@functools.partial(jax.jit, static_argnames=("planner", "visibility"))
def _select_view(state, scene, config, key, *, planner: Planner, visibility):
  allowed = allowed_candidates(state, scene)
  factor = exploration(state, scene, config)
  if planner.search in RANDOM_SEARCHES:
    if planner.search == "random-walk":
      allowed = random_walk_candidates(state, scene, allowed)
    logits = jnp.where(allowed, 0.0, -jnp.inf)
    choice = jax.random.categorical(jax.random.fold_in(key, state.step), logits)
    view = jnp.where(jnp.any(allowed), choice.astype(jnp.int32), jnp.int32(-1))
    unscored = jnp.full(scene.num_candidates, jnp.nan, jnp.float32)
    return ViewChoice(view, jnp.float32(jnp.nan), jnp.int32(0), unscored, factor, unscored)
  gains, occluders = _candidate_gains(state, scene, config, planner=planner,
                                      visibility=visibility)
  if planner.search == "path-cost-horizon":
    start, has_start = last_pose(state)
    view, _ = occupancy_map.path_cost_horizon(gains, scene.positions, start, has_start, allowed,
                                              horizon=config.horizon)
    scores = gains * occupancy_map.path_discount(scene.positions, start, has_start)
    return ViewChoice(view, scores[jnp.maximum(view, 0)], occluders, gains, factor, scores)
  if planner.search == "receding-horizon":
    result = search.receding_horizon(
        gains, scene.positions, state.poses, state.taken, allowed, horizon=config.horizon,
        gamma=config.gamma, lam=config.lam, ell=config.ell, metric=scene.metric,
        center=scene.target, method=planner.method)
    view = result.first.astype(jnp.int32)
    scores = gains * factor
    return ViewChoice(view, scores[jnp.maximum(view, 0)], occluders, gains, factor, scores)
  scores = gains * factor if planner.explore else gains
  view = scoring.greedy_select_unchecked(scores, allowed)
  return ViewChoice(view, scores[jnp.maximum(view, 0)], occluders, gains, factor, scores)
