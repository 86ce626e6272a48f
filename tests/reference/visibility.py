"""Exact token visibility by ray casting the occupied cubes (NumPy, float64).

The ground truth that :mod:`matisse_jax.visibility` approximates: one ray per
pixel centre, slab-tested against every occupied axis-aligned cube; a token is
visible when its cube is the first one hit by at least one ray. Slow and plain
on purpose; used by the tests and the benchmarks.
"""

from __future__ import annotations

import numpy as np


def exact_visible_tokens(intrinsics, world_from_camera, width: int, height: int, points,
                         occupied, token_size, *, chunk: int = 2048) -> np.ndarray:
  """Exact visibility of axis-aligned token cubes from one camera.

  Args:
    intrinsics: [3, 3] pinhole intrinsics (pixel ``(u, v)`` centred at ``+0.5``).
    world_from_camera: [4, 4] camera-to-world transform (OpenCV axes).
    width: image width in pixels.
    height: image height in pixels.
    points: [P, 3] cube centres.
    occupied: [P] bool, which cubes exist.
    token_size: cube edge, a scalar or [P].
    chunk: rays per vectorized block.

  Returns:
    [P] bool, True for every cube that is the first hit of some pixel ray.
  """
  k = np.asarray(intrinsics, np.float64)
  pose = np.asarray(world_from_camera, np.float64)
  points = np.asarray(points, np.float64)
  occupied = np.asarray(occupied, bool)
  half = 0.5 * np.broadcast_to(np.asarray(token_size, np.float64), (points.shape[0],))
  index = np.flatnonzero(occupied)
  visible = np.zeros(points.shape[0], bool)
  if index.size == 0:
    return visible
  lo = points[index] - half[index, None]
  hi = points[index] + half[index, None]
  origin = pose[:3, 3]

  u, v = _pixel_box(k, pose, width, height, lo, hi)
  uu, vv = np.meshgrid(np.arange(u[0], u[1]) + 0.5, np.arange(v[0], v[1]) + 0.5)
  pixels = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=-1)
  directions = (np.linalg.inv(k) @ pixels.T).T @ pose[:3, :3].T
  with np.errstate(divide="ignore", invalid="ignore"):
    for start in range(0, directions.shape[0], chunk):
      d = directions[start:start + chunk]
      inverse = 1.0 / d  # inf where a component is 0: the slab test handles it
      t0 = (lo[None] - origin) * inverse[:, None]
      t1 = (hi[None] - origin) * inverse[:, None]
      # 0 * inf = nan when the ray lies exactly on a slab plane; count it as inside.
      t0 = np.where(np.isnan(t0), -np.inf, t0)
      t1 = np.where(np.isnan(t1), np.inf, t1)
      enter = np.max(np.minimum(t0, t1), axis=-1)
      leave = np.min(np.maximum(t0, t1), axis=-1)
      hit = (leave >= np.maximum(enter, 0.0)) & (leave > 0)
      distance = np.where(hit, np.maximum(enter, 0.0), np.inf)
      first = np.argmin(distance, axis=1)
      any_hit = np.isfinite(distance[np.arange(d.shape[0]), first])
      visible[index[first[any_hit]]] = True
  return visible


def _pixel_box(k, pose, width, height, lo, hi):
  """Pixel range [u0, u1) x [v0, v1) that can see any of the cubes."""
  corners = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3)
  world = lo[:, None] + corners[None] * (hi - lo)[:, None]
  rotation_t = pose[:3, :3].T
  local = (world.reshape(-1, 3) - pose[:3, 3]) @ rotation_t.T
  if np.any(local[:, 2] <= 1e-9):
    return (0, width), (0, height)
  u = k[0, 0] * local[:, 0] / local[:, 2] + k[0, 2]
  v = k[1, 1] * local[:, 1] / local[:, 2] + k[1, 2]
  u0, u1 = int(np.clip(np.floor(u.min()) - 1, 0, width)), int(np.clip(np.ceil(u.max()) + 1, 0, width))
  v0, v1 = int(np.clip(np.floor(v.min()) - 1, 0, height)), int(np.clip(np.ceil(v.max()) + 1, 0, height))
  return (u0, u1), (v0, v1)


