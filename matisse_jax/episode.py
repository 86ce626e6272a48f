"""One active-reconstruction episode as one jit-compiled function.

:func:`run_episode` plays a whole episode over a scene's precomputed
:class:`~matisse_jax.sim.SceneArrays` (docs/stand-in.md): the initial view
is acquired, then a ``lax.scan`` over the remaining ``budget - 1`` steps
plans, "observes" (memory update with the view's evidence, space carving
with its free cells) and tests occupancy stability per object. Objects whose
carved grid changes by less than ``tau_occ`` are frozen (they drop out of
the scene gain and their reconstruction and memory stay as they are), once
some view taken has seen them (:func:`~matisse_jax.seen_objects`: an unseen
object does not change, so it would otherwise freeze unseen); the
episode stops when every object is frozen, when the budget is spent or when
no valid unacquired candidate is left. Steps after the stop are no-ops.

Each step is the public planning step of :mod:`matisse_jax.planning`
(:func:`~matisse_jax.select_view`, then :func:`~matisse_jax.observe` with the
view's precomputed evidence and carving). Planners (a static name of
:data:`~matisse_jax.PLANNERS`):

- ``"matisse-g"``: greedy on ``IG_scene(c) * w(c; S)``.
- ``"matisse-rh"``: :func:`~matisse_jax.receding_horizon` on the scene gains
  (``config.horizon``, ``gamma``, ``lam``, ``ell``); executes the branch's
  first view, then replans. The horizon stays ``config.horizon`` near the
  end of the budget too.
- ``"random"``: uniform over the valid unacquired candidates (needs a key).
- ``"random-walk"``: uniform over the 4 valid unacquired candidates nearest
  the last view (:func:`~matisse_jax.planning.random_walk_candidates`; needs
  a key).
- ``"occupancy-f"``: Bircher et al.'s next-best-view gain on the persistent
  map of the predicted occupancy (:mod:`~matisse_jax.occupancy_map`): the
  unmapped cells a candidate sees, times ``exp(-0.25 * metres)`` from the
  last view; no exploration factor, no object balancing.
- ``"occupancy-rh"``: the first view of the branch of ``config.horizon``
  candidates with the most path-discounted unmapped cells.
- ``"coverage-f"``: the scene gain with ``U = 1`` on unobserved tokens and
  0 on observed ones (a token of the current reconstruction that an
  acquired view sees, :func:`~matisse_jax.planning.observed_tokens`), i.e.
  the object-balanced share of visible unobserved occupied tokens, times
  ``w`` (``"occupancy-f"`` before definition 2).
- ``"coverage-rh"``: the receding-horizon search of ``"matisse-rh"`` on the
  gains of ``"coverage-f"``.
- ``"no-ig"``: the exploration factor alone (ties go to the smallest index).
- ``"no-exploration"``: the scene gain alone.
- ``"oracle"``: the true coverage gain, the number of true surface samples
  (``arrays.observed``) the candidate observes that no acquired view has.

Every planner but the oracle reads only the candidate set, the canonical
cubes and the evidence and free cells of the views acquired so far; the
ground-truth fields (``observed``, ``samples``, ``true_occupancy``) serve the
oracle and :func:`episode_metrics` only.

The pose distance is the scene's (``arrays.metric``) with the length scale
``config.ell`` (a sweepable leaf; set it to ``arrays.ell`` for the scene's
paper value). ``vmap`` over configurations
(float leaves), initial views or keys works on the one compiled program.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from matisse_jax import _checks
from matisse_jax import deprecation
from matisse_jax import planning
from matisse_jax.config import PlannerConfig
from matisse_jax.config import check_scalar_config
from matisse_jax.memory import EvidenceMemory
from matisse_jax.occupancy import carve
from matisse_jax.scene_arrays import SceneArrays
from matisse_jax.planning import Planner

PLANNERS = planning.PLANNERS
"""The planner registry (see :data:`matisse_jax.planning.PLANNERS`)."""


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class EpisodeResult:
  """The outcome of one episode (a pytree; leading axes under ``vmap``).

  B = ``config.budget`` views, O objects, N candidates, Q tokens, G^3 cells,
  D memory slots.

  Attributes:
    views: [B] int32 acquired candidates in order (``views[0]`` is the
      initial view), -1 after the episode stopped.
    num_views: [] int32 number of acquired views (the initial one included).
    deltas: [B, O] float32 occupancy change ``Delta`` of each object's carved
      grid at each step; 0 at step 0 (no previous reconstruction), for frozen
      objects and after the stop.
    active: [O] bool objects not frozen at the end.
    updated: [B, O] bool the objects whose memory and carving each view
      updated (the objects still active when it was taken); False after
      the stop.
    acquired: [N] bool the acquired candidates.
    occupancy: [O, G^3] bool final reconstruction (the carved grid; the
      state's name; ``carved`` is its deprecated alias).
    memory: :class:`~matisse_jax.EvidenceMemory` with fields [O, Q, D], the
      final evidence memory of every object.
    max_occluders: [] int32 the most occluding tokens (exposed occupied
      tokens of all objects) the depth buffer had to hold at a planning
      step (0 for planners without one). The gains were exact, no token
      dropped, iff it is at most ``max_occupied``.
  """

  views: jax.Array  # [B]
  num_views: jax.Array  # []
  deltas: jax.Array  # [B, O]
  active: jax.Array  # [O]
  updated: jax.Array  # [B, O]
  acquired: jax.Array  # [N]
  occupancy: jax.Array  # [O, G^3]
  memory: EvidenceMemory  # [O, Q, D]
  max_occluders: jax.Array  # []

  @property
  def carved(self) -> jax.Array:
    """Deprecated alias of :attr:`occupancy` (removed in the next release)."""
    deprecation.warn("EpisodeResult.carved", "use EpisodeResult.occupancy")
    return self.occupancy


def observe_precomputed(state: planning.PlannerState, arrays: SceneArrays, view, *, tau_occ,
                        occluders=0, freezable=None) -> planning.PlannerState:
  """:func:`~matisse_jax.observe` with candidate ``view``'s precomputed evidence and carving."""
  index = jnp.maximum(view, 0)
  return planning.observe(state, view, arrays.evidence[index],
                          carve(state.occupancy, arrays.free_bits[index]),
                          pose=arrays.positions[index], tau_occ=tau_occ, occluders=occluders,
                          freezable=freezable, scene=arrays)


def episode_result(state: planning.PlannerState) -> EpisodeResult:
  return EpisodeResult(views=state.views, num_views=state.step, deltas=state.deltas,
                       active=state.active, updated=state.updated, acquired=state.acquired,
                       occupancy=state.occupancy, memory=state.memory,
                       max_occluders=state.max_occluders)


def initial_state(arrays: SceneArrays, config: PlannerConfig, initial_view):
  """The state after acquiring the initial view (step 1)."""
  state = planning.init_state(arrays, memory_depth=config.memory_depth, budget=config.budget)
  return observe_precomputed(state, arrays, initial_view, tau_occ=config.tau_occ)


def episode_step(state, arrays: SceneArrays, config: PlannerConfig, key, *, planner: Planner):
  """One planning step of :func:`run_episode`: select, then observe (``planner`` a value)."""
  choice = planning.select_view(state, arrays, config, key, planner=planner)
  # Only objects some view has seen may freeze: an unseen one does not change.
  seen = planning.seen_objects(state, arrays, choice.view, max_occupied=planner.max_occupied)
  return observe_precomputed(state, arrays, choice.view, tau_occ=config.tau_occ,
                             occluders=choice.occluders, freezable=seen)


@functools.partial(jax.jit, static_argnames=("planner",))
def _run_episode(arrays: SceneArrays, config: PlannerConfig, initial_view, key, *,
                 planner: Planner) -> EpisodeResult:
  state = initial_state(arrays, config, initial_view)
  body = functools.partial(episode_step, arrays=arrays, config=config, key=key, planner=planner)
  state, _ = jax.lax.scan(lambda s, _: (body(s), None), state, None,
                          length=config.budget - 1)
  return episode_result(state)


def default_max_occupied(arrays) -> int:
  """The depth buffer's default bound: every token of the real objects (drops none).

  With a concrete ``arrays.object_mask`` the real objects' ``O * Q``, so that
  a padded scene runs the same program as the unpadded one.
  """
  num_objects = arrays.num_objects
  if arrays.object_mask is not None and _checks.is_concrete(arrays.object_mask):
    num_objects = max(1, int(jnp.sum(arrays.object_mask)))
  return num_objects * arrays.num_tokens


def check_view_index(name: str, view, arrays) -> jax.Array:
  """A scalar integer index of a valid candidate (checked when concrete), as int32."""
  view = jnp.asarray(view)
  _checks.check_integer(name, view)
  if view.ndim != 0:
    raise ValueError(f"{name} must be a scalar index, got shape {view.shape}")
  if _checks.is_concrete(view, arrays.valid):
    index = int(view)
    if not 0 <= index < arrays.num_candidates or not bool(arrays.valid[index]):
      raise ValueError(f"{name} must be the index of a valid candidate in "
                       f"[0, {arrays.num_candidates}), got {index}")
  return view.astype(jnp.int32)


def run_episode(arrays: SceneArrays, config: PlannerConfig, *, initial_view: ArrayLike,
                planner: str | Planner, key: jax.Array | None = None,
                max_occupied: int | None = None, method: str | None = None) -> EpisodeResult:
  """Plays one active-reconstruction episode in one compiled call.

  Args:
    arrays: the scene's :class:`~matisse_jax.sim.SceneArrays`.
    config: a :class:`~matisse_jax.PlannerConfig` with scalar float leaves
      (``vmap`` over batched ones). ``budget`` counts the initial view.
    initial_view: scalar int index of a valid candidate, acquired first (may
      be traced).
    planner: static, a name in :data:`PLANNERS` or a
      :class:`~matisse_jax.Planner` value (see the module docstring).
    key: a PRNG key, required by ``"random"`` (ignored by the others).
    max_occupied: static bound on the occluding tokens of the depth buffer
      (see :func:`~matisse_jax.scene_gains`); overrides the planner's own;
      by default ``O * Q``, which never drops a token (with a concrete
      ``arrays.object_mask``, the real objects' ``O * Q``, so that a padded
      scene runs the same program as the unpadded one). A smaller bound is
      faster but silently ignores the tokens past it.
    method: static search method of the receding-horizon planners (see
      :func:`~matisse_jax.receding_horizon`); overrides the planner's own
      (``"auto"`` for the registry's).

  Returns:
    An :class:`EpisodeResult`.
  """
  initial_view, key, planner = check_episode_inputs(
      arrays, config, initial_view, key, planner=planner, max_occupied=max_occupied,
      method=method)
  return _run_episode(arrays, config, initial_view, key, planner=planner)


def check_episode_inputs(arrays, config, initial_view, key, *, planner, max_occupied, method):
  """The public boundary's checks of an episode driver.

  Returns:
    ``(initial_view, key, planner)``: the checked initial view, the key
    (``PRNGKey(0)`` for ``None``, which only the random searches refuse) and
    the :class:`~matisse_jax.Planner` value with its options set (the
    depth-buffer bound's default for ``None``).
  """
  _checks.check_type("arrays", arrays, SceneArrays)
  check_scalar_config(config)
  planner = planning.as_planner(planner, max_occupied=max_occupied, method=method)
  if planner.max_occupied is None:
    planner = planner.with_options(max_occupied=default_max_occupied(arrays))
  initial_view = check_view_index("initial_view", initial_view, arrays)
  if key is None:
    if planner.search in planning.RANDOM_SEARCHES:
      raise ValueError(f"key is required for the {planner.search!r} search")
    key = jax.random.PRNGKey(0)
  return initial_view, key, planner
