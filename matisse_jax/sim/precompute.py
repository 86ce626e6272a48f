"""Per-scene precomputation: every candidate's observation, reduced to arrays.

The candidate set is fixed, so each candidate view is rendered once
(:func:`matisse_jax.sim.render_observation`, which also renders arbitrary poses)
and reduced to what an episode needs: its
geometric evidence (:mod:`matisse_jax.sim.evidence`), the cells it proves
empty (:mod:`matisse_jax.sim.carving`, packed to bits) and, for the Oracle
and the coverage metric, which true surface samples it observes. Invalid
candidates are not rendered (their rows are zero).

Only the pixels where some object's canonical cube projects are cast: the
evidence, the carving and the observed samples depend on nothing else.
"""

from __future__ import annotations

import sys
import time

import jax.numpy as jnp
import numpy as np
import trimesh

from matisse_jax import _checks
from matisse_jax import visibility
from matisse_jax.sim import evidence as evidence_lib, live
from matisse_jax.scene_arrays import SceneArrays
from matisse_jax.sim.scene import Scene

DEFAULT_NUM_SAMPLES = 4096


def surface_samples(scene: Scene, *, num_samples: int = DEFAULT_NUM_SAMPLES) -> np.ndarray:
  """[O, S, 3] float32 seeded area-uniform samples of each object's surface.

  Object ``i`` of a scene with seed ``s`` uses the sample seed ``s * 1000 + i``.
  """
  samples = []
  for i, mesh in enumerate(scene.meshes):
    points, _ = trimesh.sample.sample_surface(mesh, num_samples, seed=scene.seed * 1000 + i)
    samples.append(np.asarray(points, np.float32))
  return np.stack(samples)


class _Progress:
  """A single progress line on stderr, rewritten in place."""

  def __init__(self, label: str, total: int, enabled: bool):
    self.label, self.total, self.enabled = label, total, enabled
    self.start = time.perf_counter()

  def update(self, done: int):
    if self.enabled:
      elapsed = time.perf_counter() - self.start
      sys.stderr.write(f"\r{self.label}: view {done}/{self.total} ({elapsed:.1f} s)")
      sys.stderr.flush()

  def close(self):
    if self.enabled:
      sys.stderr.write("\n")
      sys.stderr.flush()


def _occluding_boxes(scene: Scene, token_size) -> np.ndarray:
  """[K', 2, 3] the static boxes that can hide a token from a valid candidate."""
  centers = np.stack([obj.token_centers for obj in scene.objects])  # [O, Q, 3]
  sizes = np.broadcast_to(np.reshape(token_size, (-1, 1)), centers.shape[:2])
  positions = np.asarray(scene.positions)[np.asarray(scene.valid)]
  return visibility.occluding_boxes(scene.static_boxes, positions, centers.reshape(-1, 3),
                                    sizes.reshape(-1))


def precompute(scene: Scene, *, num_samples: int = DEFAULT_NUM_SAMPLES,
               reference_distance: float = evidence_lib.DEFAULT_REFERENCE_DISTANCE,
               static_margin: float | None = None, progress: bool = True) -> SceneArrays:
  """Renders every valid candidate of ``scene`` and reduces it to :class:`SceneArrays`.

  Args:
    scene: a :class:`~matisse_jax.sim.Scene`.
    num_samples: S, true surface samples per object.
    reference_distance: ``d_ref`` of the geometric evidence (metres).
    static_margin: depth behind static geometry that cannot hold an object
      (see :mod:`matisse_jax.sim.carving`); defaults to two cells of the
      coarsest grid.
    progress: print a progress line to stderr.

  Returns:
    The scene's :class:`SceneArrays`.
  """
  _checks.check_type("scene", scene, Scene)
  num_samples = _checks.check_static_int("num_samples", num_samples, minimum=1)
  if not reference_distance > 0:
    raise ValueError(f"reference_distance must be > 0, got {reference_distance}")
  objects = scene.objects
  num_objects, num_views = scene.num_objects, scene.num_candidates
  grid, tokens = scene.grid_size, scene.token_grid
  geometry = live.cube_geometry(scene)
  if static_margin is None:
    static_margin = 2.0 * float(geometry.cell_size.max())
  if not static_margin >= 0:
    raise ValueError(f"static_margin must be >= 0, got {static_margin}")
  samples = surface_samples(scene, num_samples=num_samples)

  evidence = np.zeros((num_views, num_objects, tokens ** 3), np.float32)
  free_bits = np.zeros((num_views, num_objects, grid ** 3 // 8), np.uint8)
  observed = np.zeros((num_views, num_objects, num_samples), bool)
  views = np.flatnonzero(scene.valid)
  meter = _Progress(f"precompute {scene.setting}", len(views), progress)
  for done, view in enumerate(views):
    row = live.render_observation(scene, scene.camera(int(view)), samples,
                       reference_distance=reference_distance, static_margin=static_margin,
                       geometry=geometry)
    evidence[view], free_bits[view], observed[view] = row.evidence, row.free_bits, row.observed
    meter.update(done + 1)
  meter.close()

  true_occupancy = np.stack([obj.occupancy.reshape(-1) for obj in objects])
  return SceneArrays(
      positions=jnp.asarray(scene.positions, jnp.float32),
      cameras=scene.cameras,
      valid=jnp.asarray(scene.valid),
      evidence=jnp.asarray(evidence),
      free_bits=jnp.asarray(free_bits),
      token_centers=jnp.asarray(np.stack([obj.token_centers for obj in objects])),
      token_size=jnp.asarray(geometry.token_size),
      cube_origin=jnp.asarray(geometry.origin),
      cell_size=jnp.asarray(geometry.cell_size),
      samples=jnp.asarray(samples),
      observed=jnp.asarray(observed),
      true_occupancy=jnp.asarray(true_occupancy),
      object_centers=jnp.asarray(np.stack([obj.center for obj in objects]).astype(np.float32)),
      target=jnp.asarray(scene.target, jnp.float32),
      ell=jnp.asarray(scene.ell, jnp.float32),
      metric=scene.metric, grid_size=grid, token_grid=tokens,
      occluder_boxes=jnp.asarray(_occluding_boxes(scene, geometry.token_size)))