def f1_score(predicted, truth) -> float:
  """F1 of boolean predictions against the truth (1.0 when both are empty)."""
  predicted = np.asarray(predicted, bool)
  truth = np.asarray(truth, bool)
  tp = np.count_nonzero(predicted & truth)
  fp = np.count_nonzero(predicted & ~truth)
  fn = np.count_nonzero(~predicted & truth)
  if tp + fp + fn == 0:
    return 1.0
  return 2.0 * tp / (2.0 * tp + fp + fn)


def footprint_visible_numpy(intrinsics, world_from_camera, width: int, height: int, points,
                            occupied, token_size, *, buffer_size: int = 64, splats: int = 3,
                            footprint_scale: float = 1.0) -> np.ndarray:
  """The footprint z-buffer of :mod:`matisse_jax.visibility`, written plainly in NumPy.

  Same algorithm, one camera, float32 like the JAX path: a reference for the
  JAX implementation and the NumPy baseline of the scoring benchmark.
  """
  k = np.asarray(intrinsics, np.float32)
  pose = np.asarray(world_from_camera, np.float32)
  points = np.asarray(points, np.float32)
  occupied = np.asarray(occupied, bool)
  half = np.float32(0.5) * np.broadcast_to(np.asarray(token_size, np.float32), (points.shape[0],))
  rotation = pose[:3, :3].T
  local = (points - pose[:3, 3]) @ rotation.T
  depth = local[:, 2]
  in_front = occupied & (depth > half * np.float32(np.sqrt(3.0)))
  visible = np.zeros(points.shape[0], bool)
  index = np.flatnonzero(in_front)
  if index.size == 0:
    return visible
  local, half = local[index], half[index]
  z = local[:, 2]
  u = k[0, 0] * local[:, 0] / z + k[0, 2]
  v = k[1, 1] * local[:, 1] / z + k[1, 2]
  half_u = footprint_scale * half * np.abs(rotation[0]).sum() * k[0, 0] / z
  half_v = footprint_scale * half * np.abs(rotation[1]).sum() * k[1, 1] / z
  u_lo, u_hi = np.clip([(u - half_u).min(), (u + half_u).max()], 0, width)
  v_lo, v_hi = np.clip([(v - half_v).min(), (v + half_v).max()], 0, height)
  u_lo, v_lo = np.floor(u_lo), np.floor(v_lo)
  widest = (2 * np.maximum(half_u, half_v)).max()
  cell = max(widest / splats, max(u_hi - u_lo, v_hi - v_lo) / buffer_size, 1.0)

  zbuffer = np.full(buffer_size * buffer_size, np.inf, np.float32)
  distance = np.linalg.norm(local, axis=1)
  footprints = []
  for i in range(index.size):
    cols = _cells_on_axis(u[i], half_u[i], u_lo, cell, splats, buffer_size, width)
    rows = _cells_on_axis(v[i], half_v[i], v_lo, cell, splats, buffer_size, height)
    flat = np.array([r * buffer_size + c for r in rows for c in cols], np.int64)
    footprints.append(flat)
    if flat.size:
      zbuffer[flat] = np.minimum(zbuffer[flat], distance[i])
  for i, flat in enumerate(footprints):
    visible[index[i]] = bool(flat.size) and bool(np.any(zbuffer[flat] >= distance[i]))
  return visible


def _cells_on_axis(center, half, lo, cell, splats, buffer_size, extent):
  start = (center - half - lo) / cell
  stop = (center + half - lo) / cell
  first = np.ceil(start - 0.5)
  cells = [first + j for j in range(splats) if first + j + 0.5 <= stop]
  if not cells and cell > 1.0:
    cells = [np.floor((center - lo) / cell)]
  return [int(c) for c in cells if 0 <= c < buffer_size and (c + 0.5) * cell + lo < extent]


