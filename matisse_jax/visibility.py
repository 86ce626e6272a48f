"""Token visibility: an exact ray test at the samples of a small depth buffer.

A token is an axis-aligned cube (one cell of the token grid). Ground truth is
the exact rendering of the occupied cubes, and of the static boxes (table,
walls, furniture) when given, with one ray per pixel centre: a token is
visible when its cube is the first thing hit by at least one pixel's ray.

The kernel ("sampled ray z-buffer") renders exactly that, on the samples of a
``buffer_size x buffer_size`` buffer laid over the image-space box of the
occupied tokens instead of every pixel:

1. Each occupied token in front of the camera gets the screen box of its
   cube (a conservative box of the perspective projection).
2. The buffer's cell size is chosen from these boxes: the largest box, or
   :data:`MEAN_SPANS` times the mean one if less, spans ``splats`` cells per
   axis; the buffer covers all boxes; a cell is never smaller than a pixel;
   and the size is rounded up to one of 8 steps per octave (piecewise
   constant in the pose). The buffer starts on a pixel corner, so with
   one-pixel cells its samples are the pixel centres of the exact rendering.
3. Every cell centre in a token's box is a sample, at most
   ``splats x splats`` per token (a wider box keeps its middle ones). The
   sample's pixel ray is intersected exactly with the token's cube (a slab test written in inverse depth, so
   it needs no division per sample): a sample that misses the cube is no
   sample of the token, one that hits it carries the true inverse depth at
   which the ray enters the cube. A ray that meets a static box first is
   occluded.
4. Each cell keeps the nearest entry (``scatter-max`` of inverse depth), and
   a token is visible when one of its samples is the nearest in its cell.

Several objects (``object_ids``; :func:`~matisse_jax.scene_gains` and the
planner pass them): each object gets its own buffer per camera, laid over its
own tokens' screen box and sized by its own footprints as in step 2, so a
small object beside a large one (a tabletop, a room) is sampled at its own
resolution. Each token's samples enter its own object's buffer (one flat
scatter over all buffers and cameras); a sample wins when it is the nearest
entry of its cell and no other object's buffer holds a nearer entry in the
cell that contains the sample's ray. That cross-object test reads the other
object's depth at its own cell centre, so it can err within one of that
object's cells of its silhouette; objects sit apart in depth, so the depth
compared there is the other object's. An object with no token in the image
(a padded one) has an empty buffer: it shows and hides nothing. Splatting
every token into every object's buffer instead was measured too (on three
tabletops about the same mean F1 and a lower worst view, about 1.4x slower;
docs/benchmarks.md).

With one-pixel cells this is the exact rendering. With coarser cells it is
the exact rendering at the cell centres, so the only error left is the
sampling: a token that shows less than a cell of itself can be missed.

The sliver pass (``slivers=True``, off by default) finds most of those: each
token face that looks at the camera casts the pixel ray nearest its centre's
projection, exactly against the token's cube; the ray is hidden when it
enters, nearer, the cube of a token that holds one of the four cells of the
buffer around it, a static box, or another object's nearest entry at the
ray. The cells' owners are taken without the static boxes, so a box only
ever hides. It can err where the token in front at the ray holds none of
those four cells (a front token that is itself a sliver); it costs about
4x the default per candidate on one object (docs/benchmarks.md).

``benchmarks/scoring.py`` measures F1 against the exact rendering on the
development sets (docs/benchmarks.md); a finer buffer (``splats``,
``buffer_size``) converges to it.

The cost is ``splats^2`` samples per occupied token, so by default the
occupied tokens are compacted first: interior tokens (all six face
neighbours occupied, never hit first) are dropped and the rest are padded to
a multiple of 64, when ``occupied`` is a concrete array. Under ``jit`` with a
traced ``occupied`` the count is not known, and the static bound is every
point ``P``; pass ``max_occupied`` (and :func:`exposed_tokens` as
``occupied``) there to make it cheaper.

The kernel is written for one camera and vmapped over the cameras; its depth
test has a batching rule that runs all cameras' buffers as one flat scatter.
"""

from __future__ import annotations

import functools
import typing

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
import numpy as np

from matisse_jax import _checks
from matisse_jax import deprecation
from matisse_jax.camera import Camera

DEFAULT_BUFFER_SIZE = 64
DEFAULT_SPLATS = 3
MAX_SPLATS = 8
SAMPLE_BUDGET = 2880  # samples per camera the default splats aims at (320 tokens x 3 x 3)
COMPACTION_MULTIPLE = 64
MEAN_SPANS = 1.5  # the cell size is set by at most this many times the mean footprint
TIE_TOLERANCE = 1e-6  # relative inverse-depth gap under which two entries tie
CELL_STEPS = 8  # the cell size is rounded up to one of CELL_STEPS steps per octave


class RaySamples(typing.NamedTuple):
  """One camera's samples of M tokens (the output of :func:`ray_samples`).

  Attributes:
    cell: [M, S*S] int32 buffer cell of each sample (``G * R * R`` for none).
    entry: [M, S*S] float32 inverse depth (1 / camera z) at which the
      sample's ray enters the token's cube; larger is nearer.
    hit: [M, S*S] bool, the sample lies in the token's footprint, its ray
      hits the cube and no static box is hit before it.
    u_range: ``(u_min, u_max)``, each [M], the token's screen box along u
      (unclipped; empty for tokens that take no part).
    v_range: the same along v.
    lookup: with G > 1 buffers, [M, S*S, G] int32 the cell of every buffer
      that holds the sample's ray (``G * R * R``, always empty, where that
      buffer does not reach it); ``None`` with one buffer (the sample's cell).
    origin: [G, 2] float32 pixel (u, v) of each buffer's first cell corner.
    cell_size: [G] float32 each buffer's cell edge in pixels.
    in_use: [G] bool, buffers with a token in the image.
    free_cell: with static boxes, ``cell`` as if there were none (the
      samples whose ray hits their cube); ``None`` without boxes.
    free_entry: with static boxes, ``entry`` as if there were none.
  """

  cell: jax.Array
  entry: jax.Array
  hit: jax.Array
  u_range: tuple
  v_range: tuple
  lookup: jax.Array | None = None
  origin: jax.Array | None = None
  cell_size: jax.Array | None = None
  in_use: jax.Array | None = None
  free_cell: jax.Array | None = None
  free_entry: jax.Array | None = None


