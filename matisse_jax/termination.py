"""Occupancy-stability termination (docs/math.md).

``Delta_t = |P_t xor P_(t-1)| / |P_t or P_(t-1)|`` on the decoded occupancy;
an object (or a single-object episode) stops when ``Delta_t < tau_occ``, and
only once a previous reconstruction exists.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from matisse_jax import _checks


def _check_grids(previous, current, batch_dims: int):
  previous = jnp.asarray(previous)
  current = jnp.asarray(current)
  _checks.check_bool("previous", previous)
  _checks.check_bool("current", current)
  if previous.shape != current.shape:
    raise ValueError(f"previous and current must have the same shape, got "
                     f"{previous.shape} and {current.shape}")
  batch_dims = _checks.check_static_int("batch_dims", batch_dims, minimum=0)
  if batch_dims > previous.ndim:
    raise ValueError(f"batch_dims ({batch_dims}) must not exceed the rank of the grids "
                     f"({previous.ndim})")
  return previous, current, batch_dims


def occupancy_change(previous: ArrayLike, current: ArrayLike, *, batch_dims: int = 0) -> jax.Array:
  """Relative change ``|P xor P'| / |P or P'|`` between two occupancy grids.

  The counts reduce every axis after the first ``batch_dims`` ones (by
  default all axes: one grid, of any rank). Two empty grids give 0. The
  result lies in [0, 1], is symmetric, and is 0 exactly when the grids are
  equal.

  Args:
    previous: [*batch, ...] bool occupancy before the update.
    current: [*batch, ...] bool occupancy after it (same shape).
    batch_dims: static number of leading axes to keep.

  Returns:
    [*batch] float32 change (a scalar by default).
  """
  previous, current, batch_dims = _check_grids(previous, current, batch_dims)
  return occupancy_change_unchecked(previous, current, batch_dims=batch_dims)


def occupancy_change_unchecked(previous, current, *, batch_dims: int) -> jax.Array:
  """:func:`occupancy_change` without checks (for callers that checked once)."""
  axes = tuple(range(batch_dims, previous.ndim))
  changed = jnp.sum(previous ^ current, axis=axes, dtype=jnp.int32)
  union = jnp.sum(previous | current, axis=axes, dtype=jnp.int32)
  return changed.astype(jnp.float32) / jnp.maximum(union, 1).astype(jnp.float32)


def is_stable(previous: ArrayLike, current: ArrayLike, *, tau_occ: ArrayLike,
              has_previous: ArrayLike, batch_dims: int = 0) -> jax.Array:
  """Whether the occupancy has stabilized: ``has_previous and Delta < tau_occ``.

  Args:
    previous: [*batch, ...] bool occupancy before the update.
    current: [*batch, ...] bool occupancy after it (same shape).
    tau_occ: scalar threshold (>= 0); the comparison is strict, so
      ``tau_occ = 0`` never stops.
    has_previous: bool scalar or [*batch]: whether ``previous`` is a real
      earlier reconstruction (False at the first view).
    batch_dims: static number of leading axes to keep (see
      :func:`occupancy_change`).

  Returns:
    [*batch] bool (a scalar by default).
  """
  previous, current, batch_dims = _check_grids(previous, current, batch_dims)
  tau_occ = jnp.asarray(tau_occ)
  has_previous = jnp.asarray(has_previous)
  if jnp.ndim(tau_occ) != 0:
    raise ValueError(f"tau_occ must be a scalar, got shape {jnp.shape(tau_occ)}")
  if tau_occ.dtype == jnp.bool_ or not (jnp.issubdtype(tau_occ.dtype, jnp.floating)
                                        or jnp.issubdtype(tau_occ.dtype, jnp.integer)):
    raise ValueError(f"tau_occ must be a real number, got dtype {tau_occ.dtype}")
  _checks.check_nonnegative("tau_occ", tau_occ)
  _checks.check_bool("has_previous", has_previous)
  batch = previous.shape[:batch_dims]
  if has_previous.shape not in ((), batch):
    raise ValueError(f"has_previous must be a scalar or have shape {batch}, got "
                     f"{has_previous.shape}")
  change = occupancy_change(previous, current, batch_dims=batch_dims)
  return stable_change_unchecked(change, tau_occ=tau_occ, has_previous=has_previous)


def stable_change_unchecked(change, *, tau_occ, has_previous) -> jax.Array:
  """The stability rule on a measured change, unchecked: ``has_previous and change <
  tau_occ`` (also :func:`matisse_jax.update_active`'s, so the rule has one home)."""
  return has_previous & (change < jnp.asarray(tau_occ).astype(jnp.float32))
