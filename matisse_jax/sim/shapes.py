"""Procedural solids for training a generator (host side, NumPy).

Every shape is an implicit function ``f(p) <= 0`` inside, built from
primitives (ellipsoid, rounded box, cylinder, cone frustum, torus, capsule),
superquadrics and random star-polygon extrusions, combined by union
(``min``) and difference (``max(a, -b)``), at a random rotation and
anisotropic scale. :func:`procedural_mesh` samples it on a grid, extracts the
zero level set with marching cubes (scikit-image) and keeps the largest
connected component (:func:`~matisse_jax.sim.voxelize.clean_mesh`), so the
shape enters the simulator like any mesh: rendered by Embree and voxelized
by :func:`~matisse_jax.sim.voxelize.voxelize`.

The functions are level-set functions, not exact distances (the zero set is
what matters); they are scaled to be roughly metric near the surface.
"""

from __future__ import annotations

import numpy as np
import trimesh

from matisse_jax.sim.voxelize import clean_mesh

KINDS = ("ellipsoid", "box", "cylinder", "cone", "torus", "capsule", "superquadric",
         "extrusion")
SAMPLING_GRID = 72  # marching-cubes samples per axis over [-1, 1]^3
_MAX_TRIES = 20


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
  """[3, 3] uniformly random rotation (QR of a Gaussian matrix, sign-fixed)."""
  q, r = np.linalg.qr(rng.normal(size=(3, 3)))
  q = q * np.sign(np.diag(r))
  if np.linalg.det(q) < 0:
    q[:, 0] = -q[:, 0]
  return q


def _primitive(kind: str, rng: np.random.Generator):
  """A level-set function [M, 3] -> [M] of one primitive of size about 0.3-0.7."""
  u = lambda lo, hi, n=None: rng.uniform(lo, hi, n)  # noqa: E731
  if kind == "ellipsoid":
    radii = u(0.25, 0.7, 3)
    return lambda p: (np.linalg.norm(p / radii, axis=-1) - 1.0) * radii.min()
  if kind == "box":
    half, round_ = u(0.15, 0.6, 3), u(0.0, 0.1)

    def box(p):
      q = np.abs(p) - (half - round_)
      return (np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)
              - round_)
    return box
  if kind == "cylinder":
    radius, height = u(0.15, 0.6), u(0.15, 0.7)
    return lambda p: np.maximum(np.linalg.norm(p[:, :2], axis=-1) - radius,
                                np.abs(p[:, 2]) - height)
  if kind == "cone":
    bottom, top, height = u(0.2, 0.65), u(0.0, 0.4), u(0.2, 0.7)

    def cone(p):
      radius = bottom + (top - bottom) * (p[:, 2] + height) / (2.0 * height)
      return np.maximum(np.linalg.norm(p[:, :2], axis=-1) - radius, np.abs(p[:, 2]) - height)
    return cone
  if kind == "torus":
    major, minor = u(0.3, 0.55), u(0.08, 0.25)
    return lambda p: np.hypot(np.linalg.norm(p[:, :2], axis=-1) - major, p[:, 2]) - minor
  if kind == "capsule":
    half_length, radius = u(0.15, 0.5), u(0.1, 0.35)

    def capsule(p):
      z = np.clip(p[:, 2], -half_length, half_length)
      return np.linalg.norm(p - np.stack([0 * z, 0 * z, z], axis=-1), axis=-1) - radius
    return capsule
  if kind == "superquadric":
    radii = u(0.25, 0.65, 3)
    e1, e2 = u(0.2, 1.8), u(0.2, 1.8)

    def superquadric(p):
      a = np.abs(p / radii) + 1e-9
      f = (a[:, 0] ** (2 / e2) + a[:, 1] ** (2 / e2)) ** (e2 / e1) + a[:, 2] ** (2 / e1)
      return (f ** (e1 / 2) - 1.0) * radii.min()
    return superquadric
  if kind == "extrusion":
    base, height = u(0.25, 0.55), u(0.1, 0.6)
    harmonics = np.arange(1, 6)
    amplitude = u(0.0, 0.35, 5) / harmonics
    phase = u(0.0, 2 * np.pi, 5)
    taper = u(-0.5, 0.5)

    def extrusion(p):
      theta = np.arctan2(p[:, 1], p[:, 0])
      rho = base * (1.0 + np.cos(harmonics * theta[:, None] + phase) @ amplitude)
      rho = rho * (1.0 + taper * p[:, 2] / (2.0 * height))
      return np.maximum(np.linalg.norm(p[:, :2], axis=-1) - rho, np.abs(p[:, 2]) - height)
    return extrusion
  raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")


