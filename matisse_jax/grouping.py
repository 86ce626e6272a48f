"""Many objects, reconstructed group by group (the paper's real-robot procedure).

A scene with many objects spread over a room is split into groups of nearby
objects, and the groups are reconstructed one after the other
(docs/robot.md):

* grouping: :func:`group_objects`, greedy and order-dependent. The first
  pending object starts a group; each later pending object, in order, joins
  it only if its centre is within ``radius`` of every centre already in the
  group; the objects left pending form the next groups the same way.
* budget: :func:`group_deadlines` shares the episode's views among the groups
  in proportion to their sizes, as cumulative deadlines, so views a group
  leaves unspent (its objects froze early) pass to the next groups.
* one group's planning step: :func:`group_view` restricts the state to the
  group's objects (only they are scored, with the object-balanced scene gain)
  and the scene to the group's own candidates; :func:`next_group` is the
  group the episode is on; :func:`~matisse_jax.observe` with ``freezable``
  tests termination on the group's objects only, and of them on those some
  taken view has seen (:func:`~matisse_jax.seen_objects`).
* the episode: :func:`run_grouped_episode` plays all groups in sequence in
  one compiled ``lax.scan``, on the public planning step.

The frames are shared: a view taken for one group updates the memory and the
reconstruction of every active object of every group (a later group starts
with the evidence that earlier views gave its objects), and the exploration
factor measures distances to every pose taken so far.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
import numpy as np

from matisse_jax import _checks
from matisse_jax import episode as episode_lib
from matisse_jax import planning
from matisse_jax.config import PlannerConfig
from matisse_jax.scene_arrays import SceneArrays

DEFAULT_GROUP_RADIUS = 0.5
"""The paper's grouping radius, metres."""

UNGROUPED = -1
"""The group id of padded objects (and of candidates that belong to no group)."""


def group_objects(centers: ArrayLike, mask: ArrayLike | None = None, *,
                  radius: ArrayLike = DEFAULT_GROUP_RADIUS) -> jax.Array:
  """The paper's greedy, order-dependent grouping of objects by their centres.

  The first pending object (in index order) starts group 0; every later
  pending object, in index order, joins it when its centre lies within
  ``radius`` of every centre already in the group (``|c_i - c_j| <= radius``,
  so a distance of exactly ``radius`` joins). The objects still pending start
  group 1 the same way, and so on. Group ids are consecutive from 0, in the
  order of the objects that start them. Reordering the objects can change the
  groups.

  Pure and jit-able (two nested ``fori_loop``; ``vmap`` over scenes).

  Args:
    centers: [O, 3] float object centres (metres).
    mask: [O] bool real objects, or None (all real). Padded objects never
      join a group; their id is :data:`UNGROUPED` (-1).
    radius: scalar > 0 (may be ``inf``: one group of every real object).

  Returns:
    [O] int32 group id of every object.
  """
  centers = jnp.asarray(centers)
  _checks.check_floating("centers", centers)
  _checks.check_shape("centers", centers, ("O", 3))
  _checks.check_finite("centers", centers)
  mask = jnp.ones(centers.shape[0], bool) if mask is None else jnp.asarray(mask)
  _checks.check_bool("mask", mask)
  _checks.check_shape("mask", mask, (centers.shape[0],))
  radius = jnp.asarray(radius)
  if radius.ndim != 0:
    raise ValueError(f"radius must be a scalar, got shape {radius.shape}")
  _checks.check_positive("radius", radius)
  return _group_objects(centers, mask, radius)


def _group_objects(centers, mask, radius) -> jax.Array:
  """:func:`group_objects` without checks."""
  num_objects = centers.shape[0]
  offsets = centers[:, None, :] - centers[None, :, :]
  # Squared distances: exact for the dyadic centres of the tie tests.
  close = jnp.sum(offsets * offsets, axis=-1) <= jnp.square(radius).astype(centers.dtype)
  index = jnp.arange(num_objects)

  def form_group(group, labels):
    pending = mask & (labels == UNGROUPED)
    first = jnp.argmax(pending)
    members = (index == first) & pending[first]  # nothing once no object is pending

    def consider(j, members):
      joins = pending[j] & jnp.all(close[j] | ~members)
      return members | ((index == j) & joins)

    members = jax.lax.fori_loop(0, num_objects, consider, members)
    return jnp.where(members, group, labels)

  return jax.lax.fori_loop(0, num_objects, form_group,
                           jnp.full(num_objects, UNGROUPED, jnp.int32))


def group_sizes(object_groups) -> jax.Array:
  """[O] int32 objects in each group id ``0 .. O - 1`` (0 past the last group)."""
  object_groups = jnp.asarray(object_groups)
  ids = jnp.arange(object_groups.shape[0])
  return jnp.sum(object_groups[None, :] == ids[:, None], axis=1).astype(jnp.int32)