def _axis_ranges_numpy(center, half, lo, cell, splats, buffer_size, extent, in_front):
  """Vectorized (first, begin, end) per token on one axis; see the JAX kernel."""
  first = np.ceil((center - half - lo) / cell - 0.5)
  count = np.floor((center + half - lo) / cell - 0.5 - first) + 1.0
  fallback = (count < 1.0) & (cell > 1.0)
  first = np.where(fallback, np.floor((center - lo) / cell), first)
  count = np.where(fallback, 1.0, np.clip(count, 0.0, splats))
  limit = np.minimum(float(buffer_size), np.ceil((extent - lo) / cell - 0.5))
  begin = np.maximum(-first, 0.0)
  end = np.where(in_front, np.minimum(count, limit - first), 0.0)
  return first.astype(np.int64), begin.astype(np.int64), end.astype(np.int64)


def footprint_visible_numpy_vectorized(intrinsics, world_from_camera, width: int, height: int,
                                       points, occupied, token_size, *, buffer_size: int = 64,
                                       splats: int = 3, footprint_scale: float = 1.0
                                       ) -> np.ndarray:
  """The same footprint z-buffer vectorized over tokens with ``np.minimum.at``.

  One camera; the NumPy baseline of ``benchmarks/scoring.py`` (the plain loop
  :func:`footprint_visible_numpy` is the reference the tests use).
  """
  k = np.asarray(intrinsics, np.float32)
  pose = np.asarray(world_from_camera, np.float32)
  occupied = np.asarray(occupied, bool)
  index = np.flatnonzero(occupied)
  visible = np.zeros(occupied.shape[0], bool)
  if index.size == 0:
    return visible
  points = np.asarray(points, np.float32)[index]
  half = np.float32(0.5) * np.broadcast_to(np.asarray(token_size, np.float32),
                                           (occupied.shape[0],))[index]
  local = (points - pose[:3, 3]) @ pose[:3, :3]
  x, y, z = local[:, 0], local[:, 1], local[:, 2]
  in_front = z > half * np.float32(np.sqrt(3.0))
  inverse = np.where(in_front, 1.0 / np.where(in_front, z, 1.0), 0.0).astype(np.float32)
  u = k[0, 0] * x * inverse + k[0, 2]
  v = k[1, 1] * y * inverse + k[1, 2]
  half_u = footprint_scale * k[0, 0] * np.abs(pose[:3, 0]).sum() * half * inverse
  half_v = footprint_scale * k[1, 1] * np.abs(pose[:3, 1]).sum() * half * inverse
  if not np.any(in_front):
    return visible
  u_lo = np.floor(np.clip((u - half_u)[in_front].min(), 0, width))
  v_lo = np.floor(np.clip((v - half_v)[in_front].min(), 0, height))
  u_hi = np.clip((u + half_u)[in_front].max(), 0, width)
  v_hi = np.clip((v + half_v)[in_front].max(), 0, height)
  widest = (2 * np.maximum(half_u, half_v))[in_front].max()
  cell = max(widest / splats, max(u_hi - u_lo, v_hi - v_lo) / buffer_size, 1.0)
  col = _axis_ranges_numpy(u, half_u, u_lo, cell, splats, buffer_size, width, in_front)
  row = _axis_ranges_numpy(v, half_v, v_lo, cell, splats, buffer_size, height, in_front)
  j = np.arange(splats)
  jr, jc = j[None, :, None], j[None, None, :]
  covered = ((jr >= row[1][:, None, None]) & (jr < row[2][:, None, None])
             & (jc >= col[1][:, None, None]) & (jc < col[2][:, None, None]))
  cells = (row[0][:, None, None] + jr) * buffer_size + col[0][:, None, None] + jc
  distance = np.sqrt(x * x + y * y + z * z)
  key = np.broadcast_to(distance[:, None, None], covered.shape)
  zbuffer = np.full(buffer_size * buffer_size, np.inf, np.float32)
  np.minimum.at(zbuffer, cells[covered], key[covered])
  wins = np.zeros(covered.shape, bool)
  wins[covered] = zbuffer[cells[covered]] >= key[covered]
  visible[index] = wins.any(axis=(1, 2))
  return visible
