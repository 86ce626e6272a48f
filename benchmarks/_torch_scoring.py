"""The sampled ray z-buffer of :mod:`matisse_jax.visibility` in vectorized torch.

The benchmark baseline: the same algorithm as the JAX kernel, written the way
a torch implementation would run it, batched over cameras and tokens as
``[N, M, S*S]`` tensors (no Python loop over cameras, tokens or samples; only
over the three axes and the K static boxes):

1. the conservative screen box of each token cube (clipped to the image);
2. per camera, the buffer: origin on the pixel corner below the boxes, cell =
   max(min(largest box, 1.5 x mean box) / splats, 1 px, extent / buffer_size),
   rounded up to 8 steps per octave;
3. the cell centres inside each box (at most ``splats x splats``, the middle
   ones of a wider box), their pixel
   rays slab-tested exactly against the token's cube in inverse depth (the
   same division-free form as the JAX kernel), and against the static boxes,
   which occlude the samples they meet first;
4. one ``scatter_reduce(amax)`` of inverse depth over the flat
   ``[N * (R * R + 1)]`` buffer (the last cell of each camera absorbs the
   samples that missed); a token wins when one of its samples holds its
   cell's maximum.

Only the benchmarks import this (torch is optional).
"""

from __future__ import annotations

import math

import torch

MEAN_SPANS = 1.5  # matisse_jax.visibility.MEAN_SPANS (this module does not import the library)


def _slab_coefficients(low, high):
  """Coefficients of the inverse-depth interval of a ray inside one slab (see the JAX kernel)."""
  inverse_low = 1.0 / torch.where(low.abs() < 1e-12, torch.full_like(low, -1e-12), low)
  inverse_high = 1.0 / torch.where(high.abs() < 1e-12, torch.full_like(high, 1e-12), high)
  above = low > 0
  inside = (low <= 0) & (high >= 0)
  upper = torch.where(above, inverse_low, inverse_high)
  lower_positive = torch.where(above | inside, inverse_high, inverse_low)
  lower_negative = torch.where(above, inverse_high, inverse_low)
  return upper, lower_positive, lower_negative, inside


def _narrow(entry, leave, direction, coefficients):
  """Intersects the inverse-depth interval ``[leave, entry]`` with one slab's."""
  upper, lower_positive, lower_negative, inside = coefficients
  bound = torch.where(inside, torch.full_like(direction, float("inf")), direction * upper)
  entry = torch.minimum(entry, bound)
  leave = torch.maximum(leave, direction * torch.where(direction > 0, lower_positive,
                                                       lower_negative))
  return entry, leave


