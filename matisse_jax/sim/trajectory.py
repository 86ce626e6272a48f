"""Posed frame sequences around an object (the Stream3D keyframe protocol).

A spiral trajectory of ``F`` frames on a sphere around the object: the
azimuth turns ``turns`` times while the elevation goes linearly from
``elevation_deg[0]`` to ``elevation_deg[1]``; every camera looks at the
object's centre. The frames become the candidate set of a :class:`Scene`
(setting ``"object"``), so :func:`~matisse_jax.sim.precompute` renders each
frame once and keyframe selection runs on the same arrays as an episode.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from matisse_jax import _checks
from matisse_jax.sim import scene as scene_lib

DEFAULT_NUM_FRAMES = 96
DEFAULT_RADIUS = 0.6
DEFAULT_TURNS = 3.0
DEFAULT_ELEVATION_DEG = (60.0, -30.0)


def spiral_positions(center, *, radius: float = DEFAULT_RADIUS,
                     num_frames: int = DEFAULT_NUM_FRAMES, turns: float = DEFAULT_TURNS,
                     elevation_deg: tuple[float, float] = DEFAULT_ELEVATION_DEG) -> np.ndarray:
  """[F, 3] float32 camera centres of a spiral around ``center``.

  Frame ``i`` (of ``F``) has azimuth ``2 pi turns i / F`` and elevation
  ``e0 + (e1 - e0) i / (F - 1)``, at distance ``radius`` from ``center``.

  Args:
    center: [3] the point the spiral winds around (metres).
    radius: distance of every frame from ``center`` (> 0).
    num_frames: F (>= 2).
    turns: full azimuth turns over the sequence (> 0).
    elevation_deg: (first, last) elevation in degrees, each in (-90, 90).

  Returns:
    [F, 3] float32 positions.
  """
  center = np.asarray(center, np.float64)
  if center.shape != (3,) or not np.all(np.isfinite(center)):
    raise ValueError(f"center must be a finite [3] point, got {center!r}")
  num_frames = _checks.check_static_int("num_frames", num_frames, minimum=2)
  if not (np.isfinite(radius) and radius > 0):
    raise ValueError(f"radius must be > 0, got {radius}")
  if not (np.isfinite(turns) and turns > 0):
    raise ValueError(f"turns must be > 0, got {turns}")
  first, last = (float(e) for e in elevation_deg)
  if not all(-90.0 < e < 90.0 for e in (first, last)):
    raise ValueError(f"elevation_deg must lie in (-90, 90), got {elevation_deg}")
  index = np.arange(num_frames, dtype=np.float64)
  azimuth = 2.0 * np.pi * turns * index / num_frames
  elevation = np.deg2rad(first + (last - first) * index / (num_frames - 1))
  offsets = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                      np.sin(elevation)], axis=-1)
  return (center + radius * offsets).astype(np.float32)


def trajectory_scene(mesh, *, num_frames: int = DEFAULT_NUM_FRAMES,
                     radius: float = DEFAULT_RADIUS, turns: float = DEFAULT_TURNS,
                     elevation_deg: tuple[float, float] = DEFAULT_ELEVATION_DEG,
                     **options) -> scene_lib.Scene:
  """The single-object setting with a spiral of posed frames as its candidates.

  Args:
    mesh: a YCB object name, a mesh path, or a ``trimesh.Trimesh``.
    num_frames: F, frames of the spiral (the Stream3D protocol uses >= 96).
    radius: distance of the frames from the object's centre (metres).
    turns: azimuth turns of the spiral.
    elevation_deg: (first, last) elevation of the spiral.
    **options: ``width``, ``height``, ``fov_x_deg``, ``grid_size``,
      ``token_grid``, ``min_distance``, ``ell`` and ``seed`` of
      :func:`~matisse_jax.sim.object_scene`.

  Returns:
    A :class:`~matisse_jax.sim.Scene` (setting ``"object"``) whose candidate
    ``i`` is frame ``i`` of the spiral.
  """
  base = scene_lib.object_scene(mesh, **options)
  positions = spiral_positions(base.target, radius=radius, num_frames=num_frames, turns=turns,
                               elevation_deg=elevation_deg)
  intrinsics = base.cameras.intrinsics[0]
  fov_x_deg = float(np.rad2deg(2 * np.arctan(0.5 * base.width / float(intrinsics[0, 0]))))
  cameras = scene_lib.cameras_at(positions, base.target, width=base.width, height=base.height,
                                 fov_x_deg=fov_x_deg)
  valid = scene_lib.candidate_validity(positions, base.objects, base.static_boxes, base.bounds,
                                       base.min_distance)
  return dataclasses.replace(base, positions=positions, cameras=cameras, valid=valid)