def _slab_coefficients(low, high):
  """Per-slab coefficients of the inverse-depth interval of a ray inside it.

  A ray ``o + d / w`` (``d`` its direction scaled to camera depth 1, ``w``
  the inverse depth) lies in the slab ``[o_a + low, o_a + high]`` of one
  axis when ``low * w <= d_a <= high * w``. Each side bounds ``w`` from below
  or above by ``d_a`` times a constant that depends only on the signs of
  ``low`` and ``high``, so the per-sample test needs no division.

  Args:
    low: [...] the slab's lower plane minus the camera centre's coordinate.
    high: [...] the upper plane (``high > low``).

  Returns:
    ``(upper, lower_positive, lower_negative, inside)``: ``w <= d_a * upper``
    unless ``inside`` (the camera lies between the planes: no upper bound),
    and ``w >= d_a * lower_positive`` for ``d_a > 0`` (``lower_negative``
    for ``d_a <= 0``).
  """
  inverse_low = 1.0 / jnp.where(jnp.abs(low) < 1e-12, -1e-12, low)
  inverse_high = 1.0 / jnp.where(jnp.abs(high) < 1e-12, 1e-12, high)
  above = low > 0  # the slab lies on the positive side of the camera
  inside = (low <= 0) & (high >= 0)
  upper = jnp.where(above, inverse_low, inverse_high)
  lower_positive = jnp.where(above | inside, inverse_high, inverse_low)
  lower_negative = jnp.where(above, inverse_high, inverse_low)
  return upper, lower_positive, lower_negative, inside


def _narrow(entry, leave, direction, coefficients):
  """Intersects the interval ``[leave, entry]`` of inverse depths with one slab's."""
  upper, lower_positive, lower_negative, inside = coefficients
  entry = jnp.minimum(entry, jnp.where(inside, jnp.inf, direction * upper))
  leave = jnp.maximum(leave, direction * jnp.where(direction > 0, lower_positive, lower_negative))
  return entry, leave


def _round_up_to_ladder(x):
  """Rounds positive float32 ``x`` up to ``m * 2^e`` with ``m`` in {1, 9/8, ..., 15/8}.

  Integer operations on the float's bits: XLA fuses this per-camera scalar
  into every per-sample loop, where a log2/exp2 pair cost about a third of
  the kernel.
  """
  drop = 23 - int(np.log2(CELL_STEPS))  # mantissa bits below the ladder's steps
  bits = jax.lax.bitcast_convert_type(x.astype(jnp.float32), jnp.int32)
  bits = (bits + ((1 << drop) - 1)) & ~((1 << drop) - 1)
  return jax.lax.bitcast_convert_type(bits, jnp.float32)


def _ray_interval(direction, low, high):
  """Inverse-depth interval ``(entry, leave)`` of rays ``direction`` [...] in boxes.

  ``low``, ``high``: per axis, the box's planes minus the camera centre's
  coordinate (broadcasting against ``direction``). The ray meets the box in
  front of the camera when ``leave <= entry``; larger ``entry`` is nearer.
  """
  entry = jnp.full(jnp.shape(direction[0]), jnp.inf)
  leave = jnp.zeros(jnp.shape(direction[0]))
  for a in range(3):
    entry, leave = _narrow(entry, leave, direction[a], _slab_coefficients(low[a], high[a]))
  return entry, leave


def _buffer_cells(u, v, origin_u, origin_v, cell, usable, *, buffer_size: int, num_cells: int):
  """[..., G] int32 the cell of each of G buffers that holds pixel position (u, v) [...].

  ``origin_u``, ``origin_v``, ``cell``: [G] each buffer's first corner and
  cell edge; ``usable``: [..., G] bool. ``num_cells`` (always empty) where a
  buffer does not reach the position or ``usable`` is False.
  """
  col = jnp.floor((u[..., None] - origin_u) / cell)
  row = jnp.floor((v[..., None] - origin_v) / cell)
  inside = usable & (col >= 0) & (col < buffer_size) & (row >= 0) & (row < buffer_size)
  first = jnp.arange(cell.shape[0], dtype=jnp.float32) * (buffer_size * buffer_size)
  return jnp.where(inside, first + row * buffer_size + col, num_cells).astype(jnp.int32)


