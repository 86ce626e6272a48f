"""Token visibility by a depth buffer over token footprints.

A token is an axis-aligned cube (one cell of the token grid). Ground truth is
the exact rendering of the occupied cubes with one ray per pixel centre: a
token is visible when it is the first cube hit by at least one pixel.

The fast approximation used here ("footprint z-buffer") works on a small
``buffer_size x buffer_size`` depth buffer laid over the image-space box of
the occupied tokens, clipped to the image:

1. Each occupied token in front of the camera projects to a screen-space
   footprint: the box spanned by its cube under the affine camera at its
   centre depth, ``half * (|r_x|_1 fx, |r_y|_1 fy) / z`` around the projected
   centre (``r_x``, ``r_y`` the camera axes in world coordinates), scaled by
   ``footprint_scale``.
2. The buffer cell size is chosen from the projected token size: the largest
   footprint spans at most ``splats`` cells per axis, the buffer covers the
   whole box, and a cell is never smaller than a pixel. So each footprint is
   rasterized *exactly* (every cell whose centre lies inside it) with a fixed
   ``splats x splats`` scatter per token, and tokens cannot leak through gaps
   between neighbours' footprints. The buffer starts on a pixel corner: with
   one-pixel cells (small tokens) its samples are the exact rendering's pixel
   centres.
3. Each cell keeps the smallest distance from the camera centre among the
   tokens covering it (``scatter-min``).
4. A token is visible when it wins (holds the minimum of) at least one of its
   footprint cells. A token partly hidden by nearer tokens therefore stays
   visible, unlike a test at its centre pixel only.

Only occupied tokens are splatted, so the cost is ``splats^2`` scatters per
occupied token; ``max_occupied`` compacts them to a static count first, and
:func:`exposed_tokens` drops interior tokens (exactly: they are never hit
first).

Defaults (``buffer_size=64``, ``splats=3``, ``footprint_scale=1``) were
chosen on the 30 single-object development meshes seen from the 26 valid
positions of the 1 m cube at 256x256: F1 against the exact rendering 0.92 to
0.98 per object (mean 0.94; ``benchmarks/scoring.py`` reports it). The
largest footprint sets the cell size, so a scene whose tokens project to very
different sizes (one token very near the camera) gets a coarse buffer; a
finer buffer (``buffer_size``, ``splats``) converges to the exact rendering.

Kernels are written for one camera and vmapped once over the cameras.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from matisse_jax import _checks
from matisse_jax.camera import Camera

DEFAULT_BUFFER_SIZE = 64
DEFAULT_SPLATS = 3
DEFAULT_FOOTPRINT_SCALE = 1.0


def footprint_cells(camera: Camera, points: jax.Array, valid: jax.Array,
                    half_size: jax.Array, *, buffer_size: int, splats: int,
                    footprint_scale: float) -> tuple[tuple, tuple, jax.Array]:
  """Rasterizes the token footprints into one camera's depth buffer (no checks).

  A building block of :func:`compact_visibility` and of the soft visibility
  of :mod:`matisse_jax.refine`.

  Args:
    camera: unbatched camera.
    points: [M, 3] token centres.
    valid: [M] bool, tokens that take part (occupied).
    half_size: [M] half edge length of each token cube.
    buffer_size: static R, depth-buffer cells per axis.
    splats: static S, cells rasterized per axis of a footprint.
    footprint_scale: static scale of the footprint box.

  Returns:
    ``(row, col, distance)``: ``row`` and ``col`` are ``(first, begin, end)``
    triples of [M] int32 (the covered cells on that axis are ``first + j``
    for ``begin <= j < end``; empty for tokens that take no part), and
    ``distance`` [M] is each token's distance from the camera centre.
  """
  # Written component by component: XLA:CPU runs tiny (size-3) dots and
  # reductions through a slow generic path, elementwise code vectorizes well.
  pose = camera.world_from_camera
  offset = [points[:, i] - pose[i, 3] for i in range(3)]
  x, y, depth = (offset[0] * pose[0, j] + offset[1] * pose[1, j] + offset[2] * pose[2, j]
                 for j in range(3))
  # A cube whose centre is nearer than its half-diagonal may straddle the
  # image plane; it is neither visible nor an occluder (valid candidates keep
  # a safe distance from the geometry, so this only removes degenerate cases).
  in_front = valid & (depth > half_size * np.sqrt(3.0))
  inverse_depth = jnp.where(in_front, 1.0 / jnp.where(in_front, depth, 1.0), 0.0)
  k = camera.intrinsics
  u = k[0, 0] * x * inverse_depth + k[0, 2]
  v = k[1, 1] * y * inverse_depth + k[1, 2]
  # Half extent of the cube's projection along the image axes (affine model):
  # |r|_1 for the camera's x and y axes r, the columns 0 and 1 of the pose.
  reach_x = abs(pose[0, 0]) + abs(pose[1, 0]) + abs(pose[2, 0])
  reach_y = abs(pose[0, 1]) + abs(pose[1, 1]) + abs(pose[2, 1])
  half_u = (footprint_scale * k[0, 0] * reach_x) * half_size * inverse_depth
  half_v = (footprint_scale * k[1, 1] * reach_y) * half_size * inverse_depth

  width, height = float(camera.width), float(camera.height)
  big = jnp.float32(1e30)
  # The buffer starts on a pixel corner, so that with one-pixel cells its
  # cell centres are exactly the pixel centres of the exact rendering.
  u_lo = jnp.floor(jnp.clip(jnp.min(jnp.where(in_front, u - half_u, big)), 0.0, width))
  v_lo = jnp.floor(jnp.clip(jnp.min(jnp.where(in_front, v - half_v, big)), 0.0, height))
  u_hi = jnp.clip(jnp.max(jnp.where(in_front, u + half_u, -big)), 0.0, width)
  v_hi = jnp.clip(jnp.max(jnp.where(in_front, v + half_v, -big)), 0.0, height)
  widest = jnp.max(jnp.where(in_front, 2.0 * jnp.maximum(half_u, half_v), 0.0))
  cell = jnp.maximum(jnp.maximum(widest / splats,
                                 jnp.maximum(u_hi - u_lo, v_hi - v_lo) / buffer_size),
                     1.0)

  def covered_range(center, half, lo, extent):
    """First cell [M] on one axis and the range [M] of offsets j in [0, S) covered.

    Cell ``first + j`` is covered when its centre lies in the footprint and
    inside the buffer and the image; the covered offsets are contiguous.
    """
    first = jnp.ceil((center - half - lo) / cell - 0.5)
    count = jnp.floor((center + half - lo) / cell - 0.5 - first) + 1.0
    # With cells coarser than pixels, a footprint may contain pixel centres
    # but no cell centre: use the cell under its projected centre. With
    # one-pixel cells the samples are the pixel centres, as in the exact
    # rendering, and a token that covers none of them is not seen.
    fallback = (count < 1.0) & (cell > 1.0)
    first = jnp.where(fallback, jnp.floor((center - lo) / cell), first)
    count = jnp.where(fallback, 1.0, jnp.clip(count, 0.0, splats))
    # Cell i lies in the buffer and the image when 0 <= i < limit.
    limit = jnp.minimum(float(buffer_size), jnp.ceil((extent - lo) / cell - 0.5))
    begin = jnp.maximum(-first, 0.0)
    end = jnp.where(in_front, jnp.minimum(count, limit - first), 0.0)
    return first.astype(jnp.int32), begin.astype(jnp.int32), end.astype(jnp.int32)

  col = covered_range(u, half_u, u_lo, width)
  row = covered_range(v, half_v, v_lo, height)
  distance = jnp.sqrt(x * x + y * y + depth * depth)
  return row, col, distance


def _winners(row, col, distance, *, buffer_size, splats):
  """Which tokens win at least one of their footprint cells, for N cameras.

  One flat scatter-min over all cameras' buffers: XLA's CPU scatter is several
  times faster on a flat index than on a vmapped (batched) one. Everything
  per footprint sample is a few integer operations on per-token values, since
  XLA recomputes fused producers for every sample.

  Args:
    row: ``(first, begin, end)``, each [N, M] int32: the buffer rows
      ``first + j`` with ``begin <= j < end`` are covered.
    col: the same for the columns.
    distance: [N, M] distance of each token from the camera centre.
    buffer_size: static R.
    splats: static S, the largest footprint in cells per axis.

  Returns:
    [N, M] bool.
  """
  num_cameras, num_tokens = distance.shape
  num_cells = buffer_size * buffer_size
  stride = num_cells + 1  # the last cell of each camera absorbs uncovered samples
  offset = jnp.arange(splats, dtype=jnp.int32)
  row_first, row_begin, row_end = (a[:, :, None, None] for a in row)
  col_first, col_begin, col_end = (a[:, :, None, None] for a in col)
  j_row, j_col = offset[:, None], offset[None, :]
  covered = ((j_row >= row_begin) & (j_row < row_end) & (j_col >= col_begin)
             & (j_col < col_end))  # [N, M, S, S]
  cell = (row_first + j_row) * buffer_size + col_first + j_col
  camera_base = (jnp.arange(num_cameras, dtype=jnp.int32) * stride)[:, None, None, None]
  flat = jnp.where(covered, cell, num_cells) + camera_base
  key = jnp.broadcast_to(distance[:, :, None, None], flat.shape)
  zbuffer = jnp.full((num_cameras * stride,), jnp.inf, jnp.float32)
  zbuffer = zbuffer.at[flat.reshape(-1)].min(key.reshape(-1), mode="promise_in_bounds")
  # No token wins the absorbing cell.
  zbuffer = zbuffer.at[jnp.arange(1, num_cameras + 1) * stride - 1].set(-jnp.inf)
  wins = (zbuffer[flat] >= key).reshape(num_cameras, num_tokens, -1)
  # An int8 max is reduced in its own kernel; a boolean `any` over the few
  # samples got fused into the [N, P] output gather and was redone per output.
  return jnp.max(wins.astype(jnp.int8), axis=-1) > 0


def check_visibility_inputs(points, occupied, token_size):
  """Checks points [P, 3], occupied [P] bool and token_size (scalar or [P])."""
  _checks.check_shape("points", points, (None, 3))
  _checks.check_floating("points", points)
  num_points = points.shape[0]
  _checks.check_shape("occupied", occupied, (num_points,))
  _checks.check_bool("occupied", occupied)
  if jnp.ndim(token_size) not in (0, 1) or (jnp.ndim(token_size) == 1 and
                                            jnp.shape(token_size)[0] != num_points):
    raise ValueError(
        f"token_size must be a scalar or have shape ({num_points},), got {jnp.shape(token_size)}")
  _checks.check_finite("points", points)
  _checks.check_finite("token_size", token_size)
  _checks.check_positive("token_size", token_size)


def check_camera(camera: Camera, batch_rank: int):
  """Checks that ``camera`` is a Camera with ``batch_rank`` batch axes and finite fields."""
  _checks.check_type("camera", camera, Camera)
  if len(camera.batch_shape) != batch_rank:
    fix = ("pass a batched Camera (batch shape [N]), or use visible_tokens for one camera"
           if batch_rank else "pass one camera, e.g. cameras[i]")
    raise ValueError(f"camera must have {batch_rank} batch axes, got batch shape "
                     f"{camera.batch_shape}: {fix}")
  _checks.check_rank("camera.intrinsics", camera.intrinsics, 2 + batch_rank)
  if batch_rank and camera.world_from_camera.shape[0] == 0:
    raise ValueError("cameras must hold at least one camera, got an empty candidate set")
  _checks.check_finite("camera.world_from_camera", camera.world_from_camera)
  _checks.check_finite("camera.intrinsics", camera.intrinsics)


def buffer_overflow(occupied, max_occupied: int | None) -> jax.Array:
  """[] bool: more occupied tokens than a depth buffer of ``max_occupied`` holds (jit-able)."""
  if max_occupied is None:
    return jnp.asarray(False)
  return jnp.sum(jnp.asarray(occupied)) > max_occupied


def compact_indices(occupied: jax.Array, max_occupied: int | None):
  """Indices [M] of the occupied points (padded with P) and their mask [M] (no checks)."""
  num_points = occupied.shape[0]
  size = num_points if max_occupied is None else min(max_occupied, num_points)
  (index,) = jnp.nonzero(occupied, size=size, fill_value=num_points)
  return index, index < num_points


def compact_visibility(cameras: Camera, points, occupied, token_size, *, max_occupied,
                       buffer_size, splats, footprint_scale):
  """Visibility of the occupied tokens only, in compacted order (no checks).

  The building block of :func:`visible_tokens_batched` for consumers that
  reduce over tokens right away (the scene gain): they avoid the [N, P]
  expansion.

  Returns:
    ``(index, visible)``: [M] int32 point index of each compact slot (``P``
    for unused slots) and [N, M] bool visibility of the slots.
  """
  num_points = points.shape[0]
  half_size = 0.5 * jnp.broadcast_to(jnp.asarray(token_size, jnp.float32), (num_points,))
  index, mask = compact_indices(occupied, max_occupied)
  gather = jnp.minimum(index, num_points - 1)
  compact_points = points[gather].astype(jnp.float32)
  compact_half = half_size[gather]
  kernel = functools.partial(footprint_cells, buffer_size=buffer_size, splats=splats,
                             footprint_scale=footprint_scale)
  row, col, distance = jax.vmap(kernel, in_axes=(0, None, None, None))(
      cameras, compact_points, mask, compact_half)
  return index, _winners(row, col, distance, buffer_size=buffer_size, splats=splats)


@functools.partial(
    jax.jit, static_argnames=("max_occupied", "buffer_size", "splats", "footprint_scale"))
def _visible_tokens_batched(cameras, points, occupied, token_size, *, max_occupied,
                            buffer_size, splats, footprint_scale):
  index, compact_visible = compact_visibility(
      cameras, points, occupied, token_size, max_occupied=max_occupied,
      buffer_size=buffer_size, splats=splats, footprint_scale=footprint_scale)
  # Back to [N, P] by a gather: point p reads its compact slot, or a False column.
  slot = jnp.cumsum(occupied) - 1
  slot = jnp.where(occupied & (slot < index.shape[0]), slot, index.shape[0])
  padded = jnp.concatenate([compact_visible, jnp.zeros((compact_visible.shape[0], 1), bool)], 1)
  return padded[:, slot]


def visible_tokens_batched(cameras: Camera, points, occupied, *, token_size,
                           max_occupied: int | None = None,
                           buffer_size: int = DEFAULT_BUFFER_SIZE,
                           splats: int = DEFAULT_SPLATS,
                           footprint_scale: float = DEFAULT_FOOTPRINT_SCALE,
                           return_overflow: bool = False):
  """Visibility of the tokens from N cameras at once.

  The occupied tokens are compacted once and the one-camera kernel is vmapped
  over the cameras. All points share one depth buffer per camera, so tokens of
  several objects occlude each other.

  Args:
    cameras: a :class:`Camera` with batch shape [N].
    points: [P, 3] token centres (one or several objects).
    occupied: [P] bool; only occupied tokens are visible or occlude.
    token_size: edge length of a token cube, a scalar or [P].
    max_occupied: static bound on the number of occupied tokens; compacting to
      it makes the cost proportional to it instead of P. Must be at least the
      true count (checked on concrete inputs; under ``jit`` the excess tokens
      are dropped). ``None`` keeps all P.
    buffer_size: static depth-buffer cells per axis.
    splats: static cells rasterized per footprint axis.
    footprint_scale: static scale of the footprint box.
    return_overflow: static; also return ``overflow``, [] bool, True when more
      tokens are occupied than ``max_occupied`` (under ``jit`` the excess
      ones were dropped).

  Returns:
    [N, P] bool visibility (and ``overflow`` with ``return_overflow``).
  """
  check_camera(cameras, 1)
  points = jnp.asarray(points)
  occupied = jnp.asarray(occupied)
  check_visibility_inputs(points, occupied, token_size)
  check_options(buffer_size, splats, footprint_scale, max_occupied, occupied)
  visible = _visible_tokens_batched(cameras, points, occupied, token_size,
                                    max_occupied=max_occupied, buffer_size=buffer_size,
                                    splats=splats, footprint_scale=footprint_scale)
  if return_overflow:
    return visible, buffer_overflow(occupied, max_occupied)
  return visible


def visible_tokens(camera: Camera, points, occupied, *, token_size,
                   max_occupied: int | None = None,
                   buffer_size: int = DEFAULT_BUFFER_SIZE,
                   splats: int = DEFAULT_SPLATS,
                   footprint_scale: float = DEFAULT_FOOTPRINT_SCALE) -> jax.Array:
  """Visibility of the tokens from one camera, or from N cameras at once.

  See the module docstring for the algorithm. With a batched camera (batch
  shape [N]) this is :func:`visible_tokens_batched`, with the same arguments.

  Returns:
    [P] bool for an unbatched camera ([N, P] for a batched one), True where
    the occupied token is the first one seen by at least one cell of the
    depth buffer.
  """
  if isinstance(camera, Camera) and len(camera.batch_shape) == 1:
    return visible_tokens_batched(camera, points, occupied, token_size=token_size,
                                  max_occupied=max_occupied, buffer_size=buffer_size,
                                  splats=splats, footprint_scale=footprint_scale)
  check_camera(camera, 0)
  points = jnp.asarray(points)
  occupied = jnp.asarray(occupied)
  check_visibility_inputs(points, occupied, token_size)
  check_options(buffer_size, splats, footprint_scale, max_occupied, occupied)
  batched = jax.tree_util.tree_map(lambda leaf: leaf[None], camera)
  return _visible_tokens_batched(batched, points, occupied, token_size,
                                 max_occupied=max_occupied, buffer_size=buffer_size,
                                 splats=splats, footprint_scale=footprint_scale)[0]


def check_options(buffer_size, splats, footprint_scale, max_occupied, occupied):
  """Checks the static visibility options (and max_occupied against a concrete count)."""
  _checks.check_static_int("buffer_size", buffer_size, minimum=1)
  _checks.check_static_int("splats", splats, minimum=1)
  if max_occupied is not None:
    _checks.check_static_int("max_occupied", max_occupied, minimum=1)
    if _checks.is_concrete(occupied):
      count = int(np.count_nonzero(np.asarray(occupied)))
      if count > max_occupied:
        raise ValueError(
            f"max_occupied={max_occupied} is smaller than the {count} occupied points")
  if not float(footprint_scale) > 0:
    raise ValueError(f"footprint_scale must be > 0, got {footprint_scale}")


def exposed_tokens(occupancy: jax.Array) -> jax.Array:
  """Occupied tokens with at least one empty face neighbour.

  A token whose six face neighbours are all occupied can never be the first
  cube hit by a ray from outside the object (the ray must cross a neighbour
  first), so dropping such interior tokens from ``occupied`` leaves the exact
  visibility unchanged and makes the depth buffer cheaper. Cells outside the
  grid count as empty.

  Args:
    occupancy: [..., T, T, T] bool token grid(s).

  Returns:
    [..., T, T, T] bool, the occupied tokens on the object's surface.
  """
  occupancy = jnp.asarray(occupancy)
  _checks.check_bool("occupancy", occupancy)
  if occupancy.ndim < 3:
    raise ValueError(f"occupancy must have shape [..., T, T, T], got {occupancy.shape}")
  batch = occupancy.ndim - 3
  padded = jnp.pad(occupancy, [(0, 0)] * batch + [(1, 1)] * 3)
  interior = occupancy
  for axis in range(batch, batch + 3):
    for shift in (0, 2):
      index = [slice(None)] * batch + [slice(1, -1)] * 3
      index[axis] = slice(shift, shift + occupancy.shape[axis])
      interior = interior & padded[tuple(index)]
  return occupancy & ~interior