def _placed(fn, rng: np.random.Generator, *, offset_scale: float):
  """``fn`` rotated at random and moved by a random offset."""
  rotation = _random_rotation(rng)
  offset = rng.normal(size=3) * offset_scale
  return lambda p: fn((p - offset) @ rotation)


def random_solid(rng: np.random.Generator):
  """A random level-set function ``f([M, 3]) -> [M]`` (inside where ``f <= 0``).

  One primitive (45%), a union of two or three (35%), or a primitive minus a
  smaller one (20%), every part at a random rotation and offset.

  Returns:
    ``(f, description)``, the description naming the parts.
  """
  draw = rng.uniform()
  count = 1 if draw < 0.45 else int(rng.integers(2, 4)) if draw < 0.8 else 2
  kinds = [str(k) for k in rng.choice(KINDS, size=count)]
  parts = [_placed(_primitive(k, rng), rng, offset_scale=0.0 if count == 1 else 0.25)
           for k in kinds]
  if draw >= 0.8:  # difference: the second part, shrunk, cut from the first
    cut = parts[1]
    shrink = rng.uniform(0.5, 0.9)
    return (lambda p: np.maximum(parts[0](p), -cut(p / shrink) * shrink),
            f"{kinds[0]} minus {kinds[1]}")
  if count == 1:
    return parts[0], kinds[0]
  return (lambda p: np.min(np.stack([f(p) for f in parts]), axis=0),
          " + ".join(kinds))


def procedural_mesh(rng: np.random.Generator, *, size: float = 1.0) -> tuple[trimesh.Trimesh, str]:
  """A random procedural solid as a cleaned mesh, centred, largest extent ``size``.

  Args:
    rng: the NumPy generator that draws the shape.
    size: the largest bounding-box extent of the result (metres).

  Returns:
    ``(mesh, description)``.

  Raises:
    RuntimeError: when no valid shape came out of ``20`` draws (not expected).
  """
  from skimage.measure import marching_cubes  # pylint: disable=import-outside-toplevel

  axis = np.linspace(-1.0, 1.0, SAMPLING_GRID)
  points = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
  for _ in range(_MAX_TRIES):
    solid, description = random_solid(rng)
    scale = rng.uniform(0.6, 1.4, 3)
    values = solid(points / scale).reshape((SAMPLING_GRID,) * 3)
    # Closed surfaces only: the sampled box's boundary must be outside.
    values[[0, -1]] = values[:, [0, -1]] = values[:, :, [0, -1]] = 1.0
    if not (values.min() < 0 < values.max()) or np.mean(values <= 0) < 2e-3:
      continue
    vertices, faces, _, _ = marching_cubes(values, level=0.0)
    vertices = vertices * (2.0 / (SAMPLING_GRID - 1)) - 1.0
    try:
      mesh = clean_mesh(trimesh.Trimesh(vertices, faces[:, ::-1], process=False),
                        name=description)
    except ValueError:
      continue
    extents = np.asarray(mesh.extents)
    if extents.min() < 0.05 * extents.max():
      continue
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2.0)
    mesh.apply_scale(size / float(extents.max()))
    return mesh, description
  raise RuntimeError("no valid procedural shape in 20 draws")