def group_deadlines(object_groups: ArrayLike, budget: int) -> jax.Array:
  """[O] int32 views acquired by the end of each group: the budget shared by group size.

  ``deadline_g = round(B (n_0 + ... + n_g) / n)`` (halves up), with ``n_g``
  the objects of group ``g`` and ``n`` the grouped objects, so the last
  group's deadline is the budget ``B``. Group ``g`` acquires views while
  fewer than ``deadline_g`` have been acquired; the deadlines are cumulative,
  so views an earlier group leaves unspent pass to the later ones. A group
  whose share rounds to no view gets only such left-over views.

  Args:
    object_groups: [O] int group ids (:func:`group_objects`).
    budget: static B, the episode's views (the initial one included).
  """
  cumulative = jnp.cumsum(group_sizes(object_groups))
  total = jnp.maximum(cumulative[-1], 1)
  return ((2 * budget * cumulative + total) // (2 * total)).astype(jnp.int32)


def group_center(scene: planning.PlanningScene | SceneArrays, object_groups: ArrayLike,
                 group: ArrayLike) -> jax.Array:
  """[3] the centre of group ``group``: the mean of its objects' token centres."""
  members = (jnp.asarray(object_groups) == group).astype(jnp.float32)
  centers = jnp.mean(scene.token_centers, axis=1)  # [O, 3], the canonical cubes' centres
  return members @ centers / jnp.maximum(jnp.sum(members), 1.0)


def group_view(state: planning.PlannerState, scene: planning.PlanningScene | SceneArrays,
               object_groups: ArrayLike, candidate_groups: ArrayLike,
               group: ArrayLike) -> tuple[planning.PlannerState, planning.PlanningScene]:
  """The state and scene one planning step of group ``group`` plays on.

  The state keeps only the group's active objects active, so the gains score
  them alone (the other objects still occlude); the scene keeps only the
  group's own candidates valid and looks at the group's centre
  (:func:`group_center`; the centre of the angular pose distance).

  Args:
    state: the episode's :class:`~matisse_jax.PlannerState`.
    scene: a :class:`~matisse_jax.PlanningScene` or :class:`~matisse_jax.SceneArrays`.
    object_groups: [O] int group of every object.
    candidate_groups: [N] int the group whose candidate set holds each
      candidate (-1: none).
    group: [] int.

  Returns:
    ``(state, scene)`` for :func:`~matisse_jax.select_view`.
  """
  state = dataclasses.replace(state, active=state.active & (object_groups == group))
  scene = dataclasses.replace(scene, valid=scene.valid & (candidate_groups == group),
                              target=group_center(scene, object_groups, group))
  return state, scene


def finished_groups(state: planning.PlannerState, scene, object_groups, candidate_groups,
                    deadlines) -> jax.Array:
  """[O] bool per group id: every object frozen, its share of views spent, or no candidate left."""
  ids = jnp.arange(object_groups.shape[0])[:, None]
  active = jnp.any(state.active[None, :] & (object_groups[None, :] == ids), axis=1)
  allowed = planning.allowed_candidates(state, scene)
  left = jnp.any(allowed[None, :] & (candidate_groups[None, :] == ids), axis=1)
  return ~active | ~left | (state.step >= deadlines)


def next_group(state: planning.PlannerState, scene: planning.PlanningScene | SceneArrays,
               object_groups: ArrayLike, candidate_groups: ArrayLike, group: ArrayLike, *,
               deadlines: ArrayLike) -> jax.Array:
  """[] int32 the group the episode is on: the first unfinished group from ``group`` on.

  ``O`` (no group) when every group from ``group`` on is finished
  (:func:`finished_groups`): the episode is over.
  """
  ids = jnp.arange(object_groups.shape[0])
  open_groups = ~finished_groups(state, scene, object_groups, candidate_groups,
                                 deadlines) & (ids >= group)
  return jnp.where(jnp.any(open_groups), jnp.argmax(open_groups),
                   object_groups.shape[0]).astype(jnp.int32)


class GroupedEpisodeResult(NamedTuple):
  """The outcome of :func:`run_grouped_episode` (a pytree; leading axes under ``vmap``).

  Attributes:
    episode: the :class:`~matisse_jax.EpisodeResult` of the whole episode.
    view_groups: [B] int32 the group each view was taken for, -1 after the
      stop; non-decreasing over the views taken.
  """

  episode: episode_lib.EpisodeResult
  view_groups: jax.Array  # [B]


class _Carry(NamedTuple):
  state: planning.PlannerState
  group: jax.Array  # []
  view_groups: jax.Array  # [B]


def _take(carry: _Carry, arrays, view, group, object_groups, *, tau_occ, max_occupied,
          occluders=0) -> _Carry:
  """Observe ``view`` for ``group`` (only its objects may freeze) and log the group."""
  row = jnp.minimum(carry.state.step, carry.state.budget - 1)
  taken = ~carry.state.done & (view >= 0)
  # Only the group's objects that some view has seen may freeze.
  seen = planning.seen_objects(carry.state, arrays, view, max_occupied=max_occupied)
  state = episode_lib.observe_precomputed(carry.state, arrays, view, tau_occ=tau_occ,
                                          occluders=occluders,
                                          freezable=(object_groups == group) & seen)
  view_groups = carry.view_groups.at[row].set(jnp.where(taken, group, carry.view_groups[row]))
  return _Carry(state, group, view_groups)


@functools.partial(jax.jit, static_argnames=("planner",))
def _run_grouped_episode(arrays, config, object_groups, candidate_groups, initial_view, key, *,
                         planner: planning.Planner) -> GroupedEpisodeResult:
  budget = config.budget
  deadlines = group_deadlines(object_groups, budget)
  state = planning.init_state(arrays, memory_depth=config.memory_depth, budget=budget)
  first = next_group(state, arrays, object_groups, candidate_groups, 0, deadlines=deadlines)
  carry = _Carry(state, first, jnp.full(budget, -1, jnp.int32))
  carry = _take(carry, arrays, initial_view, first, object_groups, tau_occ=config.tau_occ,
                max_occupied=planner.max_occupied)

  def step(carry: _Carry, _):
    group = next_group(carry.state, arrays, object_groups, candidate_groups, carry.group,
                       deadlines=deadlines)
    view_state, view_scene = group_view(carry.state, arrays, object_groups, candidate_groups,
                                        group)
    choice = planning.select_view(view_state, view_scene, config, key, planner=planner)
    view = jnp.where(group < object_groups.shape[0], choice.view, -1)
    return _take(carry, arrays, view, group, object_groups, tau_occ=config.tau_occ,
                 max_occupied=planner.max_occupied, occluders=choice.occluders), None

  carry, _ = jax.lax.scan(step, carry, None, length=budget - 1)
  return GroupedEpisodeResult(episode_lib.episode_result(carry.state), carry.view_groups)


def _check_groups(name: str, groups, size: int, num_objects: int) -> jax.Array:
  groups = jnp.asarray(groups)
  _checks.check_integer(name, groups)
  _checks.check_shape(name, groups, (size,))
  if _checks.is_concrete(groups):
    values = np.asarray(groups)
    if values.size and (values.min() < UNGROUPED or values.max() >= num_objects):
      raise ValueError(f"{name} must hold group ids in [-1, {num_objects}), got values in "
                       f"[{values.min()}, {values.max()}]")
  return groups.astype(jnp.int32)


def run_grouped_episode(arrays: SceneArrays, config: PlannerConfig, *, object_groups: ArrayLike,
                        candidate_groups: ArrayLike, initial_view: ArrayLike,
                        planner: str | planning.Planner, key: jax.Array | None = None,
                        max_occupied: int | None = None,
                        method: str | None = None) -> GroupedEpisodeResult:
  """Plays the groups of a scene in sequence, one compiled call (the real-robot procedure).

  The episode is on one group at a time, from group 0 up
  (:func:`next_group`). Each step plays the public planning step on the
  group's view of the state and scene (:func:`group_view`: its objects
  scored with the object-balanced scene gain, its own candidates), observes
  the view for every active object, and freezes only the group's objects
  whose occupancy is stable. The episode moves to the next group when every
  object of the group has frozen, its share of the budget
  (:func:`group_deadlines`) is spent, or its candidates are used up; it stops
  after the last group or when the budget is spent. The initial view is taken
  for the first group. With one group of every object and every candidate in
  it, this is :func:`~matisse_jax.run_episode` (up to the angular pose
  distance's centre, here the centre of the objects).

  Args:
    arrays: the scene's :class:`~matisse_jax.SceneArrays`.
    config: a scalar :class:`~matisse_jax.PlannerConfig`; ``budget`` is the
      whole episode's (all groups, the initial view included).
    object_groups: [O] int group of every object (:func:`group_objects`;
      padded objects -1).
    candidate_groups: [N] int the group whose candidate set holds each
      candidate (-1: no group's).
    initial_view: scalar int index of a valid candidate (may be traced).
    planner: static, a name in :data:`~matisse_jax.PLANNERS` or a
      :class:`~matisse_jax.Planner` value.
    key: a PRNG key, required by ``"random"``.
    max_occupied: static depth-buffer bound (see
      :func:`~matisse_jax.run_episode`).
    method: static search method of the receding-horizon planners
      (overrides the planner's own).

  Returns:
    A :class:`GroupedEpisodeResult`.
  """
  initial_view, key, planner = episode_lib.check_episode_inputs(
      arrays, config, initial_view, key, planner=planner, max_occupied=max_occupied,
      method=method)
  object_groups = _check_groups("object_groups", object_groups, arrays.num_objects,
                                arrays.num_objects)
  candidate_groups = _check_groups("candidate_groups", candidate_groups, arrays.num_candidates,
                                   arrays.num_objects)
  return _run_grouped_episode(arrays, config, object_groups, candidate_groups, initial_view, key,
                              planner=planner)
