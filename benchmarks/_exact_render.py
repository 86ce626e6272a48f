"""Exact token visibility by Embree ray casting (the fast ground truth of the benchmarks).

The same definition as ``tests.reference.visibility.exact_visible_tokens``
(one ray per pixel centre, a token is visible when its cube is the first
thing the ray hits; static boxes occlude and are never reported), cast with
Intel Embree through ``embreex``, the ray caster trimesh uses for its fast
queries (``trimesh.ray.ray_pyembree``) and :mod:`matisse_jax.sim.render`
uses for the observations:

* the occupied cubes become a triangle mesh of their faces; a face shared by
  two occupied cubes of one lattice is left out (no ray from outside reaches
  it before the neighbour's face), the static boxes add their 12 triangles;
* one ray per pixel centre ``(u + 0.5, v + 0.5)``, direction
  ``R @ K^-1 [u + 0.5, v + 0.5, 1]`` (``R`` the rotation of
  ``world_from_camera``, OpenCV axes), cast only over the pixel rectangle of
  the occupied cubes (a ray outside it can hit no token);
* the first-hit triangle maps to its token (or to a static box: nothing).

It differs from the NumPy slab test only on ties: a ray through a shared edge
or corner of two cubes at the same depth hits one of them here (either), both
there count for the one with the smaller index.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# The 6 faces of a unit cube: (axis, side), each as 2 triangles of corner indices
# (corner c has coordinates ((c >> 2) & 1, (c >> 1) & 1, c & 1)).
_CORNERS = np.array([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], np.float64) - 0.5


def _face_triangles():
  faces = {}
  for axis in range(3):
    for side in (0, 1):
      corners = [c for c in range(8) if _CORNERS[c, axis] == side - 0.5]
      others = [a for a in range(3) if a != axis]
      # Order the 4 corners around the face.
      key = lambda c: (_CORNERS[c, others[0]], _CORNERS[c, others[1]])  # pylint: disable=cell-var-from-loop
      a, b, d, c = sorted(corners, key=key)  # (0,0) (0,1) (1,0) (1,1)
      faces[(axis, side)] = np.array([[a, b, c], [a, c, d]])
  return faces


_FACES = _face_triangles()


class TokenGroup:
  """One lattice of tokens (one object's grid): centres, occupancy and one edge length."""

  def __init__(self, points, occupied, token_size: float):
    self.points = np.asarray(points, np.float64)
    self.occupied = np.asarray(occupied, bool)
    self.token_size = float(token_size)


class ExactRenderer:
  """Embree scene of the occupied token cubes of some lattices and of static boxes.

  Args:
    groups: lattices of tokens (:class:`TokenGroup`); their points are
      numbered in order (the token index of the result is the position in
      the concatenation of the groups' points).
    static_boxes: optional [K, 2, 3] (min, max) boxes that occlude.
    cull_shared_faces: leave out the faces between two occupied cubes.
  """

  def __init__(self, groups: Sequence[TokenGroup], static_boxes=None, *,
               cull_shared_faces: bool = True):
    from embreex import rtcore_scene  # pylint: disable=import-outside-toplevel
    from embreex.mesh_construction import TriangleMesh  # pylint: disable=import-outside-toplevel

    vertices, triangles, owners, lows, highs = [], [], [], [], []
    num_vertices = 0
    base = 0
    for group in groups:
      index = np.flatnonzero(group.occupied)
      size = group.token_size
      centres = group.points[index]
      lows.append(centres - size / 2)
      highs.append(centres + size / 2)
      # Integer lattice coordinates of the group's points (one shared edge length).
      cell = np.round((centres - group.points.min(axis=0)) / size).astype(np.int64) + 1
      span = cell.max(axis=0) + 2 if len(cell) else np.ones(3, np.int64)
      encode = lambda c: (c[:, 0] * span[1] + c[:, 1]) * span[2] + c[:, 2]  # pylint: disable=cell-var-from-loop
      keys = np.sort(encode(cell)) if len(cell) else np.zeros(0, np.int64)
      cube_vertices = centres[:, None] + size * _CORNERS[None]  # [n, 8, 3]
      for (axis, side), tris in _FACES.items():
        keep = np.ones(len(index), bool)
        if cull_shared_faces and len(index):
          neighbour = cell.copy()
          neighbour[:, axis] += 1 if side else -1
          keep = ~np.isin(encode(neighbour), keys)
        for tri in tris:
          chosen = np.flatnonzero(keep)
          triangles.append(num_vertices + chosen[:, None] * 8 + tri[None])
          owners.append(base + index[chosen])
      vertices.append(cube_vertices.reshape(-1, 3))
      num_vertices += 8 * len(index)
      base += group.points.shape[0]
    self.num_points = base
    boxes = np.zeros((0, 2, 3)) if static_boxes is None else np.asarray(static_boxes, np.float64)
    for lo, hi in boxes:
      box_vertices = (lo + hi) / 2 + (hi - lo) * _CORNERS
      vertices.append(box_vertices)
      for tris in _FACES.values():
        triangles.append(num_vertices + tris)
        owners.append(np.full(len(tris), -1))
      num_vertices += 8
    self.vertices = np.concatenate(vertices) if vertices else np.zeros((0, 3))
    self.triangles = np.concatenate(triangles).astype(np.int32)
    self.owner = np.concatenate(owners).astype(np.int64)
    self.token_low = np.concatenate(lows) if lows else np.zeros((0, 3))
    self.token_high = np.concatenate(highs) if highs else np.zeros((0, 3))
    self._scene = rtcore_scene.EmbreeScene()
    if len(self.triangles):
      TriangleMesh(scene=self._scene, vertices=self.vertices.astype(np.float32),
                   indices=self.triangles)

  def _window(self, k, pose, width, height):
    """Pixel rectangle [u0, u1) x [v0, v1) that can see any token cube."""
    if len(self.token_low) == 0:
      return (0, 0), (0, 0)
    corners = np.concatenate([self.token_low, self.token_high])  # their box's corners suffice
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    box = lo + (hi - lo) * (_CORNERS + 0.5)
    local = (box - pose[:3, 3]) @ pose[:3, :3]
    if np.any(local[:, 2] <= 1e-9):
      return (0, width), (0, height)
    u = k[0, 0] * local[:, 0] / local[:, 2] + k[0, 2]
    v = k[1, 1] * local[:, 1] / local[:, 2] + k[1, 2]
    clip = lambda a, n: int(np.clip(a, 0, n))
    return ((clip(np.floor(u.min()) - 1, width), clip(np.ceil(u.max()) + 1, width)),
            (clip(np.floor(v.min()) - 1, height), clip(np.ceil(v.max()) + 1, height)))

  def first_hits(self, intrinsics, world_from_camera, width: int, height: int):
    """[H, W] int64 token index of each pixel's first hit (-1: none or a static box)."""
    k = np.asarray(intrinsics, np.float64)
    pose = np.asarray(world_from_camera, np.float64)
    image = np.full((height, width), -1, np.int64)
    (u0, u1), (v0, v1) = self._window(k, pose, width, height)
    if u1 <= u0 or v1 <= v0 or len(self.triangles) == 0:
      return image
    uu, vv = np.meshgrid(np.arange(u0, u1) + 0.5, np.arange(v0, v1) + 0.5)
    local = np.stack([(uu.ravel() - k[0, 2]) / k[0, 0], (vv.ravel() - k[1, 2]) / k[1, 1],
                      np.ones(uu.size)], axis=-1)
    directions = local @ pose[:3, :3].T
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    origins = np.broadcast_to(pose[:3, 3].astype(np.float32), directions.shape)
    result = self._scene.run(np.ascontiguousarray(origins),
                             np.ascontiguousarray(directions, np.float32), output=1)
    primitive = np.asarray(result["primID"], np.int64)
    hit = np.asarray(result["geomID"]) >= 0
    owner = np.where(hit, self.owner[np.where(hit, primitive, 0)], -1)
    image[v0:v1, u0:u1] = owner.reshape(v1 - v0, u1 - u0)
    return image

  def visible(self, intrinsics, world_from_camera, width: int, height: int) -> np.ndarray:
    """[P] bool: the tokens that are the first hit of some pixel ray."""
    owner = self.first_hits(intrinsics, world_from_camera, width, height)
    visible = np.zeros(self.num_points, bool)
    visible[owner[owner >= 0]] = True
    return visible