def ray_samples(camera: Camera, points: jax.Array, valid: jax.Array, half_extent: jax.Array,
                boxes: jax.Array | None = None, group: jax.Array | None = None, *,
                buffer_size: int, splats: int, num_groups: int = 1) -> RaySamples:
  """Samples the footprints of M tokens in one camera's G buffers (no checks).

  The building block of :func:`compact_visibility` and of the soft
  visibility of :mod:`matisse_jax.refine`. Buffer ``g`` is laid over the
  screen box of the tokens of group ``g`` (one object) at the resolution
  their footprints set, and each token is sampled in its own group's buffer;
  ``lookup`` names, for every sample, the cell of each other buffer that
  holds its ray, where the other groups' tokens may hide it. A group without
  a token in the image has an empty buffer.

  Args:
    camera: unbatched camera.
    points: [M, 3] token centres.
    valid: [M] bool, tokens that take part (occupied).
    half_extent: [M, 3] half edge lengths of each token's box.
    boxes: optional [K, 2, 3] static boxes (min, max corners) that occlude.
    group: optional [M] int32 group (object) of each token in ``[0, G)``;
      default: all in group 0.
    buffer_size: static R, buffer cells per axis.
    splats: static S, samples per axis of a footprint.
    num_groups: static G, the number of buffers.

  Returns:
    :class:`RaySamples`; ``cell`` indexes all G buffers at once (buffer ``g``
    owns cells ``g*R*R .. (g+1)*R*R - 1``; ``G*R*R`` is none).
  """
  # Written component by component: XLA:CPU runs tiny (size-3) dots and
  # reductions through a slow generic path, elementwise code vectorizes well.
  pose = camera.world_from_camera
  k = camera.intrinsics
  fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
  offset = [points[:, a] - pose[a, 3] for a in range(3)]
  half = [half_extent[:, a] for a in range(3)]
  x, y, depth = (offset[0] * pose[0, j] + offset[1] * pose[1, j] + offset[2] * pose[2, j]
                 for j in range(3))
  # The box's reach along each camera axis; a cube reaching behind the
  # camera's centre plane takes no part (valid candidates keep a distance).
  reach = [sum(half[a] * jnp.abs(pose[a, j]) for a in range(3)) for j in range(3)]
  nearest = depth - reach[2]
  in_front = valid & (nearest > 1e-6)
  inverse_near = 1.0 / jnp.where(in_front, nearest, 1.0)
  inverse_far = 1.0 / jnp.where(in_front, depth + reach[2], 1.0)

  def screen_range(center, extent, focal, principal):
    # x / z over the box [center +- extent] x [depth +- reach_z] (z > 0).
    low, high = center - extent, center + extent
    lowest = jnp.minimum(low * inverse_near, low * inverse_far)
    highest = jnp.maximum(high * inverse_near, high * inverse_far)
    return focal * lowest + principal, focal * highest + principal

  u_min, u_max = screen_range(x, reach[0], fx, cx)
  v_min, v_max = screen_range(y, reach[1], fy, cy)
  width, height = float(camera.width), float(camera.height)
  u_lo, u_hi = jnp.clip(u_min, 0.0, width), jnp.clip(u_max, 0.0, width)
  v_lo, v_hi = jnp.clip(v_min, 0.0, height), jnp.clip(v_max, 0.0, height)
  in_image = in_front & (u_hi > u_lo) & (v_hi > v_lo)

  big = jnp.float32(1e30)
  if group is None:
    group = jnp.zeros(in_image.shape, jnp.int32)
  member = in_image[:, None] & (group[:, None] == jnp.arange(num_groups, dtype=jnp.int32))
  in_use = jnp.any(member, axis=0)  # [G] groups with a token in the image
  group_min = lambda x: jnp.min(jnp.where(member, x[:, None], big), axis=0)  # pylint: disable=unnecessary-lambda-assignment
  group_max = lambda x: jnp.max(jnp.where(member, x[:, None], -big), axis=0)  # pylint: disable=unnecessary-lambda-assignment
  # Each buffer starts on a pixel corner, so that with one-pixel cells its
  # cell centres are exactly the pixel centres of the exact rendering.
  origin_u = jnp.where(in_use, jnp.floor(group_min(u_lo)), 0.0)
  origin_v = jnp.where(in_use, jnp.floor(group_min(v_lo)), 0.0)
  extent_u = jnp.where(in_use, group_max(u_hi) - origin_u, 0.0)
  extent_v = jnp.where(in_use, group_max(v_hi) - origin_v, 0.0)
  # The cell is sized by the group's largest footprint, but at most
  # MEAN_SPANS times its mean one: a few near tokens would otherwise coarsen
  # the whole buffer; they keep their middle S x S cells.
  span = jnp.where(in_image, jnp.maximum(u_hi - u_lo, v_hi - v_lo), 0.0)
  mean_span = (jnp.sum(jnp.where(member, span[:, None], 0.0), axis=0)
               / jnp.maximum(jnp.sum(member, axis=0), 1))
  sized_by = jnp.minimum(jnp.maximum(group_max(span), 0.0), MEAN_SPANS * mean_span)
  # The small factor keeps the last cell centre inside the buffer.
  cell = jnp.maximum(jnp.maximum(sized_by / splats, 1.0),
                     jnp.maximum(extent_u, extent_v) * (1.0001 / buffer_size))
  # Rounded up to a ladder of 8 steps per octave: piecewise constant in the
  # pose, so the soft visibility of refine is smooth between the steps (its
  # gradient is exact there), and one-pixel cells stay exact.
  cell = _round_up_to_ladder(cell)  # [G]

  # Each token is sampled in its own group's buffer only.
  own = lambda a: a[group] if num_groups > 1 else a[0]  # pylint: disable=unnecessary-lambda-assignment
  own_cell, own_u, own_v = own(cell), own(origin_u), own(origin_v)

  def covered_cells(low, high, origin):
    """First cell [M] and the count [M] (at most S) of cell centres in [low, high].

    A footprint wider than S cells keeps the S middle ones.
    """
    first = jnp.ceil((low - origin) / own_cell - 0.5)
    count = jnp.floor((high - origin) / own_cell - 0.5) - first + 1.0
    first = first + jnp.floor(jnp.maximum(count - splats, 0.0) / 2.0)
    return first, jnp.where(in_image, jnp.clip(count, 0.0, splats), 0.0)

  col_first, col_count = covered_cells(u_lo, u_hi, own_u)
  row_first, row_count = covered_cells(v_lo, v_hi, own_v)

  # The ray through the centre of cell (col, row), scaled to camera depth 1,
  # is affine in (col, row): corner + col * step_u + row * step_v.
  corner_u = (own_u + 0.5 * own_cell - cx) / fx
  corner_v = (own_v + 0.5 * own_cell - cy) / fy
  corner = [pose[a, 2] + pose[a, 0] * corner_u + pose[a, 1] * corner_v for a in range(3)]
  step_u = [pose[a, 0] * (own_cell / fx) for a in range(3)]
  step_v = [pose[a, 1] * (own_cell / fy) for a in range(3)]

  column = lambda a: a[:, None] if jnp.ndim(a) else a  # pylint: disable=unnecessary-lambda-assignment
  j = jnp.arange(splats * splats, dtype=jnp.int32)
  j_col = (j % splats).astype(jnp.float32)[None]
  j_row = (j // splats).astype(jnp.float32)[None]
  sample_col = column(col_first) + j_col  # [M, S*S]
  sample_row = column(row_first) + j_row
  direction = [column(corner[a] + step_u[a] * col_first + step_v[a] * row_first)
               + column(step_u[a]) * j_col + column(step_v[a]) * j_row for a in range(3)]
  entry, leave = _ray_interval(direction, [column(offset[a] - half[a]) for a in range(3)],
                               [column(offset[a] + half[a]) for a in range(3)])
  hit = (j_col < column(col_count)) & (j_row < column(row_count)) & (leave <= entry)
  cube_hit = hit
  if boxes is not None:
    for b in range(boxes.shape[0]):
      box_entry, box_leave = _ray_interval(
          direction, [boxes[b, 0, a] - pose[a, 3] for a in range(3)],
          [boxes[b, 1, a] - pose[a, 3] for a in range(3)])
      # The ray meets the box (in front of the camera) before the token.
      hit = hit & ~((box_leave <= box_entry) & (box_entry > entry))
  cells_per_buffer = buffer_size * buffer_size
  num_cells = num_groups * cells_per_buffer
  cell_index = sample_row * buffer_size + sample_col
  if num_groups > 1:
    cell_index = cell_index + column(group * cells_per_buffer).astype(jnp.float32)
  free_cell = free_entry = None
  if boxes is not None:
    free_cell = jnp.where(cube_hit, cell_index, num_cells).astype(jnp.int32)
    free_entry = jnp.where(cube_hit, entry, 0.0)
  cell_index = jnp.where(hit, cell_index, num_cells).astype(jnp.int32)
  entry = jnp.where(hit, entry, 0.0)
  lookup = None
  if num_groups > 1:
    # The other buffers' cells that hold the sample's ray: there the other
    # objects' nearest entries (at their own cells' centres) may hide it.
    u = column(own_u) + (sample_col + 0.5) * column(own_cell)
    v = column(own_v) + (sample_row + 0.5) * column(own_cell)
    lookup = _buffer_cells(u, v, origin_u, origin_v, cell, in_use & hit[..., None],
                           buffer_size=buffer_size, num_cells=num_cells)  # [M, S*S, G]
    # Its own buffer: exactly the sample's cell.
    lookup = jnp.where(group[:, None, None] == jnp.arange(num_groups), cell_index[..., None],
                       lookup)
  return RaySamples(cell=cell_index, entry=entry, hit=hit, u_range=(u_min, u_max),
                    v_range=(v_min, v_max), lookup=lookup,
                    origin=jnp.stack([origin_u, origin_v], axis=-1), cell_size=cell,
                    in_use=in_use, free_cell=free_cell, free_entry=free_entry)


def _buffer_winners(cell, entry, hit, lookup, owner_samples=None, *, num_cells):
  """[B, M] bool: which tokens hold the nearest entry of one of their cells, for B buffers.

  One flat scatter-max over all B buffers: XLA's CPU scatter is several times
  faster on a flat index than on a batched one. Ties (two cubes entered at
  the same depth, to a relative :data:`TIE_TOLERANCE`) count for both tokens.
  With ``lookup`` ([B, M, S*S, G], several buffers per camera) a sample must
  also be at least as near as every other buffer's entry at its ray.

  With ``owner_samples``, ``(cell, entry)`` [B, M, S*S] (the sliver pass's
  samples, static boxes ignored), also returns each cell's nearest entry and
  owner (:func:`_owner_scatters`) of those samples: ``(visible, buffer,
  owner)``.
  """
  batch = cell.shape[0]
  stride = num_cells + 1  # the last cell of each buffer absorbs the samples that missed
  offset = jnp.arange(batch, dtype=jnp.int32) * stride
  index = cell + offset.reshape(batch, 1, 1)
  look = None if lookup is None else lookup + offset.reshape(batch, 1, 1, 1)

  def depth_test(index, look, entry, hit, owner_samples):
    buffer = jnp.zeros(batch * stride, entry.dtype)
    buffer = buffer.at[index.reshape(-1)].max(entry.reshape(-1), mode="promise_in_bounds")
    front = buffer[index] if look is None else jnp.max(buffer[look], axis=-1)
    # Within a relative 1e-6: two cubes entered at the same point (a shared
    # face seen edge-on) both win, whatever the rounding of their entries.
    wins = hit & (entry >= front * (1.0 - TIE_TOLERANCE))
    # An int8 max is reduced in its own kernel; a boolean `any` over the few
    # samples got fused into its consumers and redone for every output.
    visible = jnp.max(wins.astype(jnp.int8), axis=-1) > 0
    if owner_samples is None:
      return visible
    return (visible,) + _owner_scatters(*owner_samples, num_cells=num_cells)

  def negated(*args):
    out = depth_test(*args)
    return ~out if owner_samples is None else (~out[0],) + out[1:]

  # Through a data-dependent branch: XLA:CPU materializes the operands of a
  # conditional, instead of fusing the per-sample arithmetic into the serial
  # loop of the scatter (which made the whole kernel about 2x slower).
  return jax.lax.cond(index[0, 0, 0] >= 0, depth_test, negated, index, look, entry, hit,
                      owner_samples)


def _owner_scatters(cell, entry, *, num_cells: int):
  """Each cell's nearest entry and a token that holds it, for B cameras.

  Args:
    cell: [B, M, S*S] int32 buffer cell of each sample (``num_cells``: none).
    entry: [B, M, S*S] its inverse depth (0 for none).

  Returns:
    ``(buffer, owner)``: [B, C + 1] the nearest inverse depth of each cell of
    all buffers (the last entry absorbs the samples that missed) and
    [B, C + 1] int32 the highest slot among the tokens whose sample holds it
    (-1: none). Each buffer is tested on its own: the other objects play no
    part here.
  """
  batch, num_tokens = cell.shape[:2]
  stride = num_cells + 1
  index = cell + (jnp.arange(batch, dtype=jnp.int32) * stride).reshape(batch, 1, 1)
  buffer = jnp.zeros(batch * stride, entry.dtype).at[index.reshape(-1)].max(
      entry.reshape(-1), mode="promise_in_bounds")
  wins = (cell < num_cells) & (entry >= buffer[index] * (1.0 - TIE_TOLERANCE))
  slot = jnp.broadcast_to(jnp.arange(num_tokens, dtype=jnp.int32)[None, :, None], wins.shape)
  none = (jnp.arange(batch, dtype=jnp.int32) * stride + num_cells).reshape(batch, 1, 1)
  owner = jnp.full(batch * stride, -1, jnp.int32).at[
      jnp.where(wins, index, none).reshape(-1)].max(slot.reshape(-1), mode="promise_in_bounds")
  owner = owner.reshape(batch, stride).at[:, num_cells].set(-1)
  return buffer.reshape(batch, stride), owner


@functools.lru_cache(maxsize=None)
def _depth_test(num_cells: int, grouped: bool, owners: bool = False):
  """The one-camera depth test [M, S*S] -> [M], with a flat batching rule.

  ``owners``: the function takes the sliver pass's ``(owner_cell,
  owner_entry)`` too and returns ``(visible, buffer, owner)``
  (:func:`_buffer_winners`).
  """

  def unbatched(cell, entry, hit, lookup, *owner_samples):
    out = _buffer_winners(cell[None], entry[None], hit[None], lookup[None] if grouped else None,
                          tuple(x[None] for x in owner_samples) if owners else None,
                          num_cells=num_cells)
    return tuple(x[0] for x in out) if owners else out[0]

  depth_test = jax.custom_batching.custom_vmap(unbatched)

  @depth_test.def_vmap
  def _batched(axis_size, in_batched, *args):
    args = [x if batched else jnp.broadcast_to(x, (axis_size,) + x.shape)
            for x, batched in zip(args, in_batched)]
    cell, entry, hit, lookup = args[:4]
    out = _buffer_winners(cell, entry, hit, lookup if grouped else None,
                          tuple(args[4:]) if owners else None, num_cells=num_cells)
    return out, ((True,) * 3 if owners else True)

  return depth_test


def _face_visibility(camera: Camera, points, valid, half_extent, boxes, group,
                     samples: RaySamples, buffer, owner, *, buffer_size: int,
                     num_groups: int) -> jax.Array:
  """[M] bool tokens seen by a pixel ray near the centre of one of their faces.

  The sliver pass of :func:`token_visibility`. Each token face that looks at
  the camera gets one ray: the pixel centre nearest the projection of the
  face's centre, so a face that shows as a strip thinner than a cell still
  gets a sample where the exact rendering has one. The ray is cast exactly
  against the token's cube, and it is hidden when it enters, nearer, the
  cube of a token that owns one of the four cells of the token's buffer
  around it (:func:`_owner_scatters`: the tokens in front there), a static
  box, or, with several buffers, the nearest entry of another buffer's cell
  that holds the ray. ``buffer`` and ``owner`` ignore the static boxes, which
  are cast exactly on the ray instead: a box only ever hides.
  """
  pose = camera.world_from_camera
  k = camera.intrinsics
  fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
  num_tokens = points.shape[0]
  cells_per_buffer = buffer_size * buffer_size
  num_cells = num_groups * cells_per_buffer
  centre = [points[:, a] - pose[a, 3] for a in range(3)]  # [M] token centre from the camera
  half = [half_extent[:, a] for a in range(3)]
  own = (lambda a: a[group]) if num_groups > 1 else (lambda a: a[0])  # pylint: disable=unnecessary-lambda-assignment
  origin_u, origin_v = own(samples.origin[:, 0]), own(samples.origin[:, 1])  # [M]
  cell_size = own(samples.cell_size)
  # Every token's cube, (low, high) per axis from the camera, gathered by slot.
  cubes = jnp.stack([c - h for c, h in zip(centre, half)] + [c + h for c, h in zip(centre, half)],
                    axis=-1)  # [M, 6]
  slots = jnp.arange(num_tokens, dtype=jnp.int32)
  visible = jnp.zeros(num_tokens, bool)
  for a in range(3):
    # The face of axis a towards the camera (none when the camera lies in its slab).
    facing = valid & (jnp.abs(centre[a]) > half[a])
    face = [centre[b] for b in range(3)]
    face[a] = centre[a] - jnp.sign(centre[a]) * half[a]
    x, y, depth = (face[0] * pose[0, j] + face[1] * pose[1, j] + face[2] * pose[2, j]
                   for j in range(3))
    in_front = facing & (depth > 1e-6)
    safe_depth = jnp.where(in_front, depth, 1.0)
    u = jnp.floor(fx * x / safe_depth + cx) + 0.5
    v = jnp.floor(fy * y / safe_depth + cy) + 0.5
    in_image = in_front & (u > 0.0) & (u < camera.width) & (v > 0.0) & (v < camera.height)
    ray_u, ray_v = (u - cx) / fx, (v - cy) / fy
    direction = [pose[b, 2] + pose[b, 0] * ray_u + pose[b, 1] * ray_v for b in range(3)]
    entry, leave = _ray_interval(direction, [cubes[:, b] for b in range(3)],
                                 [cubes[:, 3 + b] for b in range(3)])
    seen = in_image & (leave <= entry)
    # The owners of the 2 x 2 cells of the own buffer around the ray.
    col = jnp.floor((u - origin_u) / cell_size - 0.5)
    row = jnp.floor((v - origin_v) / cell_size - 0.5)
    first = (group * cells_per_buffer) if num_groups > 1 else 0
    near = []
    for dc, dr in ((0, 0), (1, 0), (0, 1), (1, 1)):
      c, r = col + dc, row + dr
      inside = (c >= 0) & (c < buffer_size) & (r >= 0) & (r < buffer_size)
      near.append(jnp.where(inside, first + (r * buffer_size + c).astype(jnp.int32), num_cells))
    front = owner[jnp.stack(near, axis=-1)]  # [M, 4]
    front_cube = cubes[jnp.maximum(front, 0)]  # [M, 4, 6]
    column = lambda x: x[:, None]  # pylint: disable=unnecessary-lambda-assignment
    front_entry, front_leave = _ray_interval(
        [column(d) for d in direction], [front_cube[..., b] for b in range(3)],
        [front_cube[..., 3 + b] for b in range(3)])
    hidden = jnp.any((front >= 0) & (front != column(slots)) & (front_leave <= front_entry)
                     & (front_entry > column(entry) * (1.0 + TIE_TOLERANCE)), axis=-1)
    if boxes is not None:
      for b in range(boxes.shape[0]):
        box_entry, box_leave = _ray_interval(
            direction, [boxes[b, 0, i] - pose[i, 3] for i in range(3)],
            [boxes[b, 1, i] - pose[i, 3] for i in range(3)])
        hidden = hidden | ((box_leave <= box_entry) & (box_entry > entry))
    if num_groups > 1:
      # The other buffers' nearest entries at the ray (their cell centres).
      other = _buffer_cells(u, v, samples.origin[:, 0], samples.origin[:, 1], samples.cell_size,
                            samples.in_use & (column(group) != jnp.arange(num_groups)),
                            buffer_size=buffer_size, num_cells=num_cells)  # [M, G]
      hidden = hidden | jnp.any(column(entry) < buffer[other] * (1.0 - TIE_TOLERANCE), axis=-1)
    visible = visible | (seen & ~hidden)
  return visible


def token_visibility(camera: Camera, points, valid, half_extent, boxes=None, group=None, *,
                     buffer_size: int, splats: int, num_groups: int = 1,
                     slivers: bool = False) -> jax.Array:
  """[M] bool visibility of M tokens from one camera (no checks; vmap it over cameras).

  ``group`` [M] and the static ``num_groups``: one buffer per group
  (:func:`ray_samples`); a token is visible when one of its samples in any
  buffer is the nearest entry of its cell. ``slivers`` (static) adds the
  face-centre rays of :func:`_face_visibility`.
  """
  samples = ray_samples(camera, points, valid, half_extent, boxes, group,
                        buffer_size=buffer_size, splats=splats, num_groups=num_groups)
  num_cells = num_groups * buffer_size * buffer_size
  # Visibility is piecewise constant in the pose: no gradient flows through it.
  entry = jax.lax.stop_gradient(samples.entry)
  lookup = samples.cell if samples.lookup is None else samples.lookup
  depth_test = _depth_test(num_cells, samples.lookup is not None, slivers)
  if not slivers:
    return depth_test(samples.cell, entry, samples.hit, lookup)
  free = samples.free_cell is not None
  visible, buffer, owner = depth_test(
      samples.cell, entry, samples.hit, lookup, samples.free_cell if free else samples.cell,
      jax.lax.stop_gradient(samples.free_entry) if free else entry)
  return visible | _face_visibility(camera, points, valid, half_extent, boxes, group, samples,
                                    buffer, owner, buffer_size=buffer_size,
                                    num_groups=num_groups)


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


def check_object_ids(object_ids, num_points: int):
  """Checks optional concrete object ids [P] in ``[0, O)``; returns ``(ids int32 or None, O)``."""
  if object_ids is None:
    return None, 1
  if not _checks.is_concrete(object_ids):
    raise ValueError("object_ids must be concrete (a NumPy array): the number of objects sets "
                     "the number of depth buffers, a static size")
  ids = np.asarray(object_ids)
  if ids.shape != (num_points,) or not np.issubdtype(ids.dtype, np.integer):
    raise ValueError(f"object_ids must be integers of shape ({num_points},), got {ids.dtype} "
                     f"{ids.shape}")
  if ids.size and ids.min() < 0:
    raise ValueError(f"object_ids must be >= 0, got {ids.min()}")
  return jnp.asarray(ids, jnp.int32), int(ids.max()) + 1 if ids.size else 1


def object_blocks(num_objects: int, num_tokens: int) -> jax.Array:
  """[O * Q] int32 object of each token of O objects of Q tokens laid out object by object."""
  return jnp.repeat(jnp.arange(num_objects, dtype=jnp.int32), num_tokens)


def check_occluder_boxes(occluder_boxes):
  """Checks optional static boxes [K, 2, 3] (min, max corners); returns them float32 or None."""
  if occluder_boxes is None:
    return None
  boxes = jnp.asarray(occluder_boxes)
  _checks.check_shape("occluder_boxes", boxes, ("K", 2, 3))
  _checks.check_floating("occluder_boxes", boxes)
  _checks.check_finite("occluder_boxes", boxes)
  if _checks.is_concrete(occluder_boxes) and np.any(
      np.diff(np.asarray(occluder_boxes, np.float64), axis=-2) < 0):
    raise ValueError("occluder_boxes must hold (min, max) corners with max >= min on every axis")
  return boxes.astype(jnp.float32) if boxes.shape[0] else None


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


def lattice_exposed(points, occupied, token_size) -> np.ndarray:
  """[P] bool: occupied points that are not interior cells of a token lattice (NumPy).

  A point is interior when the six points one token edge away along each
  axis exist, are occupied and have its token size: its cube is then never
  the first one hit. Points on no shared lattice keep all their faces. Needs
  concrete inputs; the default compaction of :func:`visible_tokens` uses it.
  """
  points = np.asarray(points, np.float64)
  occupied = np.asarray(occupied, bool)
  size = np.broadcast_to(np.asarray(token_size, np.float64), occupied.shape)
  index = np.flatnonzero(occupied)
  if index.size == 0:
    return occupied.copy()
  # Lattice coordinates in thousandths of a token edge: points of one lattice
  # (one object's grid) share the remainder modulo 1000 and differ by
  # multiples of 1000 between face neighbours.
  scaled = np.round(points[index] / size[index, None] * 1000.0).astype(np.int64)
  cell, remainder = scaled // 1000, scaled % 1000
  size_key = np.round(size[index] * 1e6).astype(np.int64)
  _, lattice = np.unique(np.column_stack([size_key, remainder]), axis=0, return_inverse=True)
  cell -= cell.min(axis=0) - 1
  span = cell.max(axis=0) + 2

  def encode(c):
    return ((lattice.reshape(-1) * span[0] + c[:, 0]) * span[1] + c[:, 1]) * span[2] + c[:, 2]

  keys = np.sort(encode(cell))
  interior = np.ones(index.size, bool)
  for axis in range(3):
    for step in (-1, 1):
      neighbour = cell.copy()
      neighbour[:, axis] += step
      interior &= np.isin(encode(neighbour), keys)
  exposed = occupied.copy()
  exposed[index[interior]] = False
  return exposed


def occluding_boxes(boxes, positions, points, token_size) -> np.ndarray:
  """The static boxes that can hide a token from one of the positions (NumPy).

  A box hides part of a token only where it meets a segment from a camera
  centre to the token's cube, which lies in the axis-aligned bounding box of
  all camera centres and all token cubes; a box clear of that bounding box
  hides nothing and is dropped. In a room, for example, the floor, the
  ceiling and the walls never come between a camera inside and an object
  inside, and dropping them makes every sample's box test cheaper.

  Args:
    boxes: [K, 2, 3] (min, max) corners.
    positions: [N, 3] camera centres (the candidates).
    points: [P, 3] token centres (every token that may become occupied).
    token_size: token edge, a scalar or [P].

  Returns:
    [K', 2, 3] float32, the boxes that intersect (or touch) the bounding box.
  """
  boxes = np.asarray(boxes, np.float64).reshape(-1, 2, 3)
  positions = np.asarray(positions, np.float64).reshape(-1, 3)
  points = np.asarray(points, np.float64).reshape(-1, 3)
  half = 0.5 * np.broadcast_to(np.asarray(token_size, np.float64).reshape(-1), (len(points),))
  low = np.minimum(positions.min(axis=0), (points - half[:, None]).min(axis=0))
  high = np.maximum(positions.max(axis=0), (points + half[:, None]).max(axis=0))
  keep = np.all((boxes[:, 0] <= high) & (boxes[:, 1] >= low), axis=1)
  return boxes[keep].astype(np.float32)


def default_compaction(points, occupied, token_size, max_occupied):
  """The default compaction: ``(occupied, bound)`` for the depth buffer.

  With an explicit ``max_occupied`` nothing changes. Otherwise, on concrete
  inputs, interior lattice tokens are dropped (exact) and the bound is the
  count rounded up to a multiple of :data:`COMPACTION_MULTIPLE`; on traced
  inputs the bound is every point.
  """
  if max_occupied is not None:
    return jnp.asarray(occupied), max_occupied
  if not _checks.is_concrete(points, occupied, token_size):
    return jnp.asarray(occupied), None
  exposed = lattice_exposed(np.asarray(points), np.asarray(occupied), np.asarray(token_size))
  count = int(np.count_nonzero(exposed))
  bound = max(COMPACTION_MULTIPLE, -(-count // COMPACTION_MULTIPLE) * COMPACTION_MULTIPLE)
  return jnp.asarray(exposed), min(bound, int(occupied.shape[0]))


def _compact_tokens(points, occupied, token_size, max_occupied, object_ids=None):
  """The occupied tokens compacted to M slots (no checks).

  Returns:
    ``(index, mask, centers, half_extent, group)``: [M] int32 point index of
    each slot (``P`` for unused slots), [M] bool used slots, [M, 3] float32
    slot centres, [M, 3] half edges and [M] int32 object of each slot (None
    without ``object_ids``).
  """
  num_points = points.shape[0]
  half = 0.5 * jnp.broadcast_to(jnp.asarray(token_size, jnp.float32), (num_points,))
  index, mask = compact_indices(occupied, max_occupied)
  gather = jnp.minimum(index, num_points - 1)
  centers = jnp.asarray(points)[gather].astype(jnp.float32)
  half_extent = jnp.broadcast_to(half[gather][:, None], (index.shape[0], 3))
  group = None if object_ids is None else jnp.asarray(object_ids, jnp.int32)[gather]
  return index, mask, centers, half_extent, group


def compact_visibility(cameras: Camera, points, occupied, token_size, occluder_boxes=None,
                       object_ids=None, *, max_occupied, buffer_size, splats,
                       num_objects: int = 1, slivers: bool = False):
  """Visibility of the occupied tokens only, in compacted order (no checks).

  The building block of :func:`visible_tokens_batched` for consumers that
  reduce over tokens right away (the scene gain): they avoid the [N, P]
  expansion. ``object_ids`` [P] int32 in ``[0, num_objects)`` (static
  count): one buffer per object; ``None``: one buffer for all. ``slivers``:
  see :func:`visible_tokens_batched`.

  Returns:
    ``(index, visible)``: [M] int32 point index of each compact slot (``P``
    for unused slots) and [N, M] bool visibility of the slots.
  """
  index, mask, centers, half_extent, group = _compact_tokens(points, occupied, token_size,
                                                             max_occupied, object_ids)
  kernel = functools.partial(token_visibility, buffer_size=buffer_size, splats=splats,
                             num_groups=num_objects if object_ids is not None else 1,
                             slivers=slivers)
  visible = jax.vmap(kernel, in_axes=(0, None, None, None, None, None))(
      cameras, centers, mask, half_extent, occluder_boxes, group)
  return index, visible


def _visible_tokens(camera, points, occupied, token_size, occluder_boxes, object_ids=None, *,
                    max_occupied, buffer_size, splats, num_objects=1, slivers=False):
  """[P] bool visibility from one camera (no checks); vmap it over cameras."""
  index, mask, centers, half_extent, group = _compact_tokens(points, occupied, token_size,
                                                             max_occupied, object_ids)
  compact_visible = token_visibility(camera, centers, mask, half_extent, occluder_boxes, group,
                                     buffer_size=buffer_size, splats=splats,
                                     num_groups=num_objects if object_ids is not None else 1,
                                     slivers=slivers)
  # Back to [P] by a gather: point p reads its compact slot, or a False slot.
  slot = jnp.cumsum(occupied) - 1
  slot = jnp.where(occupied & (slot < index.shape[0]), slot, index.shape[0])
  return jnp.concatenate([compact_visible, jnp.zeros(1, bool)])[slot]


_STATIC_OPTIONS = ("max_occupied", "buffer_size", "splats", "num_objects", "slivers")
_visible_tokens_one = jax.jit(_visible_tokens, static_argnames=_STATIC_OPTIONS)


@functools.partial(jax.jit, static_argnames=_STATIC_OPTIONS)
def _visible_tokens_batched(cameras, points, occupied, token_size, occluder_boxes, object_ids,
                            **options):
  one_camera = functools.partial(_visible_tokens, **options)
  return jax.vmap(one_camera, in_axes=(0, None, None, None, None, None))(
      cameras, points, occupied, token_size, occluder_boxes, object_ids)


def _checked_inputs(points, occupied, token_size, occluder_boxes, max_occupied, buffer_size,
                    splats, slivers=False):
  """The public calls' boundary: checks, default compaction and splats.

  Returns:
    ``(points, in_buffer, boxes, bound, splats)``: the jnp points, the
    tokens that enter the buffer, the checked boxes (or None), the static
    bound and the resolved splats.
  """
  checked_points, checked_occupied = jnp.asarray(points), jnp.asarray(occupied)
  check_visibility_inputs(checked_points, checked_occupied, token_size)
  check_options(buffer_size, splats, max_occupied, checked_occupied, slivers)
  boxes = check_occluder_boxes(occluder_boxes)
  # The compaction reads the inputs as given: a NumPy array closed over by a
  # jitted function is concrete, its jnp conversion inside the trace is not.
  in_buffer, bound = default_compaction(points, occupied, token_size, max_occupied)
  splats = resolve_splats(splats, bound or checked_points.shape[0])
  return checked_points, in_buffer, boxes, bound, splats


def warn_footprint_scale(footprint_scale):
  if footprint_scale is not None:
    deprecation.warn("footprint_scale", "ignored, the footprints are exact ray tests now",
                     stacklevel=3)


def visible_tokens_batched(cameras: Camera, points: ArrayLike, occupied: ArrayLike, *,
                           token_size: ArrayLike, occluder_boxes: ArrayLike | None = None,
                           object_ids: ArrayLike | None = None, max_occupied: int | None = None,
                           buffer_size: int = DEFAULT_BUFFER_SIZE, splats: int | None = None,
                           slivers: bool = False, footprint_scale: float | None = None,
                           return_overflow: bool = False
                           ) -> jax.Array | tuple[jax.Array, jax.Array]:
  """Visibility of the tokens from N cameras at once.

  The occupied tokens are compacted once and the one-camera kernel is vmapped
  over the cameras. With ``object_ids`` each object gets its own depth buffer
  per camera, laid over its own screen box at the resolution of its own
  footprints; a sample counts only when no other object's buffer holds a
  nearer entry in the cell its ray crosses, so objects occlude each other;
  without, all points share one buffer. The static boxes occlude them all.

  Args:
    cameras: a :class:`Camera` with batch shape [N].
    points: [P, 3] token centres (one or several objects).
    occupied: [P] bool; only occupied tokens are visible or occlude.
    token_size: edge length of a token cube, a scalar or [P].
    occluder_boxes: optional [K, 2, 3] (min, max) corners of static boxes
      (table top, walls, furniture): they hide what lies behind them and are
      never reported. ``None`` (default) or K = 0: nothing static.
    object_ids: optional [P] int, the object of each point (concrete, in
      ``[0, O)``): one buffer per object, O buffers in all (an object without
      a token in the image costs its samples but sees nothing). Several
      objects should pass it (:func:`~matisse_jax.scene_gains` and the
      planner do); ``None`` (default): one buffer for all points.
    max_occupied: static bound on the number of occupied tokens. Default: on
      concrete inputs the interior tokens are dropped and the bound is the
      count of the rest rounded up to a multiple of 64; under ``jit`` with a
      traced ``occupied`` it is P. An explicit bound must be at least the
      true count (checked on concrete inputs; under ``jit`` the excess tokens
      are dropped).
    buffer_size: static buffer cells per axis.
    splats: static samples per footprint axis; default
      :func:`resolve_splats` of the compacted count (3 for 256 or more
      tokens, up to 8 for few).
    slivers: static; also cast one pixel ray near the centre of every token
      face that looks at the camera, so that a face seen as a strip thinner
      than a cell is found (``_face_visibility``; about 4x the time, see
      docs/benchmarks.md). Default ``False``.
    footprint_scale: deprecated, ignored.
    return_overflow: static; also return ``overflow``, [] bool, True when more
      tokens are occupied than ``max_occupied`` (under ``jit`` the excess
      ones were dropped).

  Returns:
    [N, P] bool visibility (and ``overflow`` with ``return_overflow``).
  """
  warn_footprint_scale(footprint_scale)
  check_camera(cameras, 1)
  points, in_buffer, boxes, bound, splats = _checked_inputs(
      points, occupied, token_size, occluder_boxes, max_occupied, buffer_size, splats, slivers)
  ids, num_objects = check_object_ids(object_ids, points.shape[0])
  visible = _visible_tokens_batched(cameras, points, in_buffer, token_size, boxes, ids,
                                    max_occupied=bound, buffer_size=buffer_size, splats=splats,
                                    num_objects=num_objects, slivers=slivers)
  if return_overflow:
    return visible, buffer_overflow(occupied, max_occupied)
  return visible


def visible_tokens(camera: Camera, points: ArrayLike, occupied: ArrayLike, *, token_size: ArrayLike,
                   occluder_boxes: ArrayLike | None = None, object_ids: ArrayLike | None = None,
                   max_occupied: int | None = None, buffer_size: int = DEFAULT_BUFFER_SIZE,
                   splats: int | None = None, slivers: bool = False,
                   footprint_scale: float | None = None) -> jax.Array:
  """Visibility of the tokens from one camera, or from N cameras at once.

  See the module docstring for the algorithm. With a batched camera (batch
  shape [N]) this is :func:`visible_tokens_batched`, with the same arguments;
  an unbatched camera may be vmapped.

  Returns:
    [P] bool for an unbatched camera ([N, P] for a batched one), True where
    the occupied token is the first thing hit by the ray of at least one
    buffer sample.
  """
  if isinstance(camera, Camera) and len(camera.batch_shape) == 1:
    warn_footprint_scale(footprint_scale)
    return visible_tokens_batched(camera, points, occupied, token_size=token_size,
                                  occluder_boxes=occluder_boxes, object_ids=object_ids,
                                  max_occupied=max_occupied, buffer_size=buffer_size,
                                  splats=splats, slivers=slivers)
  warn_footprint_scale(footprint_scale)
  check_camera(camera, 0)
  points, in_buffer, boxes, bound, splats = _checked_inputs(
      points, occupied, token_size, occluder_boxes, max_occupied, buffer_size, splats, slivers)
  ids, num_objects = check_object_ids(object_ids, points.shape[0])
  return _visible_tokens_one(camera, points, in_buffer, token_size, boxes, ids,
                             max_occupied=bound, buffer_size=buffer_size, splats=splats,
                             num_objects=num_objects, slivers=slivers)


def resolve_splats(splats: int | None, num_tokens: int) -> int:
  """The samples per footprint axis: ``splats``, or by default from the sample budget.

  The default spends about :data:`SAMPLE_BUDGET` samples per camera on the M
  compacted tokens: ``splats = floor(sqrt(budget / M))``, at least
  :data:`DEFAULT_SPLATS` and at most :data:`MAX_SPLATS`. Few tokens (a small
  scene) are therefore sampled finer at no extra cost.
  """
  if splats is not None:
    return splats
  return int(min(MAX_SPLATS, max(DEFAULT_SPLATS, np.sqrt(SAMPLE_BUDGET / max(num_tokens, 1)))))


def check_options(buffer_size, splats, max_occupied, occupied, slivers=False):
  """Checks the static visibility options (and max_occupied against a concrete count)."""
  _checks.check_static_int("buffer_size", buffer_size, minimum=1)
  _checks.check_type("slivers", slivers, bool)
  if splats is not None:
    _checks.check_static_int("splats", splats, minimum=1)
  if max_occupied is not None:
    _checks.check_static_int("max_occupied", max_occupied, minimum=1)
    if _checks.is_concrete(occupied):
      count = int(np.count_nonzero(np.asarray(occupied)))
      if count > max_occupied:
        raise ValueError(
            f"max_occupied={max_occupied} is smaller than the {count} occupied points")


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