@torch.no_grad()
def sampled_visible_torch(intrinsics, world_from_camera, width: int, height: int, points,
                          occupied, token_size, *, occluder_boxes=None, buffer_size: int = 64,
                          splats: int = 3, cell_steps: int | None = None) -> torch.Tensor:
  """Visibility [N, P] of the occupied tokens from N cameras.

  Args:
    intrinsics: [N, 3, 3] float32 tensor.
    world_from_camera: [N, 4, 4] float32 tensor (OpenCV axes).
    width, height: image size in pixels.
    points: [P, 3] float32 tensor of token centres.
    occupied: [P] bool tensor: the tokens that enter the buffer (pass the
      exposed ones, as the JAX default does, to skip the interior).
    token_size: token edge length, a float or a [P] tensor.
    occluder_boxes: optional [K, 2, 3] float32 tensor of static (min, max)
      boxes that occlude and are never reported.
    buffer_size, splats: as in :func:`matisse_jax.visible_tokens_batched`.
    cell_steps: when given, the cell size is rounded up to one of
      ``cell_steps`` steps per octave (``matisse_jax.visibility.CELL_STEPS``).
  """
  num_cameras = world_from_camera.shape[0]
  num_points = points.shape[0]
  index = torch.nonzero(occupied).squeeze(1)
  p = points[index]
  if torch.is_tensor(token_size) and token_size.ndim == 1:
    half_m = 0.5 * token_size[index].to(torch.float32)
  else:
    half_m = torch.full((index.shape[0],), 0.5 * float(token_size))
  pose = world_from_camera
  fx, fy = intrinsics[:, 0, 0, None], intrinsics[:, 1, 1, None]  # [N, 1]
  cx, cy = intrinsics[:, 0, 2, None], intrinsics[:, 1, 2, None]
  half = half_m[None]  # [1, M]

  offset = [p[None, :, a] - pose[:, a, 3, None] for a in range(3)]  # [N, M]
  x, y, depth = (offset[0] * pose[:, 0, j, None] + offset[1] * pose[:, 1, j, None]
                 + offset[2] * pose[:, 2, j, None] for j in range(3))
  reach = [half * (pose[:, 0, j, None].abs() + pose[:, 1, j, None].abs()
                   + pose[:, 2, j, None].abs()) for j in range(3)]
  nearest = depth - reach[2]
  in_front = nearest > 1e-6
  one = torch.ones_like(depth)
  inverse_near = 1.0 / torch.where(in_front, nearest, one)
  inverse_far = 1.0 / torch.where(in_front, depth + reach[2], one)

  def screen_range(center, extent, focal, principal):
    low, high = center - extent, center + extent
    lowest = torch.minimum(low * inverse_near, low * inverse_far)
    highest = torch.maximum(high * inverse_near, high * inverse_far)
    return focal * lowest + principal, focal * highest + principal

  u_min, u_max = screen_range(x, reach[0], fx, cx)
  v_min, v_max = screen_range(y, reach[1], fy, cy)
  u_lo, u_hi = u_min.clamp(0.0, float(width)), u_max.clamp(0.0, float(width))
  v_lo, v_hi = v_min.clamp(0.0, float(height)), v_max.clamp(0.0, float(height))
  in_image = in_front & (u_hi > u_lo) & (v_hi > v_lo)

  big = torch.tensor(1e30)
  origin_u = torch.where(in_image, u_lo, big).amin(1, keepdim=True).floor()  # [N, 1]
  origin_v = torch.where(in_image, v_lo, big).amin(1, keepdim=True).floor()
  extent_u = torch.where(in_image, u_hi, -big).amax(1, keepdim=True) - origin_u
  extent_v = torch.where(in_image, v_hi, -big).amax(1, keepdim=True) - origin_v
  span = torch.where(in_image, torch.maximum(u_hi - u_lo, v_hi - v_lo), torch.zeros_like(u_hi))
  mean_span = span.sum(1, keepdim=True) / in_image.sum(1, keepdim=True).clamp(min=1)
  sized_by = torch.minimum(span.amax(1, keepdim=True), MEAN_SPANS * mean_span)
  cell = torch.maximum((sized_by / splats).clamp(min=1.0),
                       torch.maximum(extent_u, extent_v) * (1.0001 / buffer_size))
  if cell_steps is not None:
    # The float's mantissa rounded up to log2(cell_steps) bits, as the kernel does.
    drop = 23 - int(math.log2(cell_steps))
    bits = cell.to(torch.float32).view(torch.int32)
    cell = ((bits + ((1 << drop) - 1)) & ~((1 << drop) - 1)).view(torch.float32)

  def covered_cells(low, high, origin):
    first = torch.ceil((low - origin) / cell - 0.5)
    count = torch.floor((high - origin) / cell - 0.5) - first + 1.0
    first = first + torch.floor((count - splats).clamp(min=0.0) / 2.0)
    return first, torch.where(in_image, count.clamp(0.0, float(splats)), torch.zeros_like(count))

  col_first, col_count = covered_cells(u_lo, u_hi, origin_u)
  row_first, row_count = covered_cells(v_lo, v_hi, origin_v)

  corner_u = (origin_u + 0.5 * cell - cx) / fx  # [N, 1]
  corner_v = (origin_v + 0.5 * cell - cy) / fy
  corner = [pose[:, a, 2, None] + pose[:, a, 0, None] * corner_u + pose[:, a, 1, None] * corner_v
            for a in range(3)]
  step_u = [pose[:, a, 0, None] * (cell / fx) for a in range(3)]
  step_v = [pose[:, a, 1, None] * (cell / fy) for a in range(3)]

  j = torch.arange(splats * splats)
  j_col = (j % splats).to(torch.float32)  # [S*S]
  j_row = (j // splats).to(torch.float32)
  col = col_first[..., None]  # [N, M, 1]
  row = row_first[..., None]
  direction = [(corner[a] + step_u[a] * col_first + step_v[a] * row_first)[..., None]
               + step_u[a][..., None] * j_col + step_v[a][..., None] * j_row for a in range(3)]
  entry = torch.full(direction[0].shape, float("inf"))
  leave = torch.zeros(direction[0].shape)
  for a in range(3):
    coefficients = _slab_coefficients(offset[a] - half, offset[a] + half)
    entry, leave = _narrow(entry, leave, direction[a], [c[..., None] for c in coefficients])
  hit = (j_col < col_count[..., None]) & (j_row < row_count[..., None]) & (leave <= entry)
  if occluder_boxes is not None:
    for b in range(occluder_boxes.shape[0]):
      box_entry = torch.full(direction[0].shape, float("inf"))
      box_leave = torch.zeros(direction[0].shape)
      for a in range(3):
        coefficients = _slab_coefficients(occluder_boxes[b, 0, a] - pose[:, a, 3],
                                          occluder_boxes[b, 1, a] - pose[:, a, 3])
        box_entry, box_leave = _narrow(box_entry, box_leave, direction[a],
                                       [c[:, None, None] for c in coefficients])
      hit &= ~((box_leave <= box_entry) & (box_entry > entry))

  num_cells = buffer_size * buffer_size
  stride = num_cells + 1
  sample_cell = torch.where(hit, (row + j_row) * buffer_size + (col + j_col),
                            torch.tensor(float(num_cells))).to(torch.int64)
  flat = (sample_cell + (torch.arange(num_cameras) * stride)[:, None, None]).reshape(-1)
  key = torch.where(hit, entry, torch.zeros_like(entry)).reshape(-1)
  buffer = torch.zeros(num_cameras * stride)
  buffer.scatter_reduce_(0, flat, key, reduce="amax")
  wins = hit & (buffer[flat].reshape(hit.shape) <= key.reshape(hit.shape))
  visible = torch.zeros(num_cameras, num_points, dtype=torch.bool)
  visible[:, index] = wins.any(-1)
  return visible
