"""Where a camera may go: the action space of continuous view refinement.

An :class:`ActionSpace` is the set of camera centres a refined view may take:
the axis-aligned cube spanned by the candidate positions (the paper's cube;
Euclidean pose distance) or a spherical cap around the target (angular pose
distance), clear of every obstacle box (occupied token cubes and static
boxes) by ``min_distance``. :func:`action_space` builds it from a scene's
candidates, :func:`sphere_action_space` and :func:`box_action_space` from
explicit shapes; :func:`project_to_space`, :func:`push_clear` and
:func:`feasible` are the projections and the exact check that
:func:`~matisse_jax.refine_view` uses.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
import numpy as np

from matisse_jax import _checks
from matisse_jax import scoring
from matisse_jax.candidates import valid_positions
from matisse_jax.planning import PlanningScene

KINDS = ("cube", "cap")

_TOLERANCE = 1e-5  # metres (and cosines): slack of the exact constraint checks


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class ActionSpace:
  """Where a camera centre may be: a cube or a spherical cap, clear of obstacles.

  K static boxes.

  Attributes:
    center: [3] float32 the point the cameras look at (and the cap's centre).
    lower: [3] float32 minimum corner of the cube (``"cube"``).
    upper: [3] float32 maximum corner of the cube (``"cube"``).
    radius: [] float32 cap radius (``"cap"``).
    axis: [3] float32 unit pole of the cap (``"cap"``).
    cos_max: [] float32 cosine of the cap's polar half-angle (``"cap"``).
    static_lower: [K, 3] float32 minimum corners of the static boxes.
    static_upper: [K, 3] float32 maximum corners of the static boxes.
    min_distance: [] float32 clearance from every obstacle (metres).
    kind: static ``"cube"`` or ``"cap"``.
  """

  center: jax.Array  # [3]
  lower: jax.Array  # [3]
  upper: jax.Array  # [3]
  radius: jax.Array  # []
  axis: jax.Array  # [3]
  cos_max: jax.Array  # []
  static_lower: jax.Array  # [K, 3]
  static_upper: jax.Array  # [K, 3]
  min_distance: jax.Array  # []
  kind: str = dataclasses.field(metadata=dict(static=True))

  @property
  def scale(self) -> jax.Array:
    """[] the size of the space (cube: longest edge; cap: radius), the step unit."""
    if self.kind == "cube":
      return jnp.max(self.upper - self.lower)
    return self.radius


def action_space(scene: PlanningScene | None = None, *, positions: ArrayLike | None = None,
                 target: ArrayLike | None = None, metric: str | None = None,
                 bounds: ArrayLike | None = None, static_boxes: ArrayLike | None = None,
                 min_distance: ArrayLike = 0.0) -> ActionSpace:
  """The action space spanned by candidate positions (host side).

  Euclidean pose distance (object and room settings): the axis-aligned box
  of the positions (the paper's cube), intersected with ``bounds`` shrunk by
  ``min_distance``. Angular (tabletop): the spherical cap around the
  vertical through ``target``, with the positions' mean radius and their
  widest polar angle.

  Give either ``scene`` (any object with the attributes ``positions``,
  ``target``, ``metric``, ``bounds``, ``static_boxes`` and ``min_distance``,
  e.g. a :class:`~matisse_jax.sim.Scene`) or the keyword arguments.

  Args:
    scene: optional object carrying the arguments below as attributes.
    positions: [N, 3] candidate camera centres.
    target: [3] the point the cameras look at.
    metric: ``"euclidean"`` (cube) or ``"angular"`` (cap).
    bounds: optional [2, 3] lower and upper corner of the free space.
    static_boxes: optional [K, 2, 3] static obstacle boxes (lower, upper).
    min_distance: clearance from every obstacle (metres).

  Returns:
    An :class:`ActionSpace`.
  """
  if scene is not None:
    positions, target, metric = scene.positions, scene.target, scene.metric
    bounds, static_boxes, min_distance = scene.bounds, scene.static_boxes, scene.min_distance
  if positions is None or target is None or metric is None:
    raise ValueError("action_space needs a scene or positions, target and metric")
  _checks.check_choice("metric", metric, scoring.METRICS)
  positions = np.asarray(positions, np.float64)
  target = np.asarray(target, np.float64)
  if positions.ndim != 2 or positions.shape[1] != 3 or len(positions) == 0:
    raise ValueError(f"positions must have shape [N, 3] with N >= 1, got {positions.shape}")
  lower, upper = positions.min(axis=0), positions.max(axis=0)
  if bounds is not None:
    bounds = np.asarray(bounds, np.float64)
    lower = np.maximum(lower, bounds[0] + min_distance)
    upper = np.minimum(upper, bounds[1] - min_distance)
  axis = np.array([0.0, 0.0, 1.0])
  offsets = positions - target
  distances = np.linalg.norm(offsets, axis=1)
  radius = float(np.mean(distances))
  cos_max = float(np.min(offsets @ axis / np.maximum(distances, 1e-12)))
  boxes = np.zeros((0, 2, 3)) if static_boxes is None else static_boxes
  boxes = np.asarray(boxes, np.float64).reshape(-1, 2, 3)
  return ActionSpace(
      center=jnp.asarray(target, jnp.float32), lower=jnp.asarray(lower, jnp.float32),
      upper=jnp.asarray(upper, jnp.float32), radius=jnp.float32(radius),
      axis=jnp.asarray(axis, jnp.float32), cos_max=jnp.float32(cos_max),
      static_lower=jnp.asarray(boxes[:, 0], jnp.float32),
      static_upper=jnp.asarray(boxes[:, 1], jnp.float32),
      min_distance=jnp.float32(min_distance),
      kind="cap" if metric == "angular" else "cube")


def _boxes(static_boxes) -> np.ndarray:
  boxes = np.zeros((0, 2, 3)) if static_boxes is None else static_boxes
  return np.asarray(boxes, np.float64).reshape(-1, 2, 3)


def sphere_action_space(center: ArrayLike, radius: ArrayLike, *, axis: ArrayLike = (0.0, 0.0, 1.0),
                        max_polar_deg: ArrayLike = 180.0, static_boxes: ArrayLike | None = None,
                        min_distance: ArrayLike = 0.0) -> ActionSpace:
  """Camera centres on a sphere (or a cap of it) around ``center``, looking at it.

  Args:
    center: [3] the sphere's centre, the point the cameras look at.
    radius: the sphere's radius (> 0, metres).
    axis: [3] the cap's pole (normalized here).
    max_polar_deg: the widest angle from ``axis`` (180: the whole sphere).
    static_boxes: optional [K, 2, 3] static obstacle boxes (lower, upper).
    min_distance: clearance from every obstacle (metres).

  Returns:
    An :class:`ActionSpace` of kind ``"cap"``.
  """
  axis = np.asarray(axis, np.float64)
  if axis.shape != (3,) or not np.linalg.norm(axis) > 0:
    raise ValueError(f"axis must be a non-zero [3] vector, got {axis}")
  if not float(radius) > 0:
    raise ValueError(f"radius must be > 0, got {radius}")
  if not 0.0 < float(max_polar_deg) <= 180.0:
    raise ValueError(f"max_polar_deg must lie in (0, 180], got {max_polar_deg}")
  boxes = _boxes(static_boxes)
  return ActionSpace(
      center=jnp.asarray(center, jnp.float32), lower=jnp.asarray(center, jnp.float32),
      upper=jnp.asarray(center, jnp.float32), radius=jnp.float32(radius),
      axis=jnp.asarray(axis / np.linalg.norm(axis), jnp.float32),
      cos_max=jnp.float32(np.cos(np.deg2rad(float(max_polar_deg)))),
      static_lower=jnp.asarray(boxes[:, 0], jnp.float32),
      static_upper=jnp.asarray(boxes[:, 1], jnp.float32),
      min_distance=jnp.float32(min_distance), kind="cap")


def box_action_space(lower: ArrayLike, upper: ArrayLike, *, center: ArrayLike,
                     static_boxes: ArrayLike | None = None,
                     min_distance: ArrayLike = 0.0) -> ActionSpace:
  """Camera centres in the axis-aligned box ``[lower, upper]``, looking at ``center``.

  Returns:
    An :class:`ActionSpace` of kind ``"cube"``.
  """
  lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
  if lower.shape != (3,) or upper.shape != (3,) or np.any(lower > upper):
    raise ValueError(f"lower and upper must be [3] corners with lower <= upper, got "
                     f"{lower} and {upper}")
  boxes = _boxes(static_boxes)
  return ActionSpace(
      center=jnp.asarray(center, jnp.float32), lower=jnp.asarray(lower, jnp.float32),
      upper=jnp.asarray(upper, jnp.float32), radius=jnp.float32(0.0),
      axis=jnp.asarray((0.0, 0.0, 1.0), jnp.float32), cos_max=jnp.float32(-1.0),
      static_lower=jnp.asarray(boxes[:, 0], jnp.float32),
      static_upper=jnp.asarray(boxes[:, 1], jnp.float32),
      min_distance=jnp.float32(min_distance), kind="cube")


def _normalize(v):
  norm = jnp.sqrt(jnp.maximum(jnp.sum(v * v, axis=-1, keepdims=True), 1e-30))
  return v / norm


def project_to_space(space: ActionSpace, position) -> jax.Array:
  """[3] the nearest point of the cube, or the nearest point of the cap (no obstacles)."""
  if space.kind == "cube":
    return jnp.clip(position, space.lower, space.upper)
  offset = position - space.center
  direction = _normalize(offset)
  cosine = direction @ space.axis
  across = direction - cosine * space.axis
  helper = jnp.where(jnp.abs(space.axis[0]) < 0.9, jnp.array([1.0, 0.0, 0.0]),
                     jnp.array([0.0, 1.0, 0.0]))
  across = jnp.where(jnp.sum(across * across) < 1e-12, jnp.cross(space.axis, helper), across)
  sine_max = jnp.sqrt(jnp.maximum(1.0 - space.cos_max ** 2, 0.0))
  boundary = space.cos_max * space.axis + sine_max * _normalize(across)
  direction = jnp.where(cosine < space.cos_max, boundary, direction)
  return space.center + space.radius * direction


def obstacle_boxes(space: ActionSpace, token_centers, token_size, obstacles):
  """[P + K, 3] lower and upper corners of every obstacle box and [P + K] mask."""
  num_objects, num_tokens = obstacles.shape
  half = 0.5 * jnp.broadcast_to(jnp.reshape(token_size, (-1, 1)), (num_objects, num_tokens))
  centers = token_centers.reshape(-1, 3)
  half = half.reshape(-1, 1)
  lower = jnp.concatenate([centers - half, space.static_lower])
  upper = jnp.concatenate([centers + half, space.static_upper])
  mask = jnp.concatenate([obstacles.reshape(-1), jnp.ones(space.static_lower.shape[0], bool)])
  return lower, upper, mask


def push_clear(position, lower, upper, mask, min_distance):
  """Moves ``position`` to ``min_distance`` from its nearest obstacle box when nearer."""
  closest = jnp.clip(position, lower, upper)  # [P, 3]
  gap = position - closest
  squared = jnp.where(mask, jnp.sum(gap * gap, axis=-1), jnp.inf)
  nearest = jnp.argmin(squared)
  distance = jnp.sqrt(squared[nearest])
  # Inside a box (distance 0): leave through the nearest face.
  to_lower = position - lower[nearest]
  to_upper = upper[nearest] - position
  depth = jnp.minimum(to_lower, to_upper)
  face = jnp.argmin(depth)
  sign = jnp.where(to_lower[face] < to_upper[face], -1.0, 1.0)
  exit_point = position.at[face].set(
      jnp.where(sign < 0, lower[nearest, face], upper[nearest, face]))
  outward = jnp.where(distance > 0, gap[nearest] / jnp.maximum(distance, 1e-30),
                      jnp.zeros(3).at[face].set(sign))
  base = jnp.where(distance > 0, closest[nearest], exit_point)
  pushed = base + (min_distance * (1.0 + 1e-3)) * outward
  return jnp.where(distance < min_distance, pushed, position)


def feasible(space: ActionSpace, positions, token_centers, token_size, obstacles) -> jax.Array:
  """[N] bool: positions in the action space and clear of every obstacle (exact).

  Args:
    space: the :class:`ActionSpace`.
    positions: [N, 3] camera centres.
    token_centers: [O, Q, 3] token centres.
    token_size: [O] token edges.
    obstacles: [O, Q] bool occupied tokens to keep clear of.

  Returns:
    [N] bool.
  """
  if space.kind == "cube":
    inside = jnp.all((positions >= space.lower - _TOLERANCE)
                     & (positions <= space.upper + _TOLERANCE), axis=-1)
  else:
    offset = positions - space.center
    radius = jnp.linalg.norm(offset, axis=-1)
    cosine = (offset @ space.axis) / jnp.maximum(radius, 1e-30)
    inside = ((jnp.abs(radius - space.radius) <= _TOLERANCE * jnp.maximum(space.radius, 1.0))
              & (cosine >= space.cos_max - _TOLERANCE))
  num_objects, num_tokens = obstacles.shape
  sizes = jnp.broadcast_to(jnp.reshape(token_size, (-1, 1)), (num_objects, num_tokens))
  clear = valid_positions(positions, token_centers.reshape(-1, 3), obstacles.reshape(-1),
                          token_size=sizes.reshape(-1), min_distance=space.min_distance)
  closest = jnp.clip(positions[:, None, :], space.static_lower[None], space.static_upper[None])
  static = jnp.sum((positions[:, None, :] - closest) ** 2, axis=-1)  # [N, K]
  static = jnp.min(static, axis=-1, initial=jnp.inf)
  return inside & clear & (static > 0) & (static >= space.min_distance ** 2)
