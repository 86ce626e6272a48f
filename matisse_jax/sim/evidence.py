"""Geometric evidence of a view: a documented stand-in for cross-attention.

A real generator gives each token q an evidence weight ``M_v[q]`` from its
cross-attention to the image of view v (docs/evidence.md). The stand-in
computes it from the rendered observation only, as the cosine-weighted solid
angle under which the view sees the token's surface, relative to a full token
face seen head-on from ``reference_distance``:

  ``M_v[q] = (d_ref / s)^2 * sum_p cos(theta_p) * omega_p``

over the pixels ``p`` whose ray hits the token's own object inside the token
cube (edge ``s``); ``theta_p`` is the angle between the ray and the face
normal and ``omega_p = cos^3(phi_p) / (f_x f_y)`` the pixel's solid angle
(``phi_p`` its angle off the optical axis). A surface patch of area A seen
at distance d under incidence theta gives ``M ~ A cos^2(theta) d_ref^2 /
(s^2 d^2)``: 0 when the view does not see the token, larger when seen nearer
and more head-on, independent of the image resolution, and 1 for a full
token face seen head-on from ``d_ref``.

Also here, for the Oracle baseline and the coverage metric: which of an
object's true surface samples a view observes (within one cell of an
observed point of that object).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from matisse_jax.camera import Camera

DEFAULT_REFERENCE_DISTANCE = 1.0
"""Metres: a full token face seen head-on from here has evidence 1."""


def pixel_solid_angle(camera: Camera) -> jax.Array:
  """[H, W] solid angle of each pixel, ``cos^3(off-axis angle) / (fx fy)``."""
  k = camera.intrinsics
  u = (jnp.arange(camera.width, dtype=jnp.float32) + 0.5 - k[0, 2]) / k[0, 0]
  v = (jnp.arange(camera.height, dtype=jnp.float32) + 0.5 - k[1, 2]) / k[1, 1]
  squared = 1.0 + u[None, :] ** 2 + v[:, None] ** 2
  return squared ** -1.5 / (k[0, 0] * k[1, 1])


@functools.partial(jax.jit, static_argnames=("token_grid", "num_objects"))
def view_evidence(camera: Camera, points, object_id, cos_incidence, origins, token_sizes, *,
                  token_grid: int, num_objects: int,
                  reference_distance=DEFAULT_REFERENCE_DISTANCE) -> jax.Array:
  """Geometric evidence ``M_v[q]`` of one view for every object's tokens.

  Args:
    camera: an unbatched :class:`~matisse_jax.Camera`.
    points: [H, W, 3] world hit points (``nan`` where there is no hit).
    object_id: [H, W] int geometry ids (objects ``0 .. O - 1``).
    cos_incidence: [H, W] ``|cos|`` of the incidence angle.
    origins: [O, 3] minimum corners of the canonical cubes.
    token_sizes: [O] token edge lengths ``s``.
    token_grid: static T (Q = T^3 tokens per object).
    num_objects: static O.
    reference_distance: scalar ``d_ref`` (metres).

  Returns:
    [O, Q] float32 evidence, token order as ``VoxelizedObject.token_centers``.
  """
  num_tokens = token_grid ** 3
  object_id = jnp.asarray(object_id)
  is_object = (object_id >= 0) & (object_id < num_objects)
  index = jnp.clip(object_id, 0, num_objects - 1)
  size = token_sizes[index]  # [H, W]
  local = (jnp.where(is_object[..., None], points, 0.0) - origins[index]) / size[..., None]
  cell = jnp.floor(local).astype(jnp.int32)
  inside = jnp.all((cell >= 0) & (cell < token_grid), axis=-1) & is_object
  cell = jnp.clip(cell, 0, token_grid - 1)
  flat = index * num_tokens + (cell[..., 0] * token_grid + cell[..., 1]) * token_grid + cell[..., 2]
  weight = cos_incidence * pixel_solid_angle(camera) * (reference_distance / size) ** 2
  segment = jnp.where(inside, flat, num_objects * num_tokens)
  total = jax.ops.segment_sum(jnp.where(inside, weight, 0.0).reshape(-1), segment.reshape(-1),
                              num_segments=num_objects * num_tokens + 1)
  return total[:-1].reshape(num_objects, num_tokens)


def observed_samples(points: np.ndarray, object_id: np.ndarray, samples: np.ndarray,
                     radius: np.ndarray) -> np.ndarray:
  """Which true surface samples a view observes (host side, exact).

  Sample ``s`` of object ``i`` is observed when some pixel that hits object
  ``i`` has its point within ``radius[i]`` (one grid cell) of it.

  Args:
    points: [H, W, 3] world hit points of the view.
    object_id: [H, W] geometry ids.
    samples: [O, S, 3] surface samples per object.
    radius: [O] distance threshold per object.

  Returns:
    [O, S] bool.
  """
  num_objects = samples.shape[0]
  flat_points = points.reshape(-1, 3)
  flat_ids = object_id.reshape(-1)
  observed = np.zeros(samples.shape[:2], bool)
  for i in range(num_objects):
    mine = flat_points[flat_ids == i]
    if len(mine) == 0:
      continue
    distance, _ = cKDTree(mine).query(samples[i], k=1,
                                      distance_upper_bound=float(radius[i]) * 1.001)
    observed[i] = distance <= radius[i]
  return observed
