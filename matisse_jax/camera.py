"""Pinhole cameras with OpenCV axes (x right, y down, z forward)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
import numpy as np

from matisse_jax import _checks


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class Camera:
  """A pinhole camera; batch it by giving the array fields leading axes.

  Attributes:
    intrinsics: [..., 3, 3] float32, ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
      in pixels; pixel ``(u, v)`` has its centre at ``(u + 0.5, v + 0.5)``.
    world_from_camera: [..., 4, 4] float32 rigid transform; its columns are
      the camera's x (right), y (down), z (forward) axes and its centre.
    width: static image width in pixels.
    height: static image height in pixels.
  """

  intrinsics: jax.Array  # [..., 3, 3]
  world_from_camera: jax.Array  # [..., 4, 4]
  width: int = dataclasses.field(metadata=dict(static=True))
  height: int = dataclasses.field(metadata=dict(static=True))

  @property
  def batch_shape(self) -> tuple[int, ...]:
    """The leading (batch) axes, ``()`` for one camera, ``(N,)`` for a candidate set."""
    return self.world_from_camera.shape[:-2]

  def __len__(self) -> int:
    if not self.batch_shape:
      raise TypeError("len() of an unbatched Camera")
    return self.batch_shape[0]

  def __getitem__(self, index) -> "Camera":
    """Indexes the batch axes like an array: ``cameras[3]``, ``cameras[mask]``, ``cameras[:8]``.

    ``index`` may be traced (an int array), so ``cameras[view]`` works under ``jit``.
    """
    if not self.batch_shape:
      raise TypeError("an unbatched Camera cannot be indexed; batch it first")
    return Camera(intrinsics=self.intrinsics[index],
                  world_from_camera=self.world_from_camera[index], width=self.width,
                  height=self.height)

  @property
  def center(self) -> jax.Array:
    """[..., 3] the camera centre in world coordinates."""
    return self.world_from_camera[..., :3, 3]

  @property
  def forward(self) -> jax.Array:
    """[..., 3] the unit viewing direction (camera z axis) in world coordinates."""
    return self.world_from_camera[..., :3, 2]

  @property
  def camera_from_world(self) -> jax.Array:
    """[..., 4, 4] the inverse rigid transform."""
    rotation = self.world_from_camera[..., :3, :3]
    rotation_t = jnp.swapaxes(rotation, -1, -2)
    translation = -jnp.einsum("...ij,...j->...i", rotation_t, self.center)
    top = jnp.concatenate([rotation_t, translation[..., None]], axis=-1)
    bottom = jnp.broadcast_to(
        jnp.array([0.0, 0.0, 0.0, 1.0], top.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def pinhole_intrinsics(width: int, height: int, *, fov_x_deg: float) -> jax.Array:
  """Intrinsics [3, 3] with square pixels and the principal point at the centre.

  Args:
    width: image width in pixels.
    height: image height in pixels.
    fov_x_deg: horizontal field of view in degrees, in (0, 180).

  Returns:
    [3, 3] float32 intrinsic matrix.
  """
  _checks.check_static_int("width", width, minimum=1)
  _checks.check_static_int("height", height, minimum=1)
  if not 0.0 < float(fov_x_deg) < 180.0:
    raise ValueError(f"fov_x_deg must lie in (0, 180), got {fov_x_deg}")
  focal = 0.5 * width / jnp.tan(jnp.deg2rad(fov_x_deg) / 2.0)
  return jnp.array(
      [[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]],
      dtype=jnp.float32)


def make_camera(intrinsics: ArrayLike, world_from_camera: ArrayLike, *, width: int,
                height: int) -> Camera:
  """Builds a (possibly batched) :class:`Camera`, checking its inputs.

  Args:
    intrinsics: [..., 3, 3] intrinsic matrices (broadcast to the pose batch).
    world_from_camera: [..., 4, 4] rigid camera-to-world transforms.
    width: image width in pixels.
    height: image height in pixels.

  Returns:
    A :class:`Camera` with float32 fields of batch shape ``world_from_camera.shape[:-2]``.
  """
  _checks.check_static_int("width", width, minimum=1)
  _checks.check_static_int("height", height, minimum=1)
  intrinsics = jnp.asarray(intrinsics, jnp.float32)
  world_from_camera = jnp.asarray(world_from_camera, jnp.float32)
  if jnp.ndim(intrinsics) < 2 or jnp.shape(intrinsics)[-2:] != (3, 3):
    raise ValueError(f"intrinsics must have shape [..., 3, 3], got {jnp.shape(intrinsics)}")
  if jnp.ndim(world_from_camera) < 2 or jnp.shape(world_from_camera)[-2:] != (4, 4):
    raise ValueError(
        f"world_from_camera must have shape [..., 4, 4], got {jnp.shape(world_from_camera)}")
  _checks.check_finite("intrinsics", intrinsics)
  _checks.check_finite("world_from_camera", world_from_camera)
  if _checks.is_concrete(intrinsics):
    values = np.asarray(intrinsics)
    _checks.check_positive("intrinsics focal lengths",
                           np.stack([values[..., 0, 0], values[..., 1, 1]]))
  batch = world_from_camera.shape[:-2]
  intrinsics = jnp.broadcast_to(intrinsics, batch + (3, 3))
  return Camera(intrinsics=intrinsics, world_from_camera=world_from_camera,
                width=width, height=height)


def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> jax.Array:
  """Camera-to-world pose [..., 4, 4] at ``eye`` looking at ``target``.

  OpenCV axes: z points from ``eye`` to ``target``, x to the right, y down
  (so ``up`` maps to -y on screen). When ``up`` is parallel to the viewing
  direction, a fallback up vector is used so that the result stays a rotation.

  Args:
    eye: [..., 3] camera centres.
    target: [..., 3] points to look at (broadcast against ``eye``).
    up: [..., 3] world up direction.

  Returns:
    [..., 4, 4] rigid transforms, float32 (or the dtype of a float64 ``eye``
    when x64 is enabled). Differentiable in ``eye`` and ``target`` (also at
    the up-vector fallback) wherever they differ.
  """
  dtype = jnp.float64 if jnp.result_type(eye) == jnp.float64 else jnp.float32
  eye = jnp.asarray(eye, dtype)
  target = jnp.asarray(target, dtype)
  up = jnp.asarray(up, dtype)
  for name, value in (("eye", eye), ("target", target), ("up", up)):
    if jnp.ndim(value) < 1 or jnp.shape(value)[-1] != 3:
      raise ValueError(f"{name} must have shape [..., 3], got {jnp.shape(value)}")
    _checks.check_finite(name, value)
  if _checks.is_concrete(eye, target):
    if np.any(np.all(np.asarray(target) == np.asarray(eye), axis=-1)):
      raise ValueError("eye and target must differ")
  return _look_at(eye, target, up)


@jax.jit
def _look_at(eye, target, up):
  return look_at_unchecked(*jnp.broadcast_arrays(eye, target, up))


def look_at_unchecked(eye, target, up, normalize=None) -> jax.Array:
  """:func:`look_at` without checks, on broadcast [..., 3] arrays of one dtype.

  ``normalize`` replaces the unit-vector map (refinement passes one whose
  gradient is finite at 0).
  """
  _normalize_ = _normalize if normalize is None else normalize
  dtype = eye.dtype
  forward = _normalize_(target - eye)
  right = jnp.cross(forward, up)
  # Fall back to another up axis where `up` is (anti)parallel to `forward`.
  fallback = jnp.cross(forward, jnp.broadcast_to(jnp.array([0.0, 1.0, 0.0], dtype),
                                                 forward.shape))
  fallback = jnp.where(jnp.linalg.norm(fallback, axis=-1, keepdims=True) < 1e-6,
                       jnp.cross(forward, jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0], dtype),
                                                           forward.shape)),
                       fallback)
  degenerate = jnp.linalg.norm(right, axis=-1, keepdims=True) < 1e-6
  right = _normalize_(jnp.where(degenerate, fallback, right))
  down = jnp.cross(forward, right)
  rotation = jnp.stack([right, down, forward], axis=-1)
  top = jnp.concatenate([rotation, eye[..., None]], axis=-1)
  bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype), top.shape[:-2] + (1, 4))
  return jnp.concatenate([top, bottom], axis=-2)


def project(camera: Camera, points: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Projects world points into one camera (vmap over a batched camera).

  Args:
    camera: an unbatched :class:`Camera`.
    points: [P, 3] world points.

  Returns:
    ``(pixels, depth)``: [P, 2] continuous pixel coordinates (u right, v down;
    pixel ``i`` spans ``[i, i + 1)``) and [P] depth along the camera z axis.
    Points with depth <= 0 get undefined pixels; mask them with ``depth``.
  """
  cam_from_world = camera.camera_from_world
  local = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
  depth = local[:, 2]
  safe_depth = jnp.where(depth > 0, depth, 1.0)
  k = camera.intrinsics
  u = k[0, 0] * local[:, 0] / safe_depth + k[0, 2]
  v = k[1, 1] * local[:, 1] / safe_depth + k[1, 2]
  return jnp.stack([u, v], axis=-1), depth


def _normalize(v: jax.Array) -> jax.Array:
  norm = jnp.linalg.norm(v, axis=-1, keepdims=True)
  return v / jnp.where(norm > 0, norm, 1.0)
