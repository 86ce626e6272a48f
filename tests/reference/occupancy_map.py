"""Plain NumPy references of the occupancy baselines' map and search.

Shares no code with :mod:`matisse_jax.occupancy_map`:

- :func:`exact_depth` casts a coarse pixel's ray exactly (slab test) against
  every occupied token cube and every box, one by one;
- :func:`seen_cells` applies the map's rule (a cell's centre no farther than
  its pixel's depth plus half its diagonal) to that exact depth;
- :func:`best_branch_value` enumerates every branch of distinct candidates.
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def _slab(origin, direction, low, high):
  """(entry, leave) of one ray in one box; entry > leave when it misses."""
  entry, leave = 0.0, math.inf
  for a in range(3):
    if abs(direction[a]) < 1e-12:
      if origin[a] < low[a] or origin[a] > high[a]:
        return math.inf, 0.0
      continue
    t0, t1 = (low[a] - origin[a]) / direction[a], (high[a] - origin[a]) / direction[a]
    entry, leave = max(entry, min(t0, t1)), min(leave, max(t0, t1))
  return entry, leave


def pixel_directions(intrinsics, world_from_camera, image_width, image_height, width):
  """[H * W, 3] unit directions of the coarse pixel centres, one loop per pixel."""
  height = max(1, round(image_height * width / image_width))
  rows = []
  for r in range(height):
    for c in range(width):
      u = (c + 0.5) * image_width / width
      v = (r + 0.5) * image_height / height
      local = np.array([(u - intrinsics[0, 2]) / intrinsics[0, 0],
                        (v - intrinsics[1, 2]) / intrinsics[1, 1], 1.0])
      world = world_from_camera[:3, :3] @ local
      rows.append(world / np.linalg.norm(world))
  return np.array(rows), height


def exact_depth(origin, directions, occupied, token_centers, token_size, boxes=()):
  """[R] exact distance to the first occupied token cube or box along each ray."""
  depth = np.full(len(directions), math.inf)
  for r, d in enumerate(directions):
    for o in range(occupied.shape[0]):
      half = token_size[o] / 2
      for q in np.flatnonzero(occupied[o]):
        entry, leave = _slab(origin, d, token_centers[o, q] - half, token_centers[o, q] + half)
        if entry <= leave:
          depth[r] = min(depth[r], entry)
    for low, high in boxes:
      entry, leave = _slab(origin, d, np.asarray(low), np.asarray(high))
      if entry <= leave:
        depth[r] = min(depth[r], entry)
  return depth


def seen_cells(intrinsics, world_from_camera, image_width, image_height, width, depth,
               token_centers, token_size):
  """[O, Q] bool the map's rule on the depth ``depth`` [H * W], cell by cell."""
  height = max(1, round(image_height * width / image_width))
  rotation, center = world_from_camera[:3, :3], world_from_camera[:3, 3]
  seen = np.zeros(token_centers.shape[:2], bool)
  for o in range(token_centers.shape[0]):
    for q in range(token_centers.shape[1]):
      p = token_centers[o, q]
      local = rotation.T @ (p - center)
      if local[2] <= 0:
        continue
      u = intrinsics[0, 0] * local[0] / local[2] + intrinsics[0, 2]
      v = intrinsics[1, 1] * local[1] / local[2] + intrinsics[1, 2]
      col, row = math.floor(u * width / image_width), math.floor(v * height / image_height)
      if not (0 <= col < width and 0 <= row < height):
        continue
      tolerance = 0.5 * math.sqrt(3) * token_size[o]
      seen[o, q] = np.linalg.norm(p - center) <= depth[row * width + col] + tolerance
  return seen


def branch_value(branch, gains, positions, start, has_start, coefficient):
  """NBVP's path-discounted gain of one branch, from its definition."""
  value, length, here = 0.0, 0.0, start
  for h, c in enumerate(branch):
    if h or has_start:
      length += float(np.linalg.norm(positions[c] - here))
    value += gains[c] * math.exp(-coefficient * length)
    here = positions[c]
  return value


def best_branch_value(gains, positions, start, has_start, allowed, horizon, coefficient):
  """The best value over every branch of ``min(horizon, allowed)`` distinct allowed candidates."""
  pool = [int(c) for c in np.flatnonzero(allowed)]
  length = min(horizon, len(pool))
  if not length:
    return -math.inf
  return max(branch_value(b, gains, positions, start, has_start, coefficient)
             for b in itertools.permutations(pool, length))
