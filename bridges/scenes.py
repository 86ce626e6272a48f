"""Small, deterministic inputs for the reference generator and the torch-in-the-loop planner.

Shipped so that both the tests and :mod:`bridges.gpu_check` use the same
inputs (shipped code never imports ``tests``):

* :func:`views_on_a_circle`: a :class:`~bridges.ViewBatch` of V seeded
  random images on a circle around the canonical cube, looking at its
  centre;
* :func:`candidate_cameras`: :data:`NUM_CANDIDATES` candidate cameras on a
  spherical cap around the origin, for :func:`bridges.plan_with_generator`;
* :func:`candidate_images` and :func:`render`: one fixed random image per
  candidate (the planner's ``render`` callback).

The images are noise, not renderings of a scene: they exercise the code
paths (shapes, devices, determinism), nothing more.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

import matisse_jax as mj
from bridges.protocol import ViewBatch

NUM_CANDIDATES = 10
"""Candidates of :func:`candidate_cameras` and :func:`candidate_images`."""
IMAGE_SIZE = 64
"""Edge (pixels) of the candidates' square images."""


def views_on_a_circle(num_views: int, *, radius: float = 1.5, size: int = IMAGE_SIZE,
                      fov: float = 40.0, seed: int = 0, masks: bool = False) -> ViewBatch:
  """V views on a circle around the canonical cube, looking at its centre.

  Args:
    num_views: V.
    radius: radius (metres) of the circle, at height 0.5 m.
    size: image edge S (pixels).
    fov: horizontal field of view (degrees).
    seed: seed of the random images (``torch.Generator``; the global RNG is
      untouched).
    masks: also give all-True masks.

  Returns:
    A :class:`~bridges.ViewBatch`: images [V, 3, S, S] float32 uniform in
    [0, 1), world_from_camera [V, 4, 4], intrinsics [V, 3, 3], masks
    [V, S, S] bool or None, frames [V] = 0 .. V - 1.
  """
  angles = np.linspace(0.0, 2.0 * np.pi, num_views, endpoint=False)
  eyes = np.stack([radius * np.cos(angles), radius * np.sin(angles),
                   np.full(num_views, 0.5)], axis=-1).astype(np.float32)
  poses = np.array(mj.look_at(eyes, np.zeros(3, np.float32)))
  intrinsics = np.broadcast_to(np.array(mj.pinhole_intrinsics(size, size, fov_x_deg=fov)),
                               (num_views, 3, 3)).copy()
  generator = torch.Generator().manual_seed(seed)
  images = torch.rand(num_views, 3, size, size, generator=generator)
  mask = torch.ones(num_views, size, size, dtype=torch.bool) if masks else None
  return ViewBatch(images=images, world_from_camera=torch.from_numpy(poses),
                   intrinsics=torch.from_numpy(intrinsics), masks=mask,
                   frames=torch.arange(num_views))


def candidate_cameras() -> mj.Camera:
  """:data:`NUM_CANDIDATES` cameras on an 80 degree cap (radius 0.6 m) looking at the origin.

  Returns:
    A :class:`matisse_jax.Camera` of batch shape [N], N =
    :data:`NUM_CANDIDATES`, with :data:`IMAGE_SIZE` square images and a 50
    degree horizontal field of view.
  """
  positions = mj.spherical_cap_positions(center=np.zeros(3), radius=0.6, half_angle_deg=80.0,
                                         count=NUM_CANDIDATES)
  intrinsics = mj.pinhole_intrinsics(IMAGE_SIZE, IMAGE_SIZE, fov_x_deg=50.0)
  return mj.cameras_looking_at(positions, np.zeros(3), intrinsics=intrinsics, width=IMAGE_SIZE,
                               height=IMAGE_SIZE)


@functools.cache
def candidate_images() -> np.ndarray:
  """[N, 3, S, S] float32 images in [0, 1), one per candidate (seed 0; one shared array)."""
  return np.random.default_rng(0).random((NUM_CANDIDATES, 3, IMAGE_SIZE, IMAGE_SIZE),
                                         dtype=np.float32)


def render(index: int) -> torch.Tensor:
  """The planner's ``render`` callback: candidate ``index``'s image, [3, S, S] float32.

  The tensor shares memory with :func:`candidate_images` (no copy).
  """
  return torch.from_numpy(candidate_images()[index])


def ball_depth_views(num_views: int, *, radius: float = 0.35, distance: float = 2.0,
                     size: int = 64, elevation: float = 0.5) -> ViewBatch:
  """V depth views of a ball in the canonical cube, ray-cast analytically (no simulator).

  The input of :class:`bridges.LearnedGenerator` for a fixed case: cameras
  on a circle of ``distance`` (cube edges) at height ``elevation``, looking
  at the centre, each an S x S crop whose focal length puts ``[-0.5, 0.5]``
  at unit distance across the image; depths are the z-depth of a ball of
  ``radius`` at the origin, masks where a ray hits it, every pixel known.

  Returns:
    A :class:`~bridges.ViewBatch` with ``depths``, ``masks`` and ``known``.
  """
  angles = np.linspace(0.0, 2.0 * np.pi, num_views, endpoint=False)
  eyes = np.stack([distance * np.cos(angles), distance * np.sin(angles),
                   np.full(num_views, elevation)], axis=-1).astype(np.float32)
  poses = np.array(mj.look_at(eyes, np.zeros(3, np.float32)), np.float64)
  focal = size * 0.5 / (0.5 / distance * 1.8)
  k = np.array([[focal, 0.0, size / 2], [0.0, focal, size / 2], [0.0, 0.0, 1.0]])
  pixels = np.arange(size) + 0.5
  x, y = np.meshgrid((pixels - k[0, 2]) / focal, (pixels - k[1, 2]) / focal)
  local = np.stack([x, y, np.ones_like(x)], axis=-1)  # z = 1
  depths, masks = [], []
  for pose in poses:
    directions = local @ pose[:3, :3].T
    origin = pose[:3, 3]
    # |o + t d|^2 = r^2 with t the z-depth (d has camera z = 1).
    a = np.einsum("hwi,hwi->hw", directions, directions)
    b = 2.0 * directions @ origin
    c = origin @ origin - radius ** 2
    disc = b * b - 4 * a * c
    hit = disc > 0
    depth = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0.0))) / (2 * a), 0.0)
    depths.append(depth)
    masks.append(hit)
  depth = torch.from_numpy(np.stack(depths).astype(np.float32))
  mask = torch.from_numpy(np.stack(masks))
  return ViewBatch(images=depth[:, None].expand(-1, 3, -1, -1).clamp(0, 1).contiguous(),
                   world_from_camera=torch.from_numpy(poses.astype(np.float32)),
                   intrinsics=torch.from_numpy(np.broadcast_to(k, (num_views, 3, 3))
                                               .astype(np.float32).copy()),
                   masks=mask, frames=torch.arange(num_views), depths=depth,
                   known=torch.ones_like(mask))
