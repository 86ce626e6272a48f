"""Live observation of an arbitrary camera pose (host side, Embree).

:func:`matisse_jax.sim.precompute` reduces every *candidate* view to arrays
once per scene. A continuous pose (a refined view, a robot's camera) is not
among them, so :func:`observe` renders it on demand and reduces it with the
same code, to the same three quantities as one row of
:class:`~matisse_jax.sim.SceneArrays`: the geometric stand-in evidence
[O, Q], the packed free cells [O, G^3 / 8] and the observed true surface
samples [O, S]. :func:`~matisse_jax.sim.precompute` calls :func:`observe` for
every valid candidate, so the live observation of a candidate equals its
precomputed row bit for bit.

What is a stand-in: the evidence is the geometric model of
:mod:`matisse_jax.sim.evidence`, not a generator's cross-attention.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from matisse_jax.camera import Camera
from matisse_jax.sim import carving, evidence as evidence_lib, render as render_lib
from matisse_jax.sim.scene import Scene


@dataclasses.dataclass(frozen=True, eq=False)
class ViewObservation:
  """One view reduced to what an episode needs (NumPy arrays, host side).

  O objects, Q tokens per object, G^3 cells per object, S surface samples
  per object.

  Attributes:
    evidence: [O, Q] float32 geometric evidence ``M_v[q]``.
    free_bits: [O, G^3 / 8] uint8 packed cells the view proves empty.
    observed: [O, S] bool true surface samples the view observes (ground
      truth: coverage and the Oracle only).
  """

  evidence: np.ndarray  # [O, Q]
  free_bits: np.ndarray  # [O, G^3 / 8]
  observed: np.ndarray  # [O, S]


@dataclasses.dataclass(frozen=True, eq=False)
class CubeGeometry:
  """The canonical cubes of a scene's objects, as the reductions use them.

  Attributes:
    origin: [O, 3] float32 minimum corner of each cube.
    cell_size: [O] float32 cell edge of the G^3 grid.
    token_size: [O] float32 token edge.
    corners: [O * 8, 3] float64 cube corners (the cast window).
  """

  origin: np.ndarray  # [O, 3]
  cell_size: np.ndarray  # [O]
  token_size: np.ndarray  # [O]
  corners: np.ndarray  # [O * 8, 3]


def cube_geometry(scene: Scene) -> CubeGeometry:
  """The :class:`CubeGeometry` of ``scene`` (as stored in its SceneArrays)."""
  if not isinstance(scene, Scene):
    raise ValueError(f"scene must be a Scene, got {type(scene).__name__}")
  objects = scene.objects
  grid = scene.grid_size
  cell_size = np.array([obj.edge / grid for obj in objects], np.float32)
  origin = np.stack([np.asarray(obj.center, np.float64) - obj.edge / 2 for obj in objects])
  token_size = np.array([obj.token_size for obj in objects], np.float32)
  return CubeGeometry(origin=origin.astype(np.float32), cell_size=cell_size,
                      token_size=token_size, corners=scene.cube_corners())


def default_static_margin(scene: Scene) -> float:
  """Two cells of the coarsest grid: the default depth behind static geometry."""
  return 2.0 * float(cube_geometry(scene).cell_size.max())


def observe(scene: Scene, camera: Camera, samples, *,
            reference_distance: float = evidence_lib.DEFAULT_REFERENCE_DISTANCE,
            static_margin: float | None = None,
            geometry: CubeGeometry | None = None) -> ViewObservation:
  """Renders one camera of ``scene`` and reduces it to a :class:`ViewObservation`.

  Only the pixels where some object's canonical cube projects are cast; the
  evidence, the carving and the observed samples depend on nothing else.

  Args:
    scene: a :class:`~matisse_jax.sim.Scene`.
    camera: an unbatched :class:`~matisse_jax.Camera` of the scene's image
      size (any pose; e.g. ``scene.camera(view)`` or a refined view).
    samples: [O, S, 3] true surface samples
      (:func:`~matisse_jax.sim.surface_samples`, or ``arrays.samples``).
    reference_distance: ``d_ref`` of the geometric evidence (metres).
    static_margin: depth behind static geometry that cannot hold an object
      (see :mod:`matisse_jax.sim.carving`); defaults to
      :func:`default_static_margin`.
    geometry: the scene's :func:`cube_geometry`, to skip recomputing it.

  Returns:
    The view's :class:`ViewObservation`.
  """
  if not isinstance(scene, Scene):
    raise ValueError(f"scene must be a Scene, got {type(scene).__name__}")
  if not isinstance(camera, Camera) or camera.batch_shape != ():
    raise ValueError("camera must be an unbatched Camera")
  if (camera.width, camera.height) != (scene.width, scene.height):
    raise ValueError(f"camera must have the scene's image size {scene.width}x{scene.height}, "
                     f"got {camera.width}x{camera.height}")
  samples = np.asarray(samples, np.float32)
  if samples.ndim != 3 or samples.shape[0] != scene.num_objects or samples.shape[2] != 3:
    raise ValueError(f"samples must have shape ({scene.num_objects}, S, 3), "
                     f"got {samples.shape}")
  if not reference_distance > 0:
    raise ValueError(f"reference_distance must be > 0, got {reference_distance}")
  geometry = cube_geometry(scene) if geometry is None else geometry
  if static_margin is None:
    static_margin = 2.0 * float(geometry.cell_size.max())
  if not static_margin >= 0:
    raise ValueError(f"static_margin must be >= 0, got {static_margin}")
  num_objects = scene.num_objects
  origin_j, cell_j, token_j = (jnp.asarray(a) for a in (geometry.origin, geometry.cell_size,
                                                         geometry.token_size))
  window = render_lib.cube_window(camera, geometry.corners)
  obs = scene.render(camera, window=window)
  free_bits = np.asarray(carving.view_free_cells(
      camera, obs.depth, obs.object_id, origin_j, cell_j, float(static_margin),
      grid_size=scene.grid_size, num_objects=num_objects))
  evidence = np.asarray(evidence_lib.view_evidence(
      camera, np.nan_to_num(obs.points), obs.object_id, obs.cos_incidence, origin_j, token_j,
      token_grid=scene.token_grid, num_objects=num_objects,
      reference_distance=reference_distance))
  observed = evidence_lib.observed_samples(obs.points, obs.object_id, samples,
                                           geometry.cell_size)
  return ViewObservation(evidence=evidence, free_bits=free_bits, observed=observed)
