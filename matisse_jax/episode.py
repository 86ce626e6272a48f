"""One active-reconstruction episode as one jit-compiled function.

:func:`run_episode` plays a whole episode over a scene's precomputed
:class:`~matisse_jax.sim.SceneArrays` (docs/stand-in.md): the initial view
is acquired, then a ``lax.scan`` over the remaining ``budget - 1`` steps
plans, "observes" (memory update with the view's evidence, space carving
with its free cells) and tests occupancy stability per object. Objects whose
carved grid changes by less than ``tau_occ`` are frozen (they drop out of
the scene gain and their reconstruction and memory stay as they are); the
episode stops when every object is frozen, when the budget is spent or when
no valid unacquired candidate is left. Steps after the stop are no-ops.

Planners (a static string):

- ``"matisse-g"``: greedy on ``IG_scene(c) * w(c; S)``.
- ``"matisse-rh"``: :func:`~matisse_jax.receding_horizon` on the scene gains
  (``config.horizon``, ``gamma``, ``lam``, ``ell``); executes the branch's
  first view, then replans. The horizon stays ``config.horizon`` near the
  end of the budget too.
- ``"random"``: uniform over the valid unacquired candidates (needs a key).
- ``"occupancy-f"``: the scene gain with ``U = 1`` on never-observed tokens
  (no evidence yet) and 0 on observed ones, i.e. the object-balanced share
  of visible never-observed occupied tokens, times ``w``.
- ``"occupancy-rh"``: the receding-horizon search of ``"matisse-rh"`` on the
  gains of ``"occupancy-f"``.
- ``"no-ig"``: the exploration factor alone (ties go to the smallest index).
- ``"no-exploration"``: the scene gain alone.
- ``"oracle"``: the true coverage gain, the number of true surface samples
  (``arrays.observed``) the candidate observes that no acquired view has.

Every planner but the oracle reads only the candidate set, the canonical
cubes and the evidence and free cells of the views acquired so far; the
ground-truth fields (``observed``, ``samples``, ``true_occupancy``) serve the
oracle and :func:`episode_metrics` only.

The pose distance is the scene's (``arrays.metric``, which ``config.metric``
must equal) with the length scale ``config.ell`` (a sweepable leaf; set it
to ``arrays.ell`` for the scene's paper value). ``vmap`` over configurations
(float leaves), initial views or keys works on the one compiled program.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from matisse_jax import _checks
from matisse_jax.config import PlannerConfig
from matisse_jax.config import check_scene_config
from matisse_jax.memory import EvidenceMemory
from matisse_jax.memory import memory_init
from matisse_jax.memory import memory_update
from matisse_jax.memory import total_evidence
from matisse_jax.scoring import exploration_factor
from matisse_jax.scoring import greedy_select
from matisse_jax.scoring import scene_gains
from matisse_jax.search import METHODS
from matisse_jax.search import receding_horizon
from matisse_jax.sim.arrays import SceneArrays
from matisse_jax.sim.arrays import initial_reconstruction
from matisse_jax.sim.arrays import reconstruction_tokens
from matisse_jax.sim.carving import carve
from matisse_jax.sim.metrics import ReconstructionMetrics
from matisse_jax.sim.metrics import reconstruction_metrics
from matisse_jax.termination import occupancy_change
from matisse_jax.uncertainty import evidential_uncertainty
from matisse_jax.visibility import exposed_tokens

PLANNERS = ("matisse-g", "matisse-rh", "random", "occupancy-f", "occupancy-rh", "no-ig",
            "no-exploration", "oracle")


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
    carved: [O, G^3] bool final carved reconstruction.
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
  carved: jax.Array  # [O, G^3]
  memory: EvidenceMemory  # [O, Q, D]
  max_occluders: jax.Array  # []


class _State(NamedTuple):
  """The scan carry of an episode."""

  memory: EvidenceMemory  # [O, Q, D]
  carved: jax.Array  # [O, G^3] bool
  acquired: jax.Array  # [N] bool
  active: jax.Array  # [O] bool
  step: jax.Array  # [] int32 views acquired so far
  done: jax.Array  # [] bool
  views: jax.Array  # [B] int32
  deltas: jax.Array  # [B, O] float32
  updated: jax.Array  # [B, O] bool
  max_occluders: jax.Array  # [] int32


def _observe(memory, carved, arrays: SceneArrays, view, update):
  """Memory and carving after acquiring ``view``, for the objects in ``update`` [O]."""
  frames = jnp.reshape(view, (1,)).astype(jnp.int32)
  new_memory = jax.vmap(memory_update, in_axes=(0, 0, None))(
      memory, arrays.evidence[view][:, None, :], frames)
  new_carved = carve(carved, arrays.free_bits[view])
  memory = jax.tree_util.tree_map(
      lambda new, old: jnp.where(update.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
      new_memory, memory)
  carved = jnp.where(update[:, None], new_carved, carved)
  return memory, carved


def _gains(arrays: SceneArrays, occupied, uncertainty, active, max_occupied):
  """[N] object-balanced scene gains of every candidate, and [] the occluder count."""
  grid = arrays.token_grid
  occluders = exposed_tokens(occupied.reshape(-1, grid, grid, grid)).reshape(occupied.shape)
  gains = scene_gains(arrays.cameras, arrays.token_centers, occupied, uncertainty, active,
                      token_size=arrays.token_size, occluders=occluders,
                      max_occupied=max_occupied)
  return gains, jnp.sum(occluders).astype(jnp.int32)


def _choose(state: _State, arrays: SceneArrays, config: PlannerConfig, key, *, planner: str,
            max_occupied: int, method: str):
  """The next view of ``planner`` (-1 when none is left) and the buffer's occluder count."""
  no_buffer = jnp.int32(0)
  allowed = arrays.valid & ~state.acquired
  if planner == "random":
    logits = jnp.where(allowed, 0.0, -jnp.inf)
    choice = jax.random.categorical(jax.random.fold_in(key, state.step), logits)
    return jnp.where(jnp.any(allowed), choice.astype(jnp.int32), jnp.int32(-1)), no_buffer
  if planner == "oracle":
    seen = jnp.any(arrays.observed & state.acquired[:, None, None], axis=0)  # [O, S]
    gains = jnp.sum(arrays.observed & ~seen[None], axis=(1, 2)).astype(jnp.float32)
    return greedy_select(gains, allowed), no_buffer
  factor = exploration_factor(arrays.positions, arrays.positions, state.acquired,
                              lam=config.lam, ell=config.ell, metric=arrays.metric,
                              center=arrays.target)
  if planner == "no-ig":
    return greedy_select(factor, allowed), no_buffer
  occupied = reconstruction_tokens(state.carved, arrays)  # [O, Q]
  accumulated = total_evidence(state.memory)  # [O, Q]
  if planner in ("occupancy-f", "occupancy-rh"):
    uncertainty = (accumulated <= 0).astype(jnp.float32)
  else:
    uncertainty = evidential_uncertainty(accumulated, config.alpha)
  gains, count = _gains(arrays, occupied, uncertainty, state.active, max_occupied)
  if planner == "no-exploration":
    return greedy_select(gains, allowed), count
  if planner in ("matisse-rh", "occupancy-rh"):
    result = receding_horizon(gains, arrays.positions, arrays.positions, state.acquired,
                              allowed, horizon=config.horizon, gamma=config.gamma,
                              lam=config.lam, ell=config.ell, metric=arrays.metric,
                              center=arrays.target, method=method)
    return result.first.astype(jnp.int32), count
  return greedy_select(gains * factor, allowed), count  # matisse-g, occupancy-f


