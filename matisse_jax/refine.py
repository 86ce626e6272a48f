"""Continuous view refinement: gradient ascent on a smooth surrogate of the view gain.

The discrete planners choose among a fixed candidate set. :func:`refine_view`
starts from the chosen candidate's position and moves the camera centre
continuously (the camera always looks at the scene target) to increase the
one-step score ``IG_scene(c) * w(c; S)`` (docs/math.md), then keeps
the refined pose only when its *true* score is higher.

Surrogate (:func:`surrogate_gain`). The true gain uses the hard sampled ray
z-buffer of :mod:`matisse_jax.visibility`, whose visibility is piecewise
constant in the pose (zero gradient almost everywhere). The surrogate keeps
the same samples, the same exact ray-cube tests and the same static boxes,
but softens the depth comparison and the image border:

* depth test: a sample of token ``q`` whose ray enters the cube at depth
  ``d`` (a sample that hits it), in a cell whose nearest entry is at depth
  ``z``, makes ``q`` visible with weight
  ``max over samples sigmoid((z - d + delta) / t_d)``; ``delta``
  (``depth_offset``) and ``t_d`` (``depth_temperature``) are given in token
  edges. A token that holds its cell (``z = d``) gets ``sigmoid(delta / t_d)``
  (0.88 with the defaults 0.5 and 0.25), a token one token edge behind the
  front surface 0.12. The gradient flows through ``d`` and, by the
  scatter-max, through the nearest entry ``z``: at silhouettes, where
  visibility changes, it says how the depth gaps move with the pose.
* frustum: ``sigmoid(u_max / t_px) * sigmoid((W - u_min) / t_px)`` and the
  same along ``v``, for the token's screen box ``[u_min, u_max] x
  [v_min, v_max]`` (``pixel_temperature`` ``t_px`` in pixels, default 1):
  the box overlaps the image.

The soft visibility is summed with the uncertainty ``U``, object-balanced as
in :func:`~matisse_jax.scene_gains`, and multiplied by the exploration factor
``w(c; S)`` (computed here with a safe norm, so that its gradient is defined
where ``c`` coincides with an acquired pose). The cell layout of the buffer
(which cells a footprint covers) is piecewise constant, so the surrogate is
piecewise smooth. With sharp temperatures (``t_d, delta -> 0`` with
``delta / t_d -> inf``, ``t_px -> 0``) its visibility becomes the hard one
and the surrogate equals the hard scene gain (tested).

Optimization. Adam (optax) on the camera centre for ``steps`` (default 40)
steps of learning rate ``learning_rate * space.scale`` (default 0.03: 3 cm
steps in the 1 m cube of the object setting; on the first 10 single-object
development meshes 0.003, 0.03 and 0.1 raised the true score of the first
planned step by 3%, 5% and 6%), projected after every step
onto the :class:`ActionSpace` (the axis-aligned cube of positions, or the
spherical cap) and pushed out of the nearest obstacle box (occupied token
cube or static box) to ``min_distance``, alternately for a few rounds. The
true score (hard visibility through :func:`~matisse_jax.scene_gains`, times
:func:`~matisse_jax.exploration_factor`) of every iterate is computed in one
batched call; the best iterate that satisfies all constraints exactly is
kept when its true score beats the start's, otherwise the discrete view is
returned (a tie keeps the discrete view). Refinement therefore never lowers
the true score.

Everything is pure and jit-compiled; ``vmap`` :func:`refine_view` over
starts, uncertainties or configurations.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from matisse_jax import _checks
from matisse_jax import action_spaces
from matisse_jax import deprecation
from matisse_jax import camera as camera_lib
from matisse_jax import planning
from matisse_jax import visibility
from matisse_jax.camera import Camera
# The action space has its own module; its names stay importable from here.
from matisse_jax.action_spaces import (KINDS, ActionSpace, action_space,  # noqa: F401
                                      box_action_space, feasible, project_to_space,
                                      sphere_action_space)
from matisse_jax.candidates import cameras_looking_at
from matisse_jax.config import PlannerConfig
from matisse_jax import scoring
from matisse_jax.scoring import ExplorationTerms
from matisse_jax.scoring import check_acquired
from matisse_jax.scoring import exploration_factor_unchecked
from matisse_jax.planning import PlannerState, PlanningScene
from matisse_jax.scene_arrays import SceneArrays

DEFAULT_STEPS = 40
DEFAULT_LEARNING_RATE = 0.03
DEFAULT_DEPTH_TEMPERATURE = 0.25
DEFAULT_DEPTH_OFFSET = 0.5
DEFAULT_PIXEL_TEMPERATURE = 1.0
CLEARANCE_ROUNDS = 3
"""Alternating rounds of action-space projection and obstacle push-out per step."""


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class Refinement:
  """The outcome of :func:`refine_view` (a pytree; leading axes under ``vmap``).

  Attributes:
    position: [3] float32 the returned camera centre (the refined one when
      ``kept``, else the start).
    camera: unbatched :class:`~matisse_jax.Camera` at ``position`` looking
      at the target.
    discrete_gain: [] float32 true score ``IG_scene * w`` of the start.
    refined_gain: [] float32 best true score among the refined iterates that
      satisfy the constraints (``-inf`` when none does).
    kept: [] bool whether the refined pose was kept (its true score beats
      the start's).
    iterate: [] int32 the Adam step of the returned pose (0: the start).
  """

  position: jax.Array  # [3]
  camera: Camera  # []
  discrete_gain: jax.Array  # []
  refined_gain: jax.Array  # []
  kept: jax.Array  # []
  iterate: jax.Array  # []

  @property
  def gain(self) -> jax.Array:
    """[] the true score of the returned pose, ``max(discrete, refined)``."""
    return jnp.where(self.kept, self.refined_gain, self.discrete_gain)


def _normalize(v):
  norm = jnp.sqrt(jnp.maximum(jnp.sum(v * v, axis=-1, keepdims=True), 1e-30))
  return v / norm


def look_at_pose(eye, target, up=(0.0, 0.0, 1.0)) -> jax.Array:
  """Deprecated alias of :func:`~matisse_jax.look_at` (removed in the next release)."""
  deprecation.warn("matisse_jax.refine.look_at_pose", "use matisse_jax.look_at")
  return camera_lib.look_at(eye, target, up)


def _occluders(occupied, token_grid):
  grid = occupied.reshape(-1, token_grid, token_grid, token_grid)
  return visibility.exposed_tokens(grid).reshape(occupied.shape)


def soft_visibility(camera: Camera, points, in_buffer, half_size, occluder_boxes=None,
                    group=None, *, depth_temperature, depth_offset, pixel_temperature,
                    buffer_size: int, splats: int, num_groups: int = 1) -> jax.Array:
  """Soft visibility [M] of M tokens from one camera (see the module docstring).

  Unbatched (one camera); no checks. Temperatures and the offset are in
  token edges (depth) and pixels (frustum). The samples, their exact ray
  tests and the static boxes are the hard kernel's
  (:func:`~matisse_jax.visibility.ray_samples`); only the depth comparison
  and the image border are softened.

  Args:
    camera: unbatched camera.
    points: [M, 3] token centres.
    in_buffer: [M] bool tokens that enter the depth buffer (the others get 0).
    half_size: [M] half token edges.
    occluder_boxes: optional [K, 2, 3] static boxes.
    group: optional [M] int32 object of each token: one buffer per object
      (static ``num_groups`` of them), as in the hard kernel.
    depth_temperature: scalar ``t_d`` in token edges.
    depth_offset: scalar ``delta`` in token edges.
    pixel_temperature: scalar ``t_px`` in pixels.
    buffer_size: static buffer cells per axis.
    splats: static samples per footprint axis.

  Returns:
    [M] soft visibility in [0, 1].
  """
  half_extent = jnp.broadcast_to(half_size[:, None], (half_size.shape[0], 3))
  samples = visibility.ray_samples(camera, points, in_buffer, half_extent, occluder_boxes,
                                   group, buffer_size=buffer_size, splats=splats,
                                   num_groups=num_groups)
  num_cells = num_groups * buffer_size * buffer_size
  nearest = jnp.zeros((num_cells + 1,), samples.entry.dtype)
  nearest = nearest.at[samples.cell.reshape(-1)].max(samples.entry.reshape(-1),
                                                     mode="promise_in_bounds")
  # Depths (1 / inverse depth) of the sample's own entry and of its cell's front.
  depth = 1.0 / jnp.where(samples.hit, samples.entry, 1.0)
  front = (nearest[samples.cell] if samples.lookup is None
           else jnp.max(nearest[samples.lookup], axis=-1))
  front = 1.0 / jnp.where(samples.hit, front, 1.0)
  edge = 2.0 * half_size[:, None]
  # The hard test's tie tolerance, so that the sharp limit equals it exactly.
  front = front * (1.0 + visibility.TIE_TOLERANCE)
  margin = (front - depth + depth_offset * edge) / (depth_temperature * edge)
  depth_test = jnp.max(jnp.where(samples.hit, jax.nn.sigmoid(margin), 0.0), axis=1)

  # The frustum factor: the token's screen box overlaps the image.
  def overlap(low, high, extent):
    return jax.nn.sigmoid(high / pixel_temperature) * jax.nn.sigmoid((extent - low)
                                                                      / pixel_temperature)

  frustum = (overlap(*samples.u_range, float(camera.width))
             * overlap(*samples.v_range, float(camera.height)))
  return jnp.where(in_buffer, depth_test * frustum, 0.0)


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class _Softness:
  """The surrogate's temperatures and offset (a pytree of scalars; see the module docstring)."""

  depth_temperature: jax.Array
  depth_offset: jax.Array
  pixel_temperature: jax.Array


def _surrogate(position, scene, occupied, occluders, uncertainty, active, softness: _Softness, *,
               max_occupied, buffer_size, splats):
  """[] the surrogate scene gain at ``position`` (the camera looking at ``scene.target``)."""
  dtype = position.dtype
  # The floored norm keeps the surrogate's gradient finite everywhere.
  pose = camera_lib.look_at_unchecked(position, jnp.asarray(scene.target, dtype),
                                      jnp.asarray((0.0, 0.0, 1.0), dtype), normalize=_normalize)
  camera = Camera(intrinsics=scene.cameras.intrinsics[0].astype(dtype), world_from_camera=pose,
                  width=scene.cameras.width, height=scene.cameras.height)
  num_objects, num_tokens = occupied.shape
  points = scene.token_centers.reshape(-1, 3).astype(dtype)
  in_buffer = (occluders & occupied).reshape(-1)
  half = 0.5 * jnp.broadcast_to(jnp.reshape(scene.token_size, (-1, 1)).astype(dtype),
                                (num_objects, num_tokens)).reshape(-1)
  index, mask = visibility.compact_indices(in_buffer, max_occupied)
  gather = jnp.minimum(index, points.shape[0] - 1)
  boxes = None if scene.occluder_boxes is None else scene.occluder_boxes.astype(dtype)
  group = visibility.object_blocks(num_objects, num_tokens)[gather]
  visible = soft_visibility(camera, points[gather], mask, half[gather], boxes, group,
                            depth_temperature=softness.depth_temperature,
                            depth_offset=softness.depth_offset,
                            pixel_temperature=softness.pixel_temperature,
                            buffer_size=buffer_size, splats=splats, num_groups=num_objects)
  weight = scoring.token_weights(occupied, uncertainty.astype(dtype), active)
  weight = jnp.concatenate([weight, jnp.zeros(1, weight.dtype)])[index]
  return visible @ weight


def _soft_exploration(position, terms: ExplorationTerms):
  """[] ``w(c; S)`` of one position, with the floored angular norm (a finite gradient)."""
  return exploration_factor_unchecked(position[None], terms, safe_norm=True)[0]


_STATIC = ("width", "height", "max_occupied", "buffer_size", "splats",
           "metric")


def surrogate_gain(position: ArrayLike, arrays: SceneArrays, occupied: ArrayLike,
                   uncertainty: ArrayLike, active: ArrayLike, *, acquired: ArrayLike | None = None,
                   acquired_mask: ArrayLike | None = None, lam: ArrayLike = 0.0,
                   ell: ArrayLike = 1.0, depth_temperature: ArrayLike = DEFAULT_DEPTH_TEMPERATURE,
                   depth_offset: ArrayLike = DEFAULT_DEPTH_OFFSET,
                   pixel_temperature: ArrayLike = DEFAULT_PIXEL_TEMPERATURE,
                   max_occupied: int | None = None,
                   buffer_size: int = visibility.DEFAULT_BUFFER_SIZE, splats: int | None = None,
                   footprint_scale: float | None = None) -> jax.Array:
  """Smooth surrogate of ``IG_scene(c) * w(c; S)`` at a continuous camera centre.

  The camera at ``position`` looks at ``arrays.target`` with the candidates'
  intrinsics. Differentiable in ``position`` (``jax.grad``); float64 inputs
  under ``jax.enable_x64(True)`` give a float64 result.

  Args:
    position: [3] camera centre.
    arrays: the scene's :class:`~matisse_jax.sim.SceneArrays` (candidate
      intrinsics, image size, target, tokens).
    occupied: [O, Q] bool token occupancy of the current reconstruction.
    uncertainty: [O, Q] evidential uncertainty ``U``.
    active: [O] bool objects still reconstructed.
    acquired: optional [S, 3] acquired poses (no exploration factor if None).
    acquired_mask: [S] bool real rows of ``acquired``.
    lam: exploration strength.
    ell: exploration length scale (the scene's metric).
    depth_temperature: ``t_d`` in token edges (> 0).
    depth_offset: ``delta`` in token edges (>= 0).
    pixel_temperature: ``t_px`` in pixels (> 0).
    max_occupied: static bound on the buffer's tokens (default ``O * Q``).
    buffer_size: static buffer cells per axis.
    splats: static samples per footprint axis (default as the hard gain's,
      :func:`~matisse_jax.visibility.resolve_splats` of ``max_occupied``).
    footprint_scale: deprecated, ignored.

  The static boxes of ``arrays.occluder_boxes`` occlude, as in the hard gain.

  Returns:
    [] the surrogate score (dtype of ``position``).
  """
  visibility.warn_footprint_scale(footprint_scale)
  position = jnp.asarray(position)
  _checks.check_floating("position", position)
  _checks.check_shape("position", position, (3,))
  _checks.check_finite("position", position)
  occupied, uncertainty, active = _check_state(arrays, occupied, uncertainty, active)
  if acquired is None:
    acquired = jnp.zeros((1, 3), position.dtype)
    acquired_mask = jnp.zeros(1, bool)
  acquired, acquired_mask = check_acquired(acquired, acquired_mask)
  for name, value in (("depth_temperature", depth_temperature),
                      ("pixel_temperature", pixel_temperature)):
    _checks.check_positive(name, _checks.check_real_scalar(name, value))
  _checks.check_nonnegative("depth_offset", _checks.check_real_scalar("depth_offset", depth_offset))
  max_occupied = _max_occupied(arrays, max_occupied)
  splats = visibility.resolve_splats(splats, max_occupied)
  terms = ExplorationTerms(acquired=acquired.astype(position.dtype), acquired_mask=acquired_mask,
                           lam=jnp.asarray(lam, position.dtype),
                           ell=jnp.asarray(ell, position.dtype),
                           center=arrays.target.astype(position.dtype), metric=arrays.metric)
  softness = _Softness(depth_temperature, depth_offset, pixel_temperature)
  return _surrogate_score(position, arrays, occupied, uncertainty, active, terms, softness,
                          max_occupied=max_occupied, buffer_size=buffer_size, splats=splats)


@functools.partial(jax.jit, static_argnames=("max_occupied", "buffer_size", "splats"))
def _surrogate_score(position, arrays, occupied, uncertainty, active, terms, softness, *,
                     max_occupied, buffer_size, splats):
  occluders = _occluders(occupied, arrays.token_grid)
  gain = _surrogate(position, arrays, occupied, occluders, uncertainty, active, softness,
                    max_occupied=max_occupied, buffer_size=buffer_size, splats=splats)
  return gain * _soft_exploration(position, terms)


def _check_state(arrays, occupied, uncertainty, active):
  _checks.check_type("scene", arrays, PlanningScene)
  occupied = jnp.asarray(occupied)
  uncertainty = jnp.asarray(uncertainty)
  active = jnp.asarray(active)
  shape = (arrays.num_objects, arrays.num_tokens)
  _checks.check_bool("occupied", occupied)
  _checks.check_shape("occupied", occupied, shape)
  _checks.check_floating("uncertainty", uncertainty)
  _checks.check_shape("uncertainty", uncertainty, shape)
  _checks.check_finite("uncertainty", uncertainty)
  _checks.check_bool("active", active)
  _checks.check_shape("active", active, (arrays.num_objects,))
  return occupied, uncertainty, active


def _max_occupied(arrays, max_occupied):
  total = arrays.num_objects * arrays.num_tokens
  max_occupied = total if max_occupied is None else max_occupied
  return _checks.check_static_int("max_occupied", max_occupied, minimum=1)


def refine_view(scene: planning.PlanningScene | SceneArrays, *positional,
                start: ArrayLike | None = None, state: PlannerState | None = None,
                occupied: ArrayLike | None = None, uncertainty: ArrayLike | None = None,
                active: ArrayLike | None = None, acquired: ArrayLike | None = None,
                acquired_mask: ArrayLike | None = None, config: PlannerConfig, space: ActionSpace,
                obstacles: ArrayLike | None = None, steps: int = DEFAULT_STEPS,
                learning_rate: ArrayLike = DEFAULT_LEARNING_RATE,
                depth_temperature: ArrayLike = DEFAULT_DEPTH_TEMPERATURE,
                depth_offset: ArrayLike = DEFAULT_DEPTH_OFFSET,
                pixel_temperature: ArrayLike = DEFAULT_PIXEL_TEMPERATURE,
                max_occupied: int | None = None) -> Refinement:
  """Refines a camera centre by projected Adam on the surrogate score (jit-compiled).

  See the module docstring. The start (usually the best discrete candidate,
  greedy or receding horizon) must satisfy the constraints; it is returned
  unless a refined iterate has a strictly higher true score.

  Give the planner's situation either as one ``state`` or as the five
  keyword arrays ``occupied``, ``uncertainty``, ``active``, ``acquired`` and
  ``acquired_mask``. (The positional form ``refine_view(scene, occupied,
  uncertainty, active, acquired, acquired_mask, start, ...)`` is deprecated.)

  Args:
    scene: a :class:`~matisse_jax.PlanningScene` (your own cameras' intrinsics
      and image size, tokens, target and metric) or a
      :class:`~matisse_jax.SceneArrays`.
    start: [3] camera centre to start from.
    state: a :class:`~matisse_jax.PlannerState`: its token occupancy, its
      evidential uncertainty under ``config.alpha``, its active objects and
      the poses it took.
    occupied: [O, Q] bool token occupancy of the current reconstruction.
    uncertainty: [O, Q] evidential uncertainty ``U`` of the current memory.
    active: [O] bool objects still reconstructed.
    acquired: [S, 3] poses acquired so far (rows with a False mask ignored).
    acquired_mask: [S] bool.
    config: :class:`~matisse_jax.PlannerConfig` (``lam``, ``ell``; scalar
      leaves, ``vmap`` over batched ones).
    space: the :class:`ActionSpace` (:func:`action_space` of the scene).
    obstacles: [O, Q] bool tokens to keep ``space.min_distance`` from;
      defaults to ``occupied`` (the reconstruction, which reads no ground
      truth).
    steps: static number of Adam steps (>= 1).
    learning_rate: Adam learning rate as a fraction of ``space.scale``.
    depth_temperature: surrogate ``t_d`` in token edges.
    depth_offset: surrogate ``delta`` in token edges.
    pixel_temperature: surrogate ``t_px`` in pixels.
    max_occupied: static bound on the buffer's tokens (default ``O * Q``).

  Returns:
    A :class:`Refinement`.
  """
  arrays = scene
  _checks.check_type("config", config, PlannerConfig)
  if positional:
    if len(positional) != 6 or state is not None:
      raise ValueError("refine_view takes the scene positionally and the rest by keyword "
                       "(state=... or occupied=..., uncertainty=..., ...), and start=...")
    deprecation.warn("refine_view(scene, occupied, uncertainty, active, acquired, "
                     "acquired_mask, start)", "pass state= (or the arrays by keyword) and start=")
    occupied, uncertainty, active, acquired, acquired_mask, start = positional
  if state is not None:
    _checks.check_type("state", state, PlannerState)
    if any(x is not None for x in (occupied, uncertainty, active, acquired, acquired_mask)):
      raise ValueError("pass either state or the arrays (occupied, uncertainty, ...), not both")
    occupied = planning.token_occupancy(state, arrays)
    uncertainty = planning.evidential_token_uncertainty(state, config)
    active, acquired, acquired_mask = state.active, state.poses, state.taken
  if start is None or any(x is None for x in (occupied, uncertainty, active, acquired,
                                              acquired_mask)):
    raise ValueError("refine_view needs start= and either state= or all of occupied, "
                     "uncertainty, active, acquired and acquired_mask")
  occupied, uncertainty, active = _check_state(arrays, occupied, uncertainty, active)
  acquired, acquired_mask = check_acquired(acquired, acquired_mask)
  _checks.check_type("space", space, ActionSpace)
  _checks.check_choice("space.kind", space.kind, KINDS)
  start = jnp.asarray(start)
  _checks.check_floating("start", start)
  _checks.check_shape("start", start, (3,))
  _checks.check_finite("start", start)
  obstacles = occupied if obstacles is None else jnp.asarray(obstacles)
  _checks.check_bool("obstacles", obstacles)
  _checks.check_shape("obstacles", obstacles, occupied.shape)
  steps = _checks.check_static_int("steps", steps, minimum=1)
  learning_rate = _checks.check_real_scalar("learning_rate", learning_rate)
  _checks.check_positive("learning_rate", learning_rate)
  for name, value in (("depth_temperature", depth_temperature),
                      ("pixel_temperature", pixel_temperature)):
    _checks.check_positive(name, _checks.check_real_scalar(name, value))
  _checks.check_nonnegative("depth_offset", _checks.check_real_scalar("depth_offset", depth_offset))
  max_occupied = _max_occupied(arrays, max_occupied)
  softness = _Softness(depth_temperature, depth_offset, pixel_temperature)
  return _refine_view(arrays, occupied, uncertainty, active, acquired, acquired_mask,
                      start.astype(jnp.float32), config, space, obstacles, learning_rate,
                      softness, steps=steps, max_occupied=max_occupied)


@functools.partial(jax.jit, static_argnames=("steps", "max_occupied"))
def _refine_view(arrays, occupied, uncertainty, active, acquired, acquired_mask, start, config,
                 space, obstacles, learning_rate, softness, *, steps, max_occupied):
  acquired = acquired.astype(jnp.float32)
  occluders = _occluders(occupied, arrays.token_grid)
  intrinsics = arrays.cameras.intrinsics[0]
  width, height = arrays.cameras.width, arrays.cameras.height
  terms = ExplorationTerms(acquired=acquired, acquired_mask=acquired_mask, lam=config.lam,
                           ell=config.ell, center=arrays.target, metric=arrays.metric)

  def objective(position):
    gain = _surrogate(position, arrays, occupied, occluders, uncertainty, active, softness,
                      max_occupied=max_occupied, buffer_size=visibility.DEFAULT_BUFFER_SIZE,
                      splats=visibility.resolve_splats(None, max_occupied))
    return gain * _soft_exploration(position, terms)

  lower, upper, mask = action_spaces.obstacle_boxes(space, arrays.token_centers, arrays.token_size, obstacles)

  def constrain(position):
    for _ in range(CLEARANCE_ROUNDS):
      position = project_to_space(space, position)
      position = action_spaces.push_clear(position, lower, upper, mask, space.min_distance)
    return position

  import optax  # noqa: PLC0415 (loaded on first use: `import matisse_jax` stays light)

  optimizer = optax.adam(learning_rate * space.scale)

  def step(carry, _):
    position, state = carry
    gradient = jax.grad(objective)(position)
    # Ascent: optax minimizes, so feed it the negated gradient.
    updates, state = optimizer.update(-gradient, state, position)
    position = constrain(optax.apply_updates(position, updates))
    return (position, state), position

  _, path = jax.lax.scan(step, (start, optimizer.init(start)), None, length=steps)
  trajectory = jnp.concatenate([start[None], path])  # [steps + 1, 3]
  cameras = cameras_looking_at(trajectory, arrays.target, intrinsics=intrinsics, width=width,
                               height=height)
  iterates = dataclasses.replace(arrays.planning_scene, positions=trajectory, cameras=cameras,
                                 valid=jnp.ones(steps + 1, bool))
  gains, _ = planning.visible_uncertainty_gains(iterates, occupied, uncertainty, active,
                                                max_occupied=max_occupied)
  factors = exploration_factor_unchecked(trajectory, terms)
  scores = gains * factors  # [steps + 1]
  ok = feasible(space, trajectory, arrays.token_centers, arrays.token_size, obstacles)
  refined = jnp.where(ok[1:], scores[1:], -jnp.inf)
  best = jnp.argmax(refined)
  kept = refined[best] > scores[0]
  iterate = jnp.where(kept, best + 1, 0).astype(jnp.int32)
  camera = jax.tree_util.tree_map(lambda leaf: leaf[iterate], cameras)
  return Refinement(position=trajectory[iterate], camera=camera, discrete_gain=scores[0],
                    refined_gain=refined[best], kept=kept, iterate=iterate)
