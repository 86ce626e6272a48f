"""The footprint z-buffer and view gain in vectorized torch (benchmark baseline).

The same algorithm as :mod:`matisse_jax.visibility`, batched over cameras
with ``scatter_reduce(amin)``, the way a torch implementation of the original
code would run it. Only the benchmarks import this (torch is optional).
"""

from __future__ import annotations

import math

import torch


def _axis_ranges(center, half, lo, cell, splats, buffer_size, extent, in_front):
  first = torch.ceil((center - half - lo) / cell - 0.5)
  count = torch.floor((center + half - lo) / cell - 0.5 - first) + 1.0
  fallback = (count < 1.0) & (cell > 1.0)
  first = torch.where(fallback, torch.floor((center - lo) / cell), first)
  count = torch.where(fallback, torch.ones_like(count), count.clamp(0.0, splats))
  limit = torch.clamp(torch.ceil((extent - lo) / cell - 0.5), max=float(buffer_size))
  begin = torch.clamp(-first, min=0.0)
  end = torch.where(in_front, torch.minimum(count, limit - first), torch.zeros_like(count))
  return first.long(), begin.long(), end.long()


@torch.no_grad()
def footprint_visible_torch(intrinsics, world_from_camera, width: int, height: int, points,
                            occupied, token_size: float, *, buffer_size: int = 64,
                            splats: int = 3) -> torch.Tensor:
  """Visibility [N, P] of the occupied tokens from N cameras.

  Args:
    intrinsics: [N, 3, 3] float32 tensor.
    world_from_camera: [N, 4, 4] float32 tensor.
    width, height: image size in pixels.
    points: [P, 3] float32 tensor of token centres.
    occupied: [P] bool tensor.
    token_size: token edge length.
    buffer_size, splats: as in :func:`matisse_jax.visible_tokens_batched`.
  """
  index = torch.nonzero(occupied).squeeze(1)
  p = points[index]
  half = 0.5 * token_size
  rotation = world_from_camera[:, :3, :3]
  offset = p[None] - world_from_camera[:, None, :3, 3]
  local = torch.einsum("nmj,nji->nmi", offset, rotation)
  x, y, z = local.unbind(-1)
  in_front = z > half * math.sqrt(3.0)
  inverse = torch.where(in_front, 1.0 / torch.where(in_front, z, torch.ones_like(z)),
                        torch.zeros_like(z))
  fx, fy = intrinsics[:, 0, 0, None], intrinsics[:, 1, 1, None]
  u = fx * x * inverse + intrinsics[:, 0, 2, None]
  v = fy * y * inverse + intrinsics[:, 1, 2, None]
  half_u = fx * rotation[:, :, 0].abs().sum(1, keepdim=True) * half * inverse
  half_v = fy * rotation[:, :, 1].abs().sum(1, keepdim=True) * half * inverse
  big = torch.tensor(1e30)
  u_lo = torch.where(in_front, u - half_u, big).amin(1, keepdim=True).clamp(0, width).floor()
  v_lo = torch.where(in_front, v - half_v, big).amin(1, keepdim=True).clamp(0, height).floor()
  u_hi = torch.where(in_front, u + half_u, -big).amax(1, keepdim=True).clamp(0, width)
  v_hi = torch.where(in_front, v + half_v, -big).amax(1, keepdim=True).clamp(0, height)
  widest = torch.where(in_front, 2 * torch.maximum(half_u, half_v),
                       torch.zeros_like(u)).amax(1, keepdim=True)
  cell = torch.maximum(torch.maximum(widest / splats,
                                     torch.maximum(u_hi - u_lo, v_hi - v_lo) / buffer_size),
                       torch.ones_like(widest))
  col = _axis_ranges(u, half_u, u_lo, cell, splats, buffer_size, width, in_front)
  row = _axis_ranges(v, half_v, v_lo, cell, splats, buffer_size, height, in_front)
  j = torch.arange(splats)
  jr, jc = j[:, None], j[None, :]
  r_first, r_begin, r_end = (a[..., None, None] for a in row)
  c_first, c_begin, c_end = (a[..., None, None] for a in col)
  covered = (jr >= r_begin) & (jr < r_end) & (jc >= c_begin) & (jc < c_end)
  num_cells = buffer_size * buffer_size
  stride = num_cells + 1
  cells = (r_first + jr) * buffer_size + c_first + jc
  num_cameras = world_from_camera.shape[0]
  flat = torch.where(covered, cells, torch.full_like(cells, num_cells))
  flat = (flat + (torch.arange(num_cameras) * stride)[:, None, None, None]).reshape(-1)
  distance = torch.sqrt(x * x + y * y + z * z)
  key = distance[..., None, None].expand(covered.shape).reshape(-1)
  zbuffer = torch.full((num_cameras * stride,), float("inf"))
  zbuffer.scatter_reduce_(0, flat, key, reduce="amin")
  zbuffer[torch.arange(1, num_cameras + 1) * stride - 1] = -float("inf")
  wins = (zbuffer[flat] >= key).reshape(covered.shape).any(-1).any(-1)
  visible = torch.zeros(num_cameras, points.shape[0], dtype=torch.bool)
  visible[:, index] = wins
  return visible
