"""The occupancy baselines' persistent map: ray casting through predicted occupancy (JAX).

The paper's Occupancy-F and Occupancy-RH are occupancy-grid planners in the
manner of Bircher et al. 2016 (the receding-horizon next-best-view planner,
NBVP) on the occupancy that the generator predicts. This module is their map
and their gain:

* **The map** is one bit per token cell of every object's cube (the lattice
  on which the generator predicts occupancy): *mapped* once a view taken has
  seen the cell, free or occupied, as the reconstruction stood when the view
  was taken (:func:`integrate_view`; the planning state keeps it,
  ``PlannerState.mapped``). There is no space outside the cubes: the
  generator predicts nothing there.
* **Seeing a cell** (:func:`visible_cells`): the camera casts one ray per
  pixel of a coarse image (``width`` pixels across) through the predicted
  occupied cells of every object and the static boxes, traversed exactly
  cell by cell (a 3D DDA); its depth is the entry into the first occupied
  cell or box. A cell is seen when its centre projects into the image no farther
  than that pixel's depth plus half the cell's diagonal (so a surface cell
  hit at its face counts, and every free cell in front of the surface).
* **The gain** (:func:`unmapped_gains`) of a candidate is NBVP's volumetric
  gain with its default weights: the number of unmapped cells it would see
  (free and occupied mapped cells weigh 0), over the objects still being
  reconstructed, with no object balancing and no exploration factor.
* **The cost**: NBVP discounts a node's gain by ``exp(-coefficient *
  path length)`` (its ``degressive_coeff``, default :data:`PATH_COST` per
  metre); :func:`path_discount` for one step, :func:`path_cost_horizon` for
  a branch of candidates (the receding-horizon planner executes the first
  view of the best branch).

Everything is pure and jit-able, written for one planning problem (``vmap``
over episodes); the public planning step (:mod:`matisse_jax.planning`) calls
it. Inputs are not checked here.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from matisse_jax.camera import Camera

PATH_COST = 0.25
"""NBVP's ``degressive_coeff``: a view's gain is discounted by ``exp(-0.25 * metres)``."""
MAP_IMAGE_WIDTH = 48
"""Pixels across the coarse image whose rays cast the map's depth (height by aspect)."""
BRANCH_WIDTH = 64
"""Prefixes the receding-horizon beam keeps at each depth."""


def _image_height(camera: Camera, width: int) -> int:
  """H, the rows of a ``width``-pixel-wide image with the camera's aspect."""
  return max(1, round(camera.height * width / camera.width))


def _pixel_directions(camera: Camera, width: int) -> jax.Array:
  """[H * W, 3] unit world directions of the centres of a ``width``-pixel-wide image."""
  height = _image_height(camera, width)
  u = (jnp.arange(width, dtype=jnp.float32) + 0.5) * (camera.width / width)
  v = (jnp.arange(height, dtype=jnp.float32) + 0.5) * (camera.height / height)
  uu, vv = jnp.meshgrid(u, v)
  k = camera.intrinsics
  local = jnp.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], jnp.ones_like(uu)],
                    axis=-1).reshape(-1, 3)
  world = local @ camera.world_from_camera[:3, :3].T
  return world / jnp.linalg.norm(world, axis=-1, keepdims=True)


def _box_interval(origin, directions, low, high):
  """``(entry, leave)`` [R] distances of rays [R, 3] from ``origin`` in box ``low``-``high``.

  ``entry > leave`` where a ray misses the box or the box lies behind it.
  """
  safe = jnp.where(jnp.abs(directions) > 1e-12, directions, 1e-12)
  near = (low - origin) / safe
  far = (high - origin) / safe
  entry = jnp.maximum(jnp.max(jnp.minimum(near, far), axis=-1), 0.0)
  leave = jnp.min(jnp.maximum(near, far), axis=-1)
  return entry, leave


def _low_corners(token_centers, token_size):
  """[O, 3] the minimum corner of every object's token cube."""
  return jnp.min(token_centers, axis=1) - token_size[:, None] / 2