def _step(state: _State, arrays: SceneArrays, config: PlannerConfig, key, **options):
  choice, occluders = _choose(state, arrays, config, key, **options)
  max_occluders = jnp.maximum(state.max_occluders, jnp.where(state.done, 0, occluders))
  take = ~state.done & (choice >= 0)
  view = jnp.maximum(choice, 0)
  update = state.active & take
  memory, carved = _observe(state.memory, state.carved, arrays, view, update)
  delta = jnp.where(update, occupancy_change(state.carved, carved, batch_dims=1), 0.0)
  # Step >= 1 here: the initial view's reconstruction is the previous one.
  active = state.active & ~(update & (delta < config.tau_occ))
  step = state.step + take.astype(jnp.int32)
  index = jnp.minimum(state.step, state.views.shape[0] - 1)
  views = state.views.at[index].set(jnp.where(take, choice, state.views[index]))
  deltas = state.deltas.at[index].set(jnp.where(take, delta, state.deltas[index]))
  updated = state.updated.at[index].set(jnp.where(take, update, state.updated[index]))
  acquired = state.acquired.at[view].set(state.acquired[view] | take)
  done = state.done | ~take | ~jnp.any(active) | (step >= state.views.shape[0])
  return _State(memory=memory, carved=carved, acquired=acquired, active=active, step=step,
                done=done, views=views, deltas=deltas, updated=updated,
                max_occluders=max_occluders)


def _initial_state(arrays: SceneArrays, config: PlannerConfig, initial_view) -> _State:
  """The state after acquiring the initial view (step 1)."""
  budget, num_objects = config.budget, arrays.num_objects
  empty = memory_init(arrays.num_tokens, config.memory_depth)
  memory = jax.tree_util.tree_map(
      lambda x: jnp.broadcast_to(x, (num_objects,) + x.shape), empty)
  # Padded objects are inactive from the start and never observed.
  everyone = arrays.real_objects
  memory, carved = _observe(memory, initial_reconstruction(arrays), arrays, initial_view,
                            everyone)
  return _State(
      memory=memory, carved=carved,
      acquired=jnp.zeros(arrays.num_candidates, bool).at[initial_view].set(True),
      active=everyone, step=jnp.int32(1), done=jnp.asarray(budget <= 1),
      views=jnp.full(budget, -1, jnp.int32).at[0].set(initial_view),
      deltas=jnp.zeros((budget, num_objects), jnp.float32),
      updated=jnp.zeros((budget, num_objects), bool).at[0].set(everyone),
      max_occluders=jnp.int32(0))


