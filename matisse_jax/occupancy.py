"""Occupancy grids of the reconstruction: packed cells, carving, token max-pool (JAX).

Per object the reconstruction is a ``G^3`` grid of occupied cells over its
canonical cube (C order of ``[x, y, z]``); the planner reads it through its
token occupancy, the ``(G / T)^3`` max-pool onto the ``T^3`` token grid. A
view's free cells are stored packed to bits (8 cells per byte), so that
carving a view is ``carved & ~unpack_cells(free_bits)``.

Pure JAX kernels of the core: the simulator (:mod:`matisse_jax.sim.carving`)
computes the free cells of a depth image, a generator decodes its own
occupancy; both meet the planner here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from matisse_jax import _checks


def pack_cells(cells: ArrayLike) -> jax.Array:
  """Packs boolean cells to bits along the last axis (8 cells per byte).

  Args:
    cells: [..., C] bool, C a multiple of 8.

  Returns:
    [..., C / 8] uint8 (most significant bit first, as ``numpy.packbits``).
  """
  cells = jnp.asarray(cells)
  _checks.check_bool("cells", cells)
  if cells.ndim < 1 or cells.shape[-1] % 8:
    raise ValueError(f"cells must have shape [..., C] with C a multiple of 8, got {cells.shape}")
  return jnp.packbits(cells, axis=-1)


def unpack_cells(bits: ArrayLike) -> jax.Array:
  """Inverse of :func:`pack_cells`: [..., C / 8] uint8 -> [..., C] bool."""
  bits = jnp.asarray(bits)
  if bits.dtype != jnp.uint8:
    raise ValueError(f"bits must be uint8, got dtype {bits.dtype}")
  return jnp.unpackbits(bits, axis=-1).astype(bool)


def carve(carved: ArrayLike, free_bits: ArrayLike) -> jax.Array:
  """Removes the cells a view proves free: ``carved & ~unpack_cells(free_bits)``.

  Args:
    carved: [..., C] bool current reconstruction (True: occupied).
    free_bits: [..., C / 8] uint8 packed free cells of the acquired view.

  Returns:
    [..., C] bool.
  """
  carved = jnp.asarray(carved)
  _checks.check_bool("carved", carved)
  free = unpack_cells(free_bits)
  if free.shape != carved.shape:
    raise ValueError(f"free_bits unpack to {free.shape}, carved has shape {carved.shape}")
  return carved & ~free


def token_occupancy(cells: ArrayLike, *, grid_size: int, token_grid: int) -> jax.Array:
  """Token occupancy: the ``(G / T)^3`` max-pool of a flattened cell grid.

  Args:
    cells: [..., G^3] bool, C order of ``[x, y, z]``.
    grid_size: static G.
    token_grid: static T (divides G).

  Returns:
    [..., T^3] bool, C order of ``[x, y, z]`` (like ``token_centers``).
  """
  cells = jnp.asarray(cells)
  _checks.check_bool("cells", cells)
  grid_size = _checks.check_static_int("grid_size", grid_size, minimum=1)
  token_grid = _checks.check_static_int("token_grid", token_grid, minimum=1)
  if grid_size % token_grid:
    raise ValueError(f"grid_size ({grid_size}) must be a multiple of token_grid ({token_grid})")
  if cells.ndim < 1 or cells.shape[-1] != grid_size ** 3:
    raise ValueError(f"cells must have shape [..., {grid_size ** 3}], got {cells.shape}")
  return token_occupancy_unchecked(cells, grid_size=grid_size, token_grid=token_grid)


def token_occupancy_unchecked(cells, *, grid_size: int, token_grid: int) -> jax.Array:
  """:func:`token_occupancy` without checks (for callers that checked once)."""
  pool = grid_size // token_grid
  batch = cells.shape[:-1]
  grid = cells.reshape(batch + (token_grid, pool) * 3)
  axes = tuple(len(batch) + i for i in (1, 3, 5))
  return jnp.any(grid, axis=axes).reshape(batch + (token_grid ** 3,))
