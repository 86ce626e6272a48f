"""Exact token visibility by ray casting the occupied cubes (NumPy, float64).

The ground truth that :mod:`matisse_jax.visibility` approximates: one ray per
pixel centre, slab-tested against every occupied axis-aligned cube; a token is
visible when its cube is the first one hit by at least one ray. Slow and plain
on purpose; used by the tests and the benchmarks.
"""

from __future__ import annotations

import numpy as np


def exact_visible_tokens(intrinsics, world_from_camera, width: int, height: int, points,
                         occupied, token_size, *, occluder_boxes=None,
                         chunk: int = 2048) -> np.ndarray:
  """Exact visibility of axis-aligned token cubes from one camera.

  Args:
    intrinsics: [3, 3] pinhole intrinsics (pixel ``(u, v)`` centred at ``+0.5``).
    world_from_camera: [4, 4] camera-to-world transform (OpenCV axes).
    width: image width in pixels.
    height: image height in pixels.
    points: [P, 3] cube centres.
    occupied: [P] bool, which cubes exist.
    token_size: cube edge, a scalar or [P].
    occluder_boxes: optional [K, 2, 3] static (min, max) boxes that hide
      what lies behind them (never reported).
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
  boxes = np.zeros((0, 2, 3)) if occluder_boxes is None else np.asarray(occluder_boxes, np.float64)
  num_tokens = lo.shape[0]
  lo = np.concatenate([lo, boxes[:, 0]])
  hi = np.concatenate([hi, boxes[:, 1]])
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
      any_hit = np.isfinite(distance[np.arange(d.shape[0]), first]) & (first < num_tokens)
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


def sampled_visible_numpy(intrinsics, world_from_camera, width: int, height: int, points,
                          occupied, token_size, *, occluder_boxes=None, object_ids=None,
                          buffer_size: int = 64, splats: int = 3,
                          slivers: bool = False) -> np.ndarray:
  """The sampled ray z-buffer of :mod:`matisse_jax.visibility`, written plainly in NumPy.

  Same algorithm, one camera, float32 where the JAX path is, with a loop
  over tokens and their samples and a plain slab test per sample ray (the
  JAX kernel's division-free form is not used): a reference for the JAX
  implementation.

  With ``object_ids`` every object has its own buffer, framed and sized by
  its own tokens alone; a sample enters its own object's buffer, and it wins
  when its entry is the nearest of its cell and no other object's buffer
  holds a nearer entry in the cell that contains the sample's pixel position.

  With ``slivers`` each token face that looks at the camera also casts the
  pixel ray nearest its centre's projection: it sees the token when it hits
  the token's cube and enters no nearer cube of a token that holds the
  nearest entry of one of the four cells of the token's buffer around it
  (the highest index where several do), no static box, and no other
  object's buffer cell that holds the ray has a nearer entry; those cells'
  entries are taken without the static boxes (which the ray tests itself).
  """
  f32 = np.float32
  k = np.asarray(intrinsics, f32)
  pose = np.asarray(world_from_camera, f32)
  points = np.asarray(points, f32)
  occupied = np.asarray(occupied, bool)
  half = f32(0.5) * np.broadcast_to(np.asarray(token_size, f32), (points.shape[0],))
  boxes = np.zeros((0, 2, 3), f32) if occluder_boxes is None else np.asarray(occluder_boxes, f32)
  rotation, origin = pose[:3, :3], pose[:3, 3]
  fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
  visible = np.zeros(points.shape[0], bool)
  # Every occupied token's screen box (the corners of [x +- reach] / [z +- reach_z]).
  index = np.flatnonzero(occupied)
  local = (points[index] - origin) @ rotation
  reach = half[index, None] * np.abs(rotation).sum(axis=0)  # along the camera axes
  near, far = local[:, 2] - reach[:, 2], local[:, 2] + reach[:, 2]
  with np.errstate(divide="ignore", invalid="ignore"):
    corners_u = np.stack([fx * (local[:, 0] + s * reach[:, 0]) / z + cx
                          for s in (-1, 1) for z in (near, far)])
    corners_v = np.stack([fy * (local[:, 1] + s * reach[:, 1]) / z + cy
                          for s in (-1, 1) for z in (near, far)])
  u0, u1 = np.clip(corners_u.min(axis=0), 0, width), np.clip(corners_u.max(axis=0), 0, width)
  v0, v1 = np.clip(corners_v.min(axis=0), 0, height), np.clip(corners_v.max(axis=0), 0, height)
  keep = (near > 1e-6) & (u1 > u0) & (v1 > v0)
  boxes_in = list(zip(index[keep], u0[keep], u1[keep], v0[keep], v1[keep]))
  if not boxes_in:
    return visible
  ids = (np.zeros(points.shape[0], np.int64) if object_ids is None
         else np.asarray(object_ids, np.int64))
  frames = {}  # object -> (origin_u, origin_v, cell)
  for g in sorted({ids[b[0]] for b in boxes_in}):
    table = np.array([b[1:] for b in boxes_in if ids[b[0]] == g], f32)
    origin_u, origin_v = np.floor(table[:, 0].min()), np.floor(table[:, 2].min())
    spans = np.maximum(table[:, 1] - table[:, 0], table[:, 3] - table[:, 2])
    sized_by = min(spans.max(), f32(1.5) * spans.mean())  # at most the kernel's MEAN_SPANS x mean
    extent = max(table[:, 1].max() - origin_u, table[:, 3].max() - origin_v)
    cell = f32(max(sized_by / splats, 1.0, extent * (1.0001 / buffer_size)))
    # Rounded up to 8 steps per octave (m * 2^e, m in 1, 9/8, ..., 15/8).
    exponent = np.floor(np.log2(cell))
    cell = f32(np.ceil(cell / 2.0 ** exponent * 8.0 - 1e-6) / 8.0 * 2.0 ** exponent)
    frames[g] = (origin_u, origin_v, cell)

  def slab_entry(direction, lo, hi):
    """Ray parameter (camera depth) where origin + t * direction enters [lo, hi], or inf."""
    t0 = (lo - origin) / direction  # under the caller's errstate: a zero component is fine
    t1 = (hi - origin) / direction
    t0 = np.where(np.isnan(t0), -np.inf, t0)
    t1 = np.where(np.isnan(t1), np.inf, t1)
    enter, leave = np.max(np.minimum(t0, t1)), np.min(np.maximum(t0, t1))
    return max(enter, 0.0) if leave >= max(enter, 0.0) else np.inf

  samples = []  # (token, (object, cell), depth, (u, v))
  free_samples = []  # the same, static boxes ignored
  with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to a slab
    for p, u0, u1, v0, v1 in boxes_in:
      origin_u, origin_v, cell = frames[ids[p]]
      first_col = np.ceil((u0 - origin_u) / cell - 0.5)
      first_row = np.ceil((v0 - origin_v) / cell - 0.5)
      cols = int(np.floor((u1 - origin_u) / cell - 0.5) - first_col + 1)
      rows = int(np.floor((v1 - origin_v) / cell - 0.5) - first_row + 1)
      # A box wider than S cells keeps its S middle cells.
      first_col += max(cols - splats, 0) // 2
      first_row += max(rows - splats, 0) // 2
      cols, rows = min(cols, splats), min(rows, splats)
      for i in range(max(rows, 0)):
        for j in range(max(cols, 0)):
          col, row = first_col + j, first_row + i
          u = origin_u + (col + 0.5) * cell
          v = origin_v + (row + 0.5) * cell
          direction = rotation @ np.array([(u - cx) / fx, (v - cy) / fy, 1.0], f32)
          depth = slab_entry(direction, points[p] - half[p], points[p] + half[p])
          if not np.isfinite(depth):
            continue
          free_samples.append((p, (ids[p], int(row * buffer_size + col)), depth))
          if any(slab_entry(direction, lo, hi) < depth for lo, hi in boxes):
            continue
          samples.append((p, (ids[p], int(row * buffer_size + col)), depth, (u, v)))
  nearest = {}
  for _, c, depth, _ in samples:
    nearest[c] = min(nearest.get(c, np.inf), depth)
  for p, c, depth, (u, v) in samples:
    front = nearest[c]
    for g, (origin_u, origin_v, cell) in frames.items():
      col, row = np.floor((u - origin_u) / cell), np.floor((v - origin_v) / cell)
      if g != ids[p] and 0 <= col < buffer_size and 0 <= row < buffer_size:
        front = min(front, nearest.get((g, int(row * buffer_size + col)), np.inf))
    if depth <= front * (1 + 1e-6):  # the kernel's tie tolerance
      visible[p] = True
  if not slivers:
    return visible
  free_nearest, owner = {}, {}  # cell -> nearest depth, the highest token index holding it
  for _, c, depth in free_samples:
    free_nearest[c] = min(free_nearest.get(c, np.inf), depth)
  for p, c, depth in free_samples:
    if depth <= free_nearest[c] * (1 + 1e-6):
      owner[c] = max(owner.get(c, -1), p)
  with np.errstate(divide="ignore", invalid="ignore"):
    for p in index:
      if ids[p] not in frames:
        continue
      origin_u, origin_v, cell = frames[ids[p]]
      for a in range(3):
        face = points[p] - origin
        if abs(face[a]) <= half[p]:
          continue  # the camera lies in the slab of this axis: no face looks at it
        face[a] -= np.sign(face[a]) * half[p]
        x, y, z = face @ rotation
        if z <= 1e-6:
          continue
        u, v = np.floor(fx * x / z + cx) + f32(0.5), np.floor(fy * y / z + cy) + f32(0.5)
        if not (0 < u < width and 0 < v < height):
          continue
        direction = rotation @ np.array([(u - cx) / fx, (v - cy) / fy, 1.0], f32)
        depth = slab_entry(direction, points[p] - half[p], points[p] + half[p])
        if not np.isfinite(depth):
          continue
        hidden = any(slab_entry(direction, lo, hi) < depth for lo, hi in boxes)
        col, row = np.floor((u - origin_u) / cell - 0.5), np.floor((v - origin_v) / cell - 0.5)
        for c, r in ((col, row), (col + 1, row), (col, row + 1), (col + 1, row + 1)):
          if 0 <= c < buffer_size and 0 <= r < buffer_size:
            q = owner.get((ids[p], int(r * buffer_size + c)), -1)
            if q >= 0 and q != p:
              hidden |= slab_entry(direction, points[q] - half[q],
                                   points[q] + half[q]) * (1 + 1e-6) < depth
        for g, (other_u, other_v, other_cell) in frames.items():
          c, r = np.floor((u - other_u) / other_cell), np.floor((v - other_v) / other_cell)
          if g != ids[p] and 0 <= c < buffer_size and 0 <= r < buffer_size:
            hidden |= free_nearest.get((g, int(r * buffer_size + c)), np.inf) * (1 + 1e-6) < depth
        visible[p] |= not hidden
  return visible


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
