"""Depth observations of a scene by exact ray casting (host side, Embree).

One ray per pixel centre (pixel ``(u, v)`` has its centre at ``(u + 0.5,
v + 0.5)``, OpenCV axes as in :class:`matisse_jax.Camera`) is cast against
every triangle of the scene (the objects and the static geometry) with Intel
Embree through the ``embreex`` package, which trimesh uses for its fast ray
queries. The first hit of each ray gives the pixel's depth, its back-projected
world point, which geometry it hit and the incidence angle.

Geometry ids: the objects are ``0 .. O - 1`` in scene order, static geometry
(table, walls, furniture) ``O .. O + K - 1``; :data:`NO_HIT` marks a ray that
hits nothing and :data:`NOT_CAST` a pixel outside the cast window.

Nothing here runs under ``jit``: the renderer is the ground truth, and the
per-candidate observations are reduced to arrays once per scene
(:func:`matisse_jax.sim.precompute`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import trimesh

from matisse_jax.camera import Camera

NO_HIT = -1
NOT_CAST = -2


@dataclasses.dataclass(frozen=True, eq=False)
class Observation:
  """What one camera sees of the true geometry (NumPy arrays).

  Attributes:
    depth: [H, W] float32 z-depth (along the camera's viewing axis) of the
      first hit; ``inf`` where the ray hits nothing, ``nan`` where not cast.
    object_id: [H, W] int32 geometry hit (see the module docstring).
    points: [H, W, 3] float32 world coordinates of the hits (``nan`` where
      there is no hit).
    cos_incidence: [H, W] float32 ``|cos|`` of the angle between the ray and
      the hit face's normal (0 where there is no hit).
  """

  depth: np.ndarray  # [H, W]
  object_id: np.ndarray  # [H, W]
  points: np.ndarray  # [H, W, 3]
  cos_incidence: np.ndarray  # [H, W]

  @property
  def hit(self) -> np.ndarray:
    """[H, W] bool, pixels whose ray hit some geometry."""
    return self.object_id >= 0


class Raycaster:
  """First-hit ray casting against a fixed list of meshes (Embree).

  Geometry ``k`` of the Embree scene is ``meshes[k]``, so the hit's geometry
  id is the mesh index.

  Args:
    meshes: the meshes, in world coordinates (metres).
  """

  def __init__(self, meshes: Sequence[trimesh.Trimesh]):
    try:
      from embreex import rtcore_scene  # pylint: disable=import-outside-toplevel
      from embreex.mesh_construction import TriangleMesh  # pylint: disable=import-outside-toplevel
    except ImportError as error:  # pragma: no cover - depends on the install
      raise ImportError("matisse_jax.sim renders with Embree: pip install embreex") from error
    if not meshes:
      raise ValueError("meshes must hold at least one mesh")
    self._scene = rtcore_scene.EmbreeScene()
    self._normals = []
    for mesh in meshes:
      TriangleMesh(scene=self._scene, vertices=np.asarray(mesh.vertices, np.float32),
                   indices=np.asarray(mesh.faces, np.int32))
      self._normals.append(np.asarray(mesh.face_normals, np.float32))
    self._offsets = np.cumsum([0] + [len(n) for n in self._normals])
    self._all_normals = np.concatenate(self._normals)

  def cast(self, origins: np.ndarray, directions: np.ndarray):
    """Casts rays and returns their first hits.

    Args:
      origins: [P, 3] ray origins.
      directions: [P, 3] unit ray directions.

    Returns:
      ``(distance, geometry, normal)``: [P] float32 distance along the ray
      (``inf`` for no hit), [P] int32 geometry id (:data:`NO_HIT` for no hit)
      and [P, 3] float32 unit face normal of the hit (0 for no hit).
    """
    origins = np.ascontiguousarray(origins, np.float32)
    directions = np.ascontiguousarray(directions, np.float32)
    if len(origins) == 0:
      return (np.zeros(0, np.float32), np.zeros(0, np.int32), np.zeros((0, 3), np.float32))
    result = self._scene.run(origins, directions, output=1)
    geometry = np.asarray(result["geomID"], np.int32)
    primitive = np.asarray(result["primID"], np.int64)
    hit = geometry >= 0
    distance = np.where(hit, np.asarray(result["tfar"], np.float32), np.float32(np.inf))
    normal = np.zeros_like(origins)
    normal[hit] = self._all_normals[self._offsets[geometry[hit]] + primitive[hit]]
    return distance, np.where(hit, geometry, NO_HIT).astype(np.int32), normal


def pixel_rays(camera: Camera):
  """Camera-frame ray directions through the pixel centres.

  Args:
    camera: an unbatched :class:`~matisse_jax.Camera`.

  Returns:
    [H, W, 3] float64 directions ``((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1)``
    (z component 1, so a hit at ray parameter ``t`` has z-depth ``t``).
  """
  k = np.asarray(camera.intrinsics, np.float64)
  u = (np.arange(camera.width) + 0.5 - k[0, 2]) / k[0, 0]
  v = (np.arange(camera.height) + 0.5 - k[1, 2]) / k[1, 1]
  x, y = np.meshgrid(u, v)
  return np.stack([x, y, np.ones_like(x)], axis=-1)


def render_camera(raycaster: Raycaster, camera: Camera, *, window=None) -> Observation:
  """Renders one camera against a :class:`Raycaster`.

  Args:
    raycaster: the scene's geometry.
    camera: an unbatched :class:`~matisse_jax.Camera`.
    window: optional ``(row_begin, row_end, col_begin, col_end)``: cast only
      the pixels of this rectangle (the rest is :data:`NOT_CAST`).

  Returns:
    An :class:`Observation`.
  """
  if not isinstance(camera, Camera) or camera.batch_shape != ():
    raise ValueError("camera must be an unbatched Camera")
  height, width = camera.height, camera.width
  if window is None:
    window = (0, height, 0, width)
  r0, r1, c0, c1 = (int(w) for w in window)
  if not (0 <= r0 <= r1 <= height and 0 <= c0 <= c1 <= width):
    raise ValueError(f"window must lie in the image (0..{height}, 0..{width}), got {window}")
  pose = np.asarray(camera.world_from_camera, np.float64)
  local = pixel_rays(camera)[r0:r1, c0:c1].reshape(-1, 3)
  norm = np.sqrt(local[:, 0] ** 2 + local[:, 1] ** 2 + 1.0)
  unit = local / norm[:, None]
  # Column by column: a [P, 3] x [3, 3] matmul goes through a slow BLAS path.
  rotation = pose[:3, :3]
  directions = (unit[:, 0:1] * rotation[:, 0] + unit[:, 1:2] * rotation[:, 1]
                + unit[:, 2:3] * rotation[:, 2]).astype(np.float32)
  origin = pose[:3, 3].astype(np.float32)
  distance, geometry, normal = raycaster.cast(np.broadcast_to(origin, directions.shape),
                                              directions)
  hit = geometry >= 0
  # z-depth = distance * cos(off-axis angle) = distance / |local| (z = 1); inf on a miss.
  window_depth = distance / norm.astype(np.float32)
  window_points = origin + distance[:, None] * directions
  window_points[~hit] = np.nan
  window_cos = np.abs(np.einsum("pi,pi->p", normal, directions))

  depth = np.full((height, width), np.nan, np.float32)
  object_id = np.full((height, width), NOT_CAST, np.int32)
  points = np.full((height, width, 3), np.nan, np.float32)
  cos_incidence = np.zeros((height, width), np.float32)
  shape = (r1 - r0, c1 - c0)
  depth[r0:r1, c0:c1] = window_depth.reshape(shape)
  object_id[r0:r1, c0:c1] = geometry.reshape(shape)
  points[r0:r1, c0:c1] = window_points.reshape(shape + (3,))
  cos_incidence[r0:r1, c0:c1] = window_cos.reshape(shape)
  return Observation(depth=depth, object_id=object_id, points=points,
                     cos_incidence=cos_incidence)


def cube_window(camera: Camera, corners: np.ndarray, *, pad: int = 2):
  """The pixel rectangle covering the projection of some points, padded.

  Args:
    camera: an unbatched :class:`~matisse_jax.Camera`.
    corners: [M, 3] world points (e.g. the corners of the objects' cubes).
    pad: pixels added on every side.

  Returns:
    ``(row_begin, row_end, col_begin, col_end)`` clipped to the image, the
    whole image when a point is not in front of the camera, or an empty
    window when the points project outside the image.
  """
  pose = np.asarray(camera.world_from_camera, np.float64)
  k = np.asarray(camera.intrinsics, np.float64)
  local = (np.asarray(corners, np.float64) - pose[:3, 3]) @ pose[:3, :3]
  if np.any(local[:, 2] <= 1e-6):
    return (0, camera.height, 0, camera.width)
  u = k[0, 0] * local[:, 0] / local[:, 2] + k[0, 2]
  v = k[1, 1] * local[:, 1] / local[:, 2] + k[1, 2]
  c0 = int(np.clip(np.floor(u.min()) - pad, 0, camera.width))
  c1 = int(np.clip(np.floor(u.max()) + pad + 1, 0, camera.width))
  r0 = int(np.clip(np.floor(v.min()) - pad, 0, camera.height))
  r1 = int(np.clip(np.floor(v.max()) + pad + 1, 0, camera.height))
  return (r0, max(r0, r1), c0, max(c0, c1))