def _result(state: _State) -> EpisodeResult:
  return EpisodeResult(views=state.views, num_views=state.step, deltas=state.deltas,
                       active=state.active, updated=state.updated, acquired=state.acquired,
                       carved=state.carved, memory=state.memory,
                       max_occluders=state.max_occluders)


@functools.partial(jax.jit, static_argnames=("planner", "max_occupied", "method"))
def _run_episode(arrays: SceneArrays, config: PlannerConfig, initial_view, key, *,
                 planner: str, max_occupied: int, method: str) -> EpisodeResult:
  state = _initial_state(arrays, config, initial_view)
  body = functools.partial(_step, arrays=arrays, config=config, key=key, planner=planner,
                           max_occupied=max_occupied, method=method)
  state, _ = jax.lax.scan(lambda s, _: (body(s), None), state, None,
                          length=config.budget - 1)
  return _result(state)


def run_episode(arrays: SceneArrays, config: PlannerConfig, *, initial_view, planner: str,
                key=None, max_occupied: int | None = None,
                method: str = "auto") -> EpisodeResult:
  """Plays one active-reconstruction episode in one compiled call.

  Args:
    arrays: the scene's :class:`~matisse_jax.sim.SceneArrays`.
    config: a :class:`~matisse_jax.PlannerConfig` with scalar float leaves
      (``vmap`` over batched ones); its ``grid_size``, ``token_grid`` and
      ``metric`` must equal the scene's. ``budget`` counts the initial view.
    initial_view: scalar int index of a valid candidate, acquired first (may
      be traced).
    planner: static, one of :data:`PLANNERS` (see the module docstring).
    key: a PRNG key, required by ``"random"`` (ignored by the others).
    max_occupied: static bound on the occluding tokens of the depth buffer
      (see :func:`~matisse_jax.scene_gains`); default ``O * Q``, which never
      drops a token (with a concrete ``arrays.object_mask``, the real
      objects' ``O * Q``, so that a padded scene runs the same program as
      the unpadded one). A smaller bound is faster but silently ignores the
      tokens past it.
    method: static search method of ``"matisse-rh"`` (see
      :func:`~matisse_jax.receding_horizon`).

  Returns:
    An :class:`EpisodeResult`.
  """
  if not isinstance(arrays, SceneArrays):
    raise ValueError(f"arrays must be a SceneArrays, got {type(arrays).__name__}")
  if not isinstance(config, PlannerConfig):
    raise ValueError(f"config must be a PlannerConfig, got {type(config).__name__}")
  if planner not in PLANNERS:
    raise ValueError(f"planner must be one of {PLANNERS}, got {planner!r}")
  if method not in METHODS:
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")
  check_scene_config(arrays, config)
  num_objects = arrays.num_objects
  if arrays.object_mask is not None and _checks.is_concrete(arrays.object_mask):
    num_objects = max(1, int(jnp.sum(arrays.object_mask)))
  num_tokens = num_objects * arrays.num_tokens
  max_occupied = num_tokens if max_occupied is None else max_occupied
  max_occupied = _checks.check_static_int("max_occupied", max_occupied, minimum=1)
  initial_view = jnp.asarray(initial_view)
  _checks.check_integer("initial_view", initial_view)
  if initial_view.ndim != 0:
    raise ValueError(f"initial_view must be a scalar index, got shape {initial_view.shape}")
  if _checks.is_concrete(initial_view, arrays.valid):
    index = int(initial_view)
    if not 0 <= index < arrays.num_candidates or not bool(arrays.valid[index]):
      raise ValueError(f"initial_view must be the index of a valid candidate in "
                       f"[0, {arrays.num_candidates}), got {index}")
  if key is None:
    if planner == "random":
      raise ValueError("key is required for planner='random'")
    key = jax.random.PRNGKey(0)
  return _run_episode(arrays, config, initial_view.astype(jnp.int32), key, planner=planner,
                      max_occupied=max_occupied, method=method)


def episode_metrics(arrays: SceneArrays, result: EpisodeResult, **options) -> ReconstructionMetrics:
  """Chamfer (mm), IoU and coverage of an episode's final reconstruction.

  Args:
    arrays: the scene's :class:`~matisse_jax.sim.SceneArrays`.
    result: an unbatched :class:`EpisodeResult` of that scene.
    **options: ``max_points`` and ``chunk`` of
      :func:`~matisse_jax.sim.reconstruction_metrics`.

  Returns:
    A :class:`~matisse_jax.sim.ReconstructionMetrics` of [O] arrays.
  """
  if not isinstance(result, EpisodeResult):
    raise ValueError(f"result must be an EpisodeResult, got {type(result).__name__}")
  return reconstruction_metrics(arrays, result.carved, result.acquired, **options)
