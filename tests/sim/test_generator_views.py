"""What a generator sees (crops rendered by Embree) and the procedural training solids."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import matisse_jax as mj
from matisse_jax.sim import shapes
from matisse_jax.sim.scene import box_mesh
from matisse_jax.sim.generator_views import crop_camera, generator_view
from matisse_jax.sim.render import Raycaster, render_camera


def _camera(position, target=(0.0, 0.0, 0.0), size=(96, 80)):
  width, height = size
  k = mj.pinhole_intrinsics(width, height, fov_x_deg=60.0)
  batch = mj.cameras_looking_at(np.asarray([position], np.float32), np.asarray(target, np.float32),
                                intrinsics=k, width=width, height=height)
  return mj.Camera(intrinsics=batch.intrinsics[0], world_from_camera=batch.world_from_camera[0],
                   width=width, height=height)


CUBE_CENTER, CUBE_EDGE = np.zeros(3), 0.4
OBJECT = box_mesh([-0.15, -0.1, -0.12], [0.15, 0.1, 0.12])


def test_the_crop_is_the_real_image_resampled_at_its_pixels():
  # Reference: render the real camera, read the pixel under each crop pixel's centre.
  camera = _camera((0.9, 0.4, 0.5))
  raycaster = Raycaster([OBJECT])
  view = generator_view(raycaster, camera, object_id=0, cube_center=CUBE_CENTER,
                        cube_edge=CUBE_EDGE, size=32)
  full = render_camera(raycaster, camera)
  _, real_uv = crop_camera(camera, CUBE_CENTER, CUBE_EDGE, size=32)
  col, row = np.floor(real_uv[..., 0]).astype(int), np.floor(real_uv[..., 1]).astype(int)
  inside = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
  expected_mask = np.zeros_like(inside)
  expected_mask[inside] = full.object_id[row[inside], col[inside]] == 0
  np.testing.assert_array_equal(view.mask, expected_mask)
  assert view.mask.mean() > 0.1
  np.testing.assert_allclose(view.depth[view.mask] * CUBE_EDGE,
                             full.depth[row[view.mask], col[view.mask]], rtol=1e-5)
  assert np.all(view.depth[~view.mask] == 0) and np.all(view.known == inside)


def test_occluded_and_out_of_image_pixels_are_unknown():
  camera = _camera((1.0, 0.0, 0.0))
  wall = box_mesh([0.5, -0.05, -0.3], [0.55, 0.3, 0.3])  # hides the object's +y half
  view = generator_view(Raycaster([OBJECT, wall]), camera, object_id=0,
                        cube_center=CUBE_CENTER, cube_edge=CUBE_EDGE, size=32)
  clear = generator_view(Raycaster([OBJECT]), camera, object_id=0, cube_center=CUBE_CENTER,
                         cube_edge=CUBE_EDGE, size=32)
  hidden = clear.mask & ~view.mask
  assert hidden.sum() > 20 and not view.known[hidden].any()
  assert view.known[view.mask].all() and view.mask.sum() < clear.mask.sum()
  # Looking away to one side: the crop runs off the real image, those pixels are unknown.
  side = _camera((1.0, 0.0, 0.0), target=(0.0, 0.6, 0.0), size=(64, 64))
  edge = generator_view(Raycaster([OBJECT]), side, object_id=0, cube_center=CUBE_CENTER,
                        cube_edge=CUBE_EDGE, size=32)
  assert 0 < edge.known.mean() < 1


def test_the_crop_pose_is_the_camera_in_the_canonical_frame():
  camera = _camera((0.9, 0.4, 0.5))
  center = np.array([0.1, -0.2, 0.3])
  view = generator_view(Raycaster([OBJECT.copy().apply_translation(center)]), camera,
                        object_id=0, cube_center=center, cube_edge=CUBE_EDGE)
  pose = np.asarray(camera.world_from_camera)
  np.testing.assert_allclose(view.world_from_camera[:3, :3], pose[:3, :3], atol=1e-6)
  np.testing.assert_allclose(view.world_from_camera[:3, 3], (pose[:3, 3] - center) / CUBE_EDGE,
                             atol=1e-5)
  # A camera inside the cube's corners: the crop falls back to the whole image.
  near = generator_view(Raycaster([OBJECT]), _camera((0.25, 0.0, 0.0)), object_id=0,
                        cube_center=CUBE_CENTER, cube_edge=CUBE_EDGE, size=32)
  assert near.mask.any() and np.isfinite(near.intrinsics).all()
  with pytest.raises(ValueError, match="cube_edge"):
    generator_view(Raycaster([OBJECT]), camera, object_id=0, cube_center=center, cube_edge=0.0)


@settings(max_examples=6)
@given(st.integers(0, 2 ** 31 - 1), st.floats(0.05, 0.4))
def test_procedural_solids_are_closed_sized_and_seeded(seed, size):
  mesh, description = shapes.procedural_mesh(np.random.default_rng(seed), size=size)
  assert mesh.is_watertight and description
  assert float(np.max(mesh.extents)) == pytest.approx(size, rel=1e-6)
  np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-6 * size)
  again, _ = shapes.procedural_mesh(np.random.default_rng(seed), size=size)
  np.testing.assert_array_equal(mesh.vertices, again.vertices)
