"""Space carving of the canonical occupancy grids from depth images (JAX).

The reconstruction of the geometric stand-in (docs/stand-in.md): per
object a ``G^3`` grid over its canonical cube, all cells occupied before any
view; a cell is carved (known empty) once some acquired view sees through
it. Cells never seen stay occupied (a conservative completion).

The rule, for one view and one cell (an axis-aligned cube):

* Take the pixels overlapped by the cell's projection (the box spanned by
  its 8 projected corners), dilated by one pixel on every side.
* The cell is free in this view when all 8 corners lie in front of the
  camera, all those pixels lie in the image, and the *smallest* effective
  depth over them exceeds the cell's largest corner depth. Every ray through
  any point of the cell then passes the whole cell before it hits anything.
* Effective depth: the observed z-depth for a pixel that hits an object,
  ``inf`` for a ray that hits nothing, and the depth plus ``static_margin``
  for a pixel that hits static geometry (table, wall, furniture). Static
  geometry is solid and known to be static from the observation's
  segmentation, so the few millimetres just behind its surface cannot hold
  an object; without the margin, the cells resting on the table could never
  be carved (the table lies right behind them in every view). The margin
  must stay below the thickness of the static geometry.

Taking the minimum over the dilated footprint (not the depth at the cell's
centre pixel) keeps the rule conservative at every scale: a solid cell, and
a cell a visible surface passes through, are never carved (the tests check
it against the true voxelization), as long as the rays sample the geometry
densely enough to hit it: a part thinner than the spacing of the rays at
its distance (a fork's tine, a far object at low resolution) can fall
between them, and the view then proves its cells empty. The price of the
minimum is that the cells within about one pixel's depth variation in front
of a surface stay occupied, which thickens the reconstruction at grazing
angles.

The footprint minimum is one query of a 2D range-minimum table (sparse
table: level ``k`` holds the minimum over the ``2^k x 2^k`` block starting
at each pixel; four overlapping blocks cover any rectangle). Blocks that
reach past a short side only add pixels, which keeps the rule conservative.

Per candidate view the free cells are precomputed once and packed to bits
(:func:`pack_cells`), so that carving inside an episode is
``carved & ~unpack_cells(free_bits[c])``.

Kernels are written for one camera and one object and vmapped at the edge.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from matisse_jax.camera import Camera
from matisse_jax.occupancy import carve  # noqa: F401  (re-exported)
from matisse_jax.occupancy import pack_cells
from matisse_jax.occupancy import token_occupancy  # noqa: F401
from matisse_jax.occupancy import unpack_cells  # noqa: F401

DEFAULT_NEAR = 1e-3
"""Corners nearer than this z-depth (metres) count as behind the camera."""


def effective_depth(depth, object_id, *, num_objects: int, static_margin) -> jax.Array:
  """The depth each pixel proves free, as used by the carving rule.

  Args:
    depth: [H, W] float z-depth (``inf`` for no hit, ``nan`` where not cast).
    object_id: [H, W] int geometry id (objects ``< num_objects``, static
      geometry ``>= num_objects``, negative: no hit or not cast).
    num_objects: static O.
    static_margin: scalar (metres) added behind static geometry.

  Returns:
    [H, W] float32: ``depth`` on objects, ``depth + static_margin`` on static
    geometry, ``inf`` for no hit and 0 where not cast (which blocks carving).
  """
  depth = jnp.asarray(depth, jnp.float32)
  object_id = jnp.asarray(object_id)
  static = object_id >= num_objects
  value = jnp.where(static, depth + static_margin, depth)
  value = jnp.where(object_id == -1, jnp.inf, value)
  return jnp.where(jnp.isnan(value) | (object_id < -1), 0.0, value)


def table_levels(height: int, width: int) -> int:
  """Number of levels of the range-minimum table of an H x W image."""
  return int(np.floor(np.log2(max(height, width)))) + 1


def range_min_table(image: jax.Array) -> jax.Array:
  """2D sparse table of block minima.

  Args:
    image: [H, W] float.

  Returns:
    [L, H, W]: level ``k`` at ``(i, j)`` holds the minimum of ``image`` over
    rows ``i .. i + 2^k - 1`` and columns ``j .. j + 2^k - 1`` (truncated at
    the border), ``L = table_levels(H, W)``.
  """
  height, width = image.shape
  tables = [image]
  for k in range(table_levels(height, width) - 1):
    step = 1 << k
    current = tables[-1]
    # One inf-padded copy gives the three shifted reads (cheaper on XLA:CPU
    # than three pads).
    padded = jnp.full((height + step, width + step), jnp.inf, image.dtype)
    padded = jax.lax.dynamic_update_slice(padded, current, (0, 0))
    down = padded[step:step + height, :width]
    right = padded[:height, step:step + width]
    diagonal = padded[step:step + height, step:step + width]
    tables.append(jnp.minimum(jnp.minimum(current, down), jnp.minimum(right, diagonal)))
  return jnp.stack(tables)


def query_range_min(table: jax.Array, row_begin, row_end, col_begin, col_end) -> jax.Array:
  """Minimum over inclusive pixel rectangles, from a :func:`range_min_table`.

  The rectangles must lie in the image. The four blocks of side ``2^k``
  (``2^k <= longest side < 2^(k+1)``) cover the rectangle exactly when its
  shorter side is at least ``2^k``; otherwise they reach past it, and the
  result is the minimum over a larger rectangle: never above the exact
  minimum, which keeps carving conservative.

  Args:
    table: [L, H, W] range-minimum table.
    row_begin: [...] int32 first row.
    row_end: [...] int32 last row (inclusive).
    col_begin: [...] int32 first column.
    col_end: [...] int32 last column (inclusive).

  Returns:
    [...] minima.
  """
  _, height, width = table.shape
  longest = jnp.maximum(row_end - row_begin, col_end - col_begin) + 1
  level = 31 - jax.lax.clz(jnp.maximum(longest, 1).astype(jnp.int32))
  step = jnp.left_shift(jnp.int32(1), level)
  row_last = jnp.maximum(row_begin, row_end - step + 1)
  col_last = jnp.maximum(col_begin, col_end - step + 1)
  flat = table.reshape(-1)
  base = level * (height * width)

  def read(row, col):
    return flat[base + row * width + col]

  return jnp.minimum(jnp.minimum(read(row_begin, col_begin), read(row_last, col_begin)),
                     jnp.minimum(read(row_begin, col_last), read(row_last, col_last)))


def _cell_footprints(camera: Camera, origin: jax.Array, cell_size: jax.Array, grid_size: int,
                     near: float):
  """Projected boxes and depth ranges of the cells of one grid (one camera).

  Returns:
    ``(row_begin, row_end, col_begin, col_end, in_front, depth_max)``, each
    [G, G, G]: the dilated pixel rectangle (inclusive, not clipped), whether
    all 8 corners are in front of the camera, and the largest corner depth.
  """
  pose = camera.world_from_camera
  rotation = pose[:3, :3]
  # Camera coordinates of corner (a, b, c) = base + a*s*R[0] + b*s*R[1] + c*s*R[2]
  # (rows of R are the world axes in camera coordinates): a separable sum.
  base = (origin - pose[:3, 3]) @ rotation  # [3]
  steps = jnp.arange(grid_size + 1, dtype=jnp.float32) * cell_size
  along = [steps[:, None] * rotation[axis][None, :] for axis in range(3)]  # [G+1, 3]
  local = (base + along[0][:, None, None, :] + along[1][None, :, None, :]
           + along[2][None, None, :, :])  # [G+1, G+1, G+1, 3]
  z = local[..., 2]
  safe_z = jnp.where(z > near, z, 1.0)
  k = camera.intrinsics
  width, height = camera.width, camera.height
  # Clipping keeps the integer conversion in range; clipped cells fail the
  # image test below anyway.
  u = jnp.clip(k[0, 0] * local[..., 0] / safe_z + k[0, 2], -2.0, width + 2.0)
  v = jnp.clip(k[1, 1] * local[..., 1] / safe_z + k[1, 2], -2.0, height + 2.0)

  def corners(values, reduce):
    out = None
    for a in (0, 1):
      for b in (0, 1):
        for c in (0, 1):
          part = values[a:a + grid_size, b:b + grid_size, c:c + grid_size]
          out = part if out is None else reduce(out, part)
    return out

  z_min = corners(z, jnp.minimum)
  z_max = corners(z, jnp.maximum)
  col_begin = jnp.floor(corners(u, jnp.minimum)).astype(jnp.int32) - 1
  col_end = jnp.floor(corners(u, jnp.maximum)).astype(jnp.int32) + 1
  row_begin = jnp.floor(corners(v, jnp.minimum)).astype(jnp.int32) - 1
  row_end = jnp.floor(corners(v, jnp.maximum)).astype(jnp.int32) + 1
  return row_begin, row_end, col_begin, col_end, z_min > near, z_max


def free_cells(camera: Camera, table: jax.Array, origin, cell_size, *, grid_size: int,
               near: float = DEFAULT_NEAR) -> jax.Array:
  """Cells of one object's grid that one view proves empty (the module's rule).

  Unbatched: one camera, one grid; vmap over objects or views.

  Args:
    camera: an unbatched :class:`~matisse_jax.Camera`.
    table: [L, H, W] :func:`range_min_table` of the view's
      :func:`effective_depth`.
    origin: [3] minimum corner of the object's canonical cube.
    cell_size: scalar cell edge length.
    grid_size: static G.
    near: static depth below which a corner counts as behind the camera.

  Returns:
    [G^3] bool, C order of ``[x, y, z]`` (like ``VoxelizedObject.occupancy``).
  """
  row_begin, row_end, col_begin, col_end, in_front, depth_max = _cell_footprints(
      camera, jnp.asarray(origin, jnp.float32), jnp.asarray(cell_size, jnp.float32),
      grid_size, near)
  inside = ((row_begin >= 0) & (col_begin >= 0) & (row_end <= camera.height - 1)
            & (col_end <= camera.width - 1) & in_front)
  # Clipped so that the reads stay in the table; cells outside fail `inside`.
  rows = [jnp.clip(r, 0, camera.height - 1) for r in (row_begin, row_end)]
  cols = [jnp.clip(c, 0, camera.width - 1) for c in (col_begin, col_end)]
  seen = query_range_min(table, rows[0], rows[1], cols[0], cols[1])
  return (inside & (seen > depth_max)).reshape(-1)


@functools.partial(jax.jit, static_argnames=("grid_size", "num_objects", "near"))
def view_free_cells(camera: Camera, depth, object_id, origins, cell_sizes, static_margin, *,
                    grid_size: int, num_objects: int, near: float = DEFAULT_NEAR) -> jax.Array:
  """Free cells of every object's grid in one view, packed to bits.

  Args:
    camera: an unbatched :class:`~matisse_jax.Camera`.
    depth: [H, W] z-depth of the view (see :func:`effective_depth`).
    object_id: [H, W] geometry ids of the view.
    origins: [O, 3] minimum corners of the canonical cubes.
    cell_sizes: [O] cell edge lengths.
    static_margin: scalar margin behind static geometry.
    grid_size: static G.
    num_objects: static O.
    near: static near depth.

  Returns:
    [O, G^3 / 8] uint8 packed free cells (:func:`pack_cells`).
  """
  table = range_min_table(effective_depth(depth, object_id, num_objects=num_objects,
                                          static_margin=static_margin))
  free = jax.vmap(lambda o, s: free_cells(camera, table, o, s, grid_size=grid_size,
                                          near=near))(origins, cell_sizes)
  return pack_cells(free)
