"""Candidate camera positions, the cameras that look from them, and validity.

The action spaces of the paper (Table 6): a Cartesian grid in a cube (3x3x3
in a 1 m cube for single objects, 8x8x8 in a 6 m cube for rooms) and
equal-area points on a spherical cap (30 points on a 30 degree cap for the
tabletop). Candidate counts are before validity filtering: a position inside
or too close to occupied geometry is not valid (:func:`valid_positions`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
import numpy as np

from matisse_jax import _checks
from matisse_jax.camera import Camera, look_at_unchecked, make_camera

# The golden angle pi * (3 - sqrt(5)) spreads successive azimuths evenly.
_GOLDEN_ANGLE = float(np.pi * (3.0 - np.sqrt(5.0)))


def _vector3(name: str, value) -> jax.Array:
  value = jnp.asarray(value, jnp.float32)
  _checks.check_shape(name, value, (3,))
  _checks.check_finite(name, value)
  return value


def _scalar(name: str, value) -> jax.Array:
  value = jnp.asarray(value)
  if jnp.ndim(value) != 0:
    raise ValueError(f"{name} must be a scalar, got shape {jnp.shape(value)}")
  if jnp.issubdtype(value.dtype, jnp.complexfloating) or value.dtype == jnp.bool_:
    raise ValueError(f"{name} must be a real number, got dtype {value.dtype}")
  value = value.astype(jnp.float32)
  _checks.check_finite(name, value)
  return value


def cube_grid_positions(*, center: ArrayLike, size: ArrayLike, per_axis: int) -> jax.Array:
  """A Cartesian grid of positions filling an axis-aligned cube.

  The grid includes the cube's faces: along each axis the offsets from
  ``center`` are ``linspace(-size / 2, size / 2, per_axis)`` (endpoints
  included), so 3 per axis in a 1 m cube gives offsets -0.5, 0, 0.5 and the
  centre itself is a candidate (it lies inside the object and is removed by
  :func:`valid_positions`). With ``per_axis = 1`` the only position is
  ``center``.

  Args:
    center: [3] centre of the cube.
    size: scalar edge length of the cube (> 0).
    per_axis: static number of positions along each axis (>= 1).

  Returns:
    [per_axis ** 3, 3] float32 positions; row ``(i * per_axis + j) * per_axis
    + k`` has offset index ``i`` along x, ``j`` along y and ``k`` along z.
  """
  per_axis = _checks.check_static_int("per_axis", per_axis, minimum=1)
  center = _vector3("center", center)
  size = _scalar("size", size)
  _checks.check_positive("size", size)
  # Eager on purpose: jit-compiled, XLA fuses the products and sums, which round
  # differently and move the positions by an ulp (and the results on record with them).
  if per_axis == 1:
    unit = jnp.zeros((1,), jnp.float32)
  else:
    unit = jnp.linspace(-0.5, 0.5, per_axis, dtype=jnp.float32)
  offsets = jnp.stack(jnp.meshgrid(unit, unit, unit, indexing="ij"), axis=-1)
  return center + size * offsets.reshape(-1, 3)


def spherical_cap_positions(*, center: ArrayLike, radius: ArrayLike, half_angle_deg: ArrayLike,
                            count: int, axis: ArrayLike = (0.0, 0.0, 1.0)) -> jax.Array:
  """Equal-area points on a spherical cap around ``axis``.

  By Archimedes' theorem the area of a sphere zone is proportional to its
  height along the axis, so the cap ``cos(theta) >= cos(half_angle)`` is split
  into ``count`` equal-area bands of equal height; point ``k`` sits at the
  middle height of band ``k`` (``cos(theta_k) = 1 - (k + 1/2) / count * (1 -
  cos(half_angle))``) and at azimuth ``k`` times the golden angle, which
  spreads the points evenly around the axis.

  Args:
    center: [3] centre of the sphere (the scene centre).
    radius: scalar sphere radius (> 0).
    half_angle_deg: scalar polar half-angle of the cap in degrees, in (0, 180].
    count: static number of points (>= 1).
    axis: [3] direction of the cap's pole from ``center`` (normalized here;
      must be non-zero).

  Returns:
    [count, 3] float32 positions, ordered from the pole outwards.
  """
  count = _checks.check_static_int("count", count, minimum=1)
  center = _vector3("center", center)
  axis = _vector3("axis", axis)
  radius = _scalar("radius", radius)
  half_angle_deg = _scalar("half_angle_deg", half_angle_deg)
  _checks.check_positive("radius", radius)
  if _checks.is_concrete(half_angle_deg) and not 0.0 < float(half_angle_deg) <= 180.0:
    raise ValueError(f"half_angle_deg must lie in (0, 180], got {float(half_angle_deg)}")
  if _checks.is_concrete(axis) and not float(np.linalg.norm(np.asarray(axis))) > 0.0:
    raise ValueError("axis must be non-zero")

  # Eager on purpose, as in cube_grid_positions.
  pole = axis / jnp.maximum(jnp.linalg.norm(axis), 1e-30)
  # A helper axis far from the pole gives a well-conditioned tangent frame.
  helper = jnp.where(jnp.abs(pole[0]) < 0.9, jnp.array([1.0, 0.0, 0.0]),
                     jnp.array([0.0, 1.0, 0.0]))
  tangent_u = jnp.cross(pole, helper)
  tangent_u = tangent_u / jnp.linalg.norm(tangent_u)
  tangent_v = jnp.cross(pole, tangent_u)

  k = jnp.arange(count, dtype=jnp.float32)
  cap_height = 1.0 - jnp.cos(jnp.deg2rad(half_angle_deg))
  cos_polar = 1.0 - (k + 0.5) / count * cap_height
  sin_polar = jnp.sqrt(jnp.clip(1.0 - cos_polar ** 2, 0.0, 1.0))
  azimuth = k * jnp.float32(_GOLDEN_ANGLE)
  direction = (sin_polar[:, None] * (jnp.cos(azimuth)[:, None] * tangent_u
                                     + jnp.sin(azimuth)[:, None] * tangent_v)
               + cos_polar[:, None] * pole)
  return center + radius * direction


def cameras_looking_at(positions: ArrayLike, target: ArrayLike, *, intrinsics: ArrayLike,
                       width: int, height: int, up: ArrayLike = (0.0, 0.0, 1.0)) -> Camera:
  """A batch of cameras at ``positions``, each looking at ``target``.

  A position that coincides with its target has no defined viewing direction;
  it gets a camera there looking along +x (such a position lies inside the
  geometry and is invalid anyway, e.g. the centre of a 3x3x3 grid).

  Args:
    positions: [N, 3] camera centres.
    target: [3] or [N, 3] points to look at.
    intrinsics: [3, 3] or [N, 3, 3] intrinsic matrices (see
      :func:`matisse_jax.camera.pinhole_intrinsics`).
    width: static image width in pixels.
    height: static image height in pixels.
    up: [3] world up direction (maps to -y on screen).

  Returns:
    A :class:`Camera` of batch shape [N].
  """
  positions = jnp.asarray(positions)
  target = jnp.asarray(target)
  _checks.check_floating("positions", positions)
  _checks.check_shape("positions", positions, (None, 3))
  _checks.check_floating("target", target)
  if jnp.shape(target) not in ((3,), jnp.shape(positions)):
    raise ValueError(f"target must have shape (3,) or {jnp.shape(positions)}, "
                     f"got {jnp.shape(target)}")
  up = jnp.asarray(up, jnp.float32)
  if jnp.ndim(up) < 1 or jnp.shape(up)[-1] != 3:
    raise ValueError(f"up must have shape [..., 3], got {jnp.shape(up)}")
  for name, value in (("positions", positions), ("target", target), ("up", up)):
    _checks.check_finite(name, value)
  poses = _poses_looking_at(positions, target, up)
  return make_camera(intrinsics, poses, width=width, height=height)


@jax.jit
def _poses_looking_at(positions, target, up):
  """[N, 4, 4] poses at ``positions`` looking at ``target`` (+x where the two coincide)."""
  positions = positions.astype(jnp.float32)
  target = jnp.broadcast_to(target.astype(jnp.float32), positions.shape)
  coincident = jnp.all(positions == target, axis=-1, keepdims=True)
  target = jnp.where(coincident, positions + jnp.array([1.0, 0.0, 0.0]), target)
  return look_at_unchecked(*jnp.broadcast_arrays(positions, target, up))


def valid_positions(positions: ArrayLike, points: ArrayLike, occupied: ArrayLike, *,
                    token_size: ArrayLike, min_distance: ArrayLike) -> jax.Array:
  """Which positions keep clear of every occupied token cube.

  Each occupied point ``p`` stands for the closed axis-aligned cube of edge
  ``token_size`` centred at ``p``. A position is valid when its exact
  Euclidean distance to every such cube is at least ``min_distance`` and it
  is not inside (or on) any cube. Unoccupied points are ignored; with no
  occupied point every position is valid. The work is one broadcast over
  [N, P], about 2 ms for N = 512, P = 4096 on a 2-core CPU (unbatched
  kernel; vmap over scenes).

  Args:
    positions: [N, 3] candidate camera centres.
    points: [P, 3] token centres (world coordinates).
    occupied: [P] bool, which tokens are occupied.
    token_size: scalar or [P] edge length of each token cube (>= 0).
    min_distance: scalar clearance (>= 0).

  Returns:
    [N] bool, True where the position is valid.
  """
  positions = jnp.asarray(positions)
  points = jnp.asarray(points)
  occupied = jnp.asarray(occupied)
  token_size = jnp.asarray(token_size)
  min_distance = jnp.asarray(min_distance)
  _checks.check_floating("positions", positions)
  _checks.check_shape("positions", positions, (None, 3))
  _checks.check_floating("points", points)
  _checks.check_shape("points", points, (None, 3))
  num_points = points.shape[0]
  _checks.check_bool("occupied", occupied)
  _checks.check_shape("occupied", occupied, (num_points,))
  if jnp.shape(token_size) not in ((), (num_points,)):
    raise ValueError(f"token_size must be a scalar or have shape ({num_points},), "
                     f"got {jnp.shape(token_size)}")
  if jnp.ndim(min_distance) != 0:
    raise ValueError(f"min_distance must be a scalar, got shape {jnp.shape(min_distance)}")
  for name, value in (("token_size", token_size), ("min_distance", min_distance)):
    if value.dtype == jnp.bool_ or not (jnp.issubdtype(value.dtype, jnp.floating)
                                        or jnp.issubdtype(value.dtype, jnp.integer)):
      raise ValueError(f"{name} must be a real number, got dtype {value.dtype}")
  for name, value in (("positions", positions), ("points", points),
                      ("token_size", token_size), ("min_distance", min_distance)):
    _checks.check_finite(name, value)
  _checks.check_nonnegative("token_size", token_size)
  _checks.check_nonnegative("min_distance", min_distance)
  return _valid_positions(positions, points, occupied, token_size, min_distance)


@jax.jit
def _valid_positions(positions, points, occupied, token_size, min_distance):
  num_points = points.shape[0]
  dtype = jnp.promote_types(positions.dtype, points.dtype)
  half = 0.5 * jnp.broadcast_to(token_size.astype(dtype), (num_points,))
  positions = positions.astype(dtype)
  points = points.astype(dtype)
  # Exact point-to-box distance: the per-axis excess over the half-extent.
  # One [N, P] plane per axis (not an [N, P, 3] tensor) keeps XLA's fused
  # loop vectorized: about 10x faster on CPU at N = 512, P = 4096.
  squared = jnp.zeros((positions.shape[0], num_points), dtype)
  for k in range(3):
    excess = jnp.maximum(jnp.abs(positions[:, k, None] - points[None, :, k]) - half[None, :],
                         0.0)
    squared = squared + excess * excess
  squared = jnp.where(occupied[None, :], squared, jnp.inf)
  nearest = jnp.min(squared, axis=-1, initial=jnp.inf)  # [N]
  clearance = min_distance.astype(dtype)
  return (nearest > 0) & (nearest >= clearance * clearance)