def _first_occupied(origin, directions, occupied, low, high, size, *, token_grid: int):
  """[R] distance at which each ray [R, 3] enters its first occupied cell of one cube.

  A 3D digital differential analyser (Amanatides and Woo 1987): from the
  ray's entry into the cube it steps cell by cell, crossing the nearest cell
  boundary each time, for the ``3 T`` steps a ray can take through ``T^3``
  cells. ``inf`` where the ray meets no occupied cell.
  """
  entry, leave = _box_interval(origin, directions, low, high)
  meets = entry <= leave
  inside = origin + (entry + 1e-6 * size)[:, None] * directions
  cell = jnp.clip(jnp.floor((inside - low) / size), 0, token_grid - 1).astype(jnp.int32)
  positive = directions > 0
  safe = jnp.where(jnp.abs(directions) > 1e-12, directions, 1e-12)
  boundary = low + (cell + positive.astype(jnp.int32)) * size
  next_crossing = jnp.where(jnp.abs(directions) > 1e-12, (boundary - origin) / safe, jnp.inf)
  spacing = jnp.where(jnp.abs(directions) > 1e-12, size / jnp.abs(safe), jnp.inf)
  step = jnp.where(positive, 1, -1).astype(jnp.int32)

  def advance(_, carry):
    cell, next_crossing, here, first = carry
    within = meets & jnp.all((cell >= 0) & (cell < token_grid), axis=-1) & (here <= leave)
    flat = (cell[:, 0] * token_grid + cell[:, 1]) * token_grid + cell[:, 2]
    hit = within & occupied[jnp.clip(flat, 0, token_grid ** 3 - 1)]
    first = jnp.where(hit & ~jnp.isfinite(first), here, first)
    axis = jnp.argmin(next_crossing, axis=-1)
    crossing = jnp.take_along_axis(next_crossing, axis[:, None], axis=-1)[:, 0]
    moved = jax.nn.one_hot(axis, 3, dtype=jnp.int32)
    cell = cell + moved * step
    next_crossing = next_crossing + moved * spacing
    return cell, next_crossing, crossing, first

  first = jnp.full(directions.shape[0], jnp.inf, jnp.float32)
  carry = (cell, next_crossing, entry, first)
  return jax.lax.fori_loop(0, 3 * token_grid, advance, carry)[3]


def ray_cast_depth(camera: Camera, occupied, token_centers, token_size, occluder_boxes=None, *,
                   token_grid: int, width: int = MAP_IMAGE_WIDTH) -> jax.Array:
  """[H * W] distance along each coarse pixel's ray to the first occupied cell or box.

  Args:
    camera: an unbatched :class:`~matisse_jax.Camera`.
    occupied: [O, Q] bool predicted token occupancy (Q = T^3, C order).
    token_centers: [O, Q, 3] token centres.
    token_size: [O] token edge lengths.
    occluder_boxes: [K, 2, 3] static boxes, or None.
    token_grid: static T.
    width: static pixels across the coarse image.

  Returns:
    [H * W] float32 distances, ``inf`` where a ray hits nothing.
  """
  low = _low_corners(token_centers, token_size)
  return lattice_depth(camera, occupied, low, token_size, occluder_boxes, grid=token_grid,
                       width=width)


def lattice_depth(camera: Camera, occupied, low, cell_size, occluder_boxes=None, *,
                  grid: int, width: int) -> jax.Array:
  """[H * W] :func:`ray_cast_depth` through grids given by their corners.

  Args:
    camera: an unbatched :class:`~matisse_jax.Camera`.
    occupied: [O, grid^3] bool cells (C order of ``[x, y, z]``).
    low: [O, 3] each grid's minimum corner.
    cell_size: [O] each grid's cell edge.
    occluder_boxes: [K, 2, 3] static boxes, or None.
    grid: static cells per edge.
    width: static pixels across the image (height by aspect).
  """
  origin = camera.center
  directions = _pixel_directions(camera, width)  # [R, 3]
  high = low + grid * cell_size[:, None]

  def object_depth(occupied_o, low_o, high_o, size_o):
    return _first_occupied(origin, directions, occupied_o, low_o, high_o, size_o,
                           token_grid=grid)

  depth = jnp.min(jax.vmap(object_depth)(occupied, low, high, cell_size), axis=0)
  if occluder_boxes is not None and occluder_boxes.shape[0]:
    entry, leave = jax.vmap(lambda box: _box_interval(origin, directions, box[0], box[1]))(
        occluder_boxes)
    depth = jnp.minimum(depth, jnp.min(jnp.where(entry <= leave, entry, jnp.inf), axis=0))
  return depth


