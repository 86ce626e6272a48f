"""What a learned generator sees of one object in one view (host side, NumPy).

A generator reads each view as a square crop around the object's canonical
cube, rendered at a fixed size (64 x 64 by default) by the simulator's Embree
renderer, in the object's canonical frame (the cube is ``[-0.5, 0.5]^3``):

* ``depth`` [S, S]: z-depth of the object's surface in cube edges (0 where
  the pixel does not see the object);
* ``mask`` [S, S]: the pixel sees the object;
* ``known`` [S, S]: the pixel's ray content is known: it sees the object, or
  it passes the whole cube without meeting anything (empty space). Pixels
  outside the camera's real image and pixels where other geometry (another
  object, the table, a wall) is in front of the cube's far side are unknown;
* the crop camera: ``world_from_camera`` [4, 4] (canonical frame) and
  ``intrinsics`` [3, 3] of the S x S crop.

The crop covers the projection of the cube's corners (a square around it);
it is a virtual camera with the real camera's pose, so nothing is seen that
the real camera would not see (pixels outside its image are unknown).

Conventions (those of :class:`matisse_jax.Camera` and the bridges' protocol):
OpenCV axes (x right, y down, z forward); pixel ``(u, v)`` (column, row) is
the unit square with its centre at ``(u + 0.5, v + 0.5)`` in the image plane
of the crop intrinsics, so a point at camera coordinates ``(x, y, z)``
falls in column ``floor(fx x / z + cx)`` and row ``floor(fy y / z + cy)``;
arrays are indexed ``[row, column]``. Depths are z-depths (along the
optical axis, not along the ray) in the canonical frame, i.e. in cube edges.

:func:`view_renderer` is the public way to render these views of a
simulated scene for a generator of one's own (``examples/own_generator.py``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from matisse_jax.camera import Camera
from matisse_jax.sim import render as render_lib

DEFAULT_CROP_SIZE = 64
_CUBE_SIGNS = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T


@dataclasses.dataclass(frozen=True)
class GeneratorView:
  """One view of one object, as a generator reads it (see the module docstring).

  Attributes:
    depth: [S, S] float32 canonical z-depth of the object (0 off the object).
    mask: [S, S] bool pixels on the object.
    known: [S, S] bool pixels whose ray is the object or provably empty.
    shading: [S, S] float32 in [0, 1], |cos| of the incidence on the object
      (0 off it): a grey image for protocols that need RGB.
    world_from_camera: [4, 4] float32 crop camera to canonical frame.
    intrinsics: [3, 3] float32 pinhole intrinsics of the crop (pixels).
  """

  depth: np.ndarray
  mask: np.ndarray
  known: np.ndarray
  shading: np.ndarray
  world_from_camera: np.ndarray
  intrinsics: np.ndarray

  @property
  def image(self) -> np.ndarray:
    """[3, S, S] float32 grey RGB of the shading."""
    return np.broadcast_to(self.shading, (3,) + self.shading.shape).astype(np.float32)


def crop_camera(camera: Camera, cube_center, cube_edge: float, *,
                size: int = DEFAULT_CROP_SIZE) -> tuple[Camera, np.ndarray]:
  """The virtual S x S camera around the cube's projection, and its pixels' real coordinates.

  Args:
    camera: an unbatched :class:`~matisse_jax.Camera` (world).
    cube_center: [3] the object's cube centre (world).
    cube_edge: the cube's edge.
    size: S, crop pixels per side.

  Returns:
    ``(crop, real_uv)``: the crop :class:`~matisse_jax.Camera` (same pose)
    and [S, S, 2] the real camera's pixel coordinates of the crop's pixel
    centres.

  When a cube corner is not in front of the camera (a camera close to a
  large object) the cube has no bounded projection; the crop is then the
  square around the whole image.
  """
  pose = np.asarray(camera.world_from_camera, np.float64)
  k = np.asarray(camera.intrinsics, np.float64)
  corners = np.asarray(cube_center, np.float64) + 0.5 * float(cube_edge) * _CUBE_SIGNS
  local = (corners - pose[:3, 3]) @ pose[:3, :3]
  if np.any(local[:, 2] <= 1e-6):
    u = np.array([0.0, camera.width])
    v = np.array([0.0, camera.height])
  else:
    u = k[0, 0] * local[:, 0] / local[:, 2] + k[0, 2]
    v = k[1, 1] * local[:, 1] / local[:, 2] + k[1, 2]
  side = max(u.max() - u.min(), v.max() - v.min()) * 1.02
  u0 = 0.5 * (u.max() + u.min()) - side / 2
  v0 = 0.5 * (v.max() + v.min()) - side / 2
  scale = size / side
  crop_k = np.array([[k[0, 0] * scale, 0.0, (k[0, 2] - u0) * scale],
                     [0.0, k[1, 1] * scale, (k[1, 2] - v0) * scale],
                     [0.0, 0.0, 1.0]])
  pixels = (np.arange(size) + 0.5) / scale
  real_uv = np.stack(np.meshgrid(u0 + pixels, v0 + pixels, indexing="xy"), axis=-1)
  crop = Camera(intrinsics=crop_k.astype(np.float32),
                world_from_camera=pose.astype(np.float32), width=size, height=size)
  return crop, real_uv


def _ray_cube_exit(origin, directions, cube_center, cube_edge) -> np.ndarray:
  """[M] ray parameter where each ray leaves the cube (-inf when it misses it)."""
  offset = np.asarray(origin, np.float64) - np.asarray(cube_center, np.float64)
  half = 0.5 * float(cube_edge)
  with np.errstate(divide="ignore", invalid="ignore"):
    t1 = (-half - offset) / directions
    t2 = (half - offset) / directions
  near = np.nanmax(np.minimum(t1, t2), axis=-1)
  far = np.nanmin(np.maximum(t1, t2), axis=-1)
  return np.where(far >= np.maximum(near, 0.0), far, -np.inf)


def generator_view(raycaster: render_lib.Raycaster, camera: Camera, *, object_id: int,
                   cube_center, cube_edge: float, size: int = DEFAULT_CROP_SIZE) -> GeneratorView:
  """Renders what a generator sees of object ``object_id`` from ``camera``.

  Each crop pixel takes the ray of the real camera's pixel that holds the
  crop pixel's centre (nearest-neighbour resampling of the real image), so
  the crop has no more detail than the camera: a small, distant object
  gives a blocky crop.

  Args:
    raycaster: the scene's :class:`~matisse_jax.sim.render.Raycaster`
      (objects first, then static geometry).
    camera: an unbatched :class:`~matisse_jax.Camera` (world; its image size
      bounds what is known).
    object_id: the object's geometry id in ``raycaster``.
    cube_center: [3] its canonical cube's centre (world).
    cube_edge: its cube's edge (> 0).
    size: S, pixels per side of the crop.

  Returns:
    A :class:`GeneratorView`.
  """
  cube_edge = float(cube_edge)
  if not cube_edge > 0:
    raise ValueError(f"cube_edge must be > 0, got {cube_edge}")
  crop, real_uv = crop_camera(camera, cube_center, cube_edge, size=size)
  inside = ((real_uv[..., 0] >= 0) & (real_uv[..., 0] < camera.width)
            & (real_uv[..., 1] >= 0) & (real_uv[..., 1] < camera.height)).reshape(-1)
  k = np.asarray(camera.intrinsics, np.float64)
  pixel = np.floor(real_uv).reshape(-1, 2) + 0.5
  local = np.stack([(pixel[:, 0] - k[0, 2]) / k[0, 0], (pixel[:, 1] - k[1, 2]) / k[1, 1],
                    np.ones(len(pixel))], axis=-1)
  pose = np.asarray(camera.world_from_camera, np.float64)
  norm = np.linalg.norm(local, axis=-1)
  directions = (local / norm[:, None]) @ pose[:3, :3].T
  origin = pose[:3, 3]
  distance, geometry, normal = raycaster.cast(
      np.broadcast_to(origin.astype(np.float32), directions.shape),
      directions.astype(np.float32))
  mask = (geometry == object_id) & inside
  exit_distance = _ray_cube_exit(origin, directions, cube_center, cube_edge)
  # Empty space: nothing is hit before the ray leaves the cube (a support plane
  # touching the cube's face counts as behind it, within a hair).
  empty = distance >= exit_distance - 1e-4 * cube_edge
  known = inside & (mask | empty)
  depth = np.where(mask, distance / norm / cube_edge, 0.0)
  shading = np.where(mask, np.abs(np.einsum("pi,pi->p", normal, directions)), 0.0)
  canonical = pose.copy()
  canonical[:3, 3] = (origin - np.asarray(cube_center, np.float64)) / cube_edge
  shape = (size, size)
  return GeneratorView(
      depth=depth.reshape(shape).astype(np.float32), mask=mask.reshape(shape),
      known=known.reshape(shape), shading=shading.reshape(shape).astype(np.float32),
      world_from_camera=canonical.astype(np.float32),
      intrinsics=np.asarray(crop.intrinsics, np.float32))


def view_renderer(scene, *, object_index: int = 0, crop_size: int = DEFAULT_CROP_SIZE):
  """``render(view) -> GeneratorView``: object ``object_index``'s crop in candidate ``view``.

  The views a generator reads of a simulated :class:`~matisse_jax.sim.Scene`
  (the module docstring gives the conventions). A :class:`GeneratorView` has
  the fields of ``bridges.RenderedView`` (``image``, ``mask``, ``depth``,
  ``known``, ``intrinsics``), so it can be given to
  ``bridges.plan_with_generator`` and ``bridges.play_episodes`` as it is.

  Args:
    scene: a :class:`~matisse_jax.sim.Scene`.
    object_index: the object (its index in ``scene.objects``).
    crop_size: S, pixels per side of the crop.
  """
  if not 0 <= int(object_index) < scene.num_objects:
    raise ValueError(f"object_index must lie in [0, {scene.num_objects}), got {object_index}")
  obj = scene.objects[int(object_index)]

  def render(view: int) -> GeneratorView:
    return generator_view(scene.raycaster, scene.camera(int(view)), object_id=int(object_index),
                          cube_center=obj.center, cube_edge=obj.edge, size=crop_size)

  return render