def visible_cells(camera: Camera, occupied, token_centers, token_size, occluder_boxes=None, *,
                  token_grid: int, width: int = MAP_IMAGE_WIDTH) -> jax.Array:
  """[O, Q] bool token cells (free or occupied) that ``camera`` sees through ``occupied``.

  A cell is seen when its centre lies in front of the camera, projects into
  the image, and is no farther along its pixel's ray than the depth of
  :func:`ray_cast_depth` plus half the cell's diagonal. Arguments as there.
  """
  depth = ray_cast_depth(camera, occupied, token_centers, token_size, occluder_boxes,
                         token_grid=token_grid, width=width)
  height = _image_height(camera, width)
  points = token_centers.reshape(-1, 3)
  local = (points - camera.center) @ camera.world_from_camera[:3, :3]
  z = local[:, 2]
  safe_z = jnp.where(z > 0, z, 1.0)
  k = camera.intrinsics
  u = k[0, 0] * local[:, 0] / safe_z + k[0, 2]
  v = k[1, 1] * local[:, 1] / safe_z + k[1, 2]
  col = jnp.floor(u * (width / camera.width)).astype(jnp.int32)
  row = jnp.floor(v * (height / camera.height)).astype(jnp.int32)
  inside = (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
  pixel_depth = depth[jnp.clip(row, 0, height - 1) * width + jnp.clip(col, 0, width - 1)]
  distance = jnp.linalg.norm(points - camera.center, axis=-1)
  tolerance = (0.5 * math.sqrt(3)) * jnp.repeat(token_size, occupied.shape[1])
  seen = inside & (distance <= pixel_depth + tolerance)
  return seen.reshape(occupied.shape)


def integrate_view(mapped, camera: Camera, occupied, token_centers, token_size,
                   occluder_boxes=None, *, token_grid: int,
                   width: int = MAP_IMAGE_WIDTH) -> jax.Array:
  """[O, Q] bool the map after a view: ``mapped`` or seen by ``camera`` (:func:`visible_cells`)."""
  return mapped | visible_cells(camera, occupied, token_centers, token_size, occluder_boxes,
                                token_grid=token_grid, width=width)


def unmapped_gains(cameras: Camera, mapped, occupied, counted, token_centers, token_size,
                   occluder_boxes=None, *, token_grid: int,
                   width: int = MAP_IMAGE_WIDTH) -> jax.Array:
  """[N] float32 the unmapped cells of the ``counted`` [O] objects each camera [N] would see."""
  def gain(camera):
    seen = visible_cells(camera, occupied, token_centers, token_size, occluder_boxes,
                         token_grid=token_grid, width=width)
    return jnp.sum(seen & ~mapped & counted[:, None]).astype(jnp.float32)

  return jax.lax.map(gain, cameras)


def path_discount(positions, start, has_start, *, coefficient: float = PATH_COST) -> jax.Array:
  """[N] ``exp(-coefficient * |positions - start|)``, 1 where there is no start yet."""
  distance = jnp.linalg.norm(positions - start, axis=-1)
  return jnp.where(has_start, jnp.exp(-coefficient * distance), 1.0)


def path_cost_horizon(gains, positions, start, has_start, allowed, *, horizon: int,
                      coefficient: float = PATH_COST,
                      width: int = BRANCH_WIDTH) -> tuple[jax.Array, jax.Array]:
  """The first view of the best branch under NBVP's path-discounted gain, and its value.

  A branch ``(c_1, ..., c_L)`` of distinct allowed candidates, leaving from
  ``start``, is worth ``sum_h gains[c_h] * exp(-coefficient * D_h)`` with
  ``D_h`` the length of the path ``start, c_1, ..., c_h`` (NBVP's gain of the
  branch's last node; the gains are not updated along the branch, as NBVP's
  tree does not update its map). The search is a beam of ``width`` prefixes
  per depth (NBVP grows a random tree instead); a branch stops early when no
  allowed candidate is left.

  Args:
    gains: [N] non-negative gains of the candidates.
    positions: [N, 3] candidate centres.
    start: [3] the current pose (the last view taken).
    has_start: [] bool; without a start the first step costs nothing.
    allowed: [N] bool the candidates the branch may visit.
    horizon: static L, the branch length.
    coefficient: static path cost per metre.
    width: static prefixes kept per depth.

  Returns:
    ``(first, value)``: [] int32 the first candidate of the best branch (-1
    when none is allowed) and [] float32 its value.
  """
  num = gains.shape[0]
  width = min(width, num)
  pairwise = jnp.exp(-coefficient * jnp.linalg.norm(positions[:, None] - positions[None],
                                                    axis=-1))
  first_discount = path_discount(positions, start, has_start, coefficient=coefficient)
  level = jnp.where(allowed, gains * first_discount, -jnp.inf)
  values, index = jax.lax.top_k(level, width)
  first, last, discount = index, index, first_discount[index]
  used = jax.nn.one_hot(index, num, dtype=bool)  # [W, N]
  for _ in range(horizon - 1):
    step = discount[:, None] * pairwise[last]  # [W, N]
    open_ = allowed[None] & ~used & jnp.isfinite(values)[:, None]
    children = jnp.where(open_, values[:, None] + gains[None] * step, -jnp.inf)
    # Column N: the prefix stops (kept only when it has no open child).
    stop = jnp.where(jnp.any(open_, axis=1), -jnp.inf, values)
    flat = jnp.concatenate([children, stop[:, None]], axis=1).reshape(-1)
    values, pick = jax.lax.top_k(flat, width)
    parent, child = pick // (num + 1), pick % (num + 1)
    extends = child < num
    child = jnp.minimum(child, num - 1)
    first = first[parent]
    last = jnp.where(extends, child, last[parent])
    discount = jnp.where(extends, step[parent, child], discount[parent])
    used = used[parent] | (jax.nn.one_hot(child, num, dtype=bool) & extends[:, None])
  best = jnp.argmax(values)
  view = jnp.where(jnp.isfinite(values[best]), first[best], -1).astype(jnp.int32)
  return view, values[best]
