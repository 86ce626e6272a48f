"""Cameras: look_at is a proper rotation with OpenCV axes; projection matches NumPy."""

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given

import matisse_jax as mj
from matisse_jax import Camera, look_at, make_camera, pinhole_intrinsics, project
from matisse_jax import refine

vectors = st.tuples(*[st.floats(-2.0, 2.0)] * 3)


def _numpy_project(k, pose, points):
  local = (points - pose[:3, 3]) @ pose[:3, :3]
  return np.stack([k[0, 0] * local[:, 0] / local[:, 2] + k[0, 2],
                   k[1, 1] * local[:, 1] / local[:, 2] + k[1, 2]], -1), local[:, 2]


@given(eye=vectors, target=vectors)
def test_look_at_is_a_rotation_pointing_at_the_target(eye, target):
  eye, target = np.asarray(eye, np.float32), np.asarray(target, np.float32)
  if np.linalg.norm(target - eye) < 1e-2:
    return
  pose = np.asarray(look_at(eye, target), np.float64)
  rotation = pose[:3, :3]
  np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-5)
  assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-5)
  forward = (target - eye) / np.linalg.norm(target - eye)
  np.testing.assert_allclose(rotation[:, 2], forward, atol=1e-5)
  np.testing.assert_allclose(pose[:3, 3], eye, atol=1e-6)
  np.testing.assert_allclose(pose[3], [0, 0, 0, 1])


def test_world_up_is_screen_up_and_right_is_right():
  pose = look_at(np.array([1.0, 0.0, 0.0]), np.zeros(3))
  camera = make_camera(pinhole_intrinsics(64, 64, fov_x_deg=90.0), pose, width=64, height=64)
  pixels, depth = project(camera, jnp.array([[0.0, 0.0, 0.2], [0.0, 0.2, 0.0]]))
  assert pixels[0, 1] < 32  # +z (up) is above the centre: v points down
  # Looking along -x with z up, +y lies to the camera's right.
  assert pixels[1, 0] > 32
  np.testing.assert_allclose(depth, [1.0, 1.0], atol=1e-6)


def test_up_parallel_to_the_view_direction_still_gives_a_rotation():
  pose = np.asarray(look_at(np.array([0.0, 0.0, 2.0]), np.zeros(3)))
  np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-6)
  np.testing.assert_allclose(pose[:3, 2], [0, 0, -1], atol=1e-6)


@given(eye=vectors, seed=st.integers(0, 1000))
def test_project_matches_numpy(eye, seed):
  eye = np.asarray(eye, np.float32)
  if np.linalg.norm(eye) < 0.5:
    return
  rng = np.random.default_rng(seed)
  points = rng.uniform(-0.2, 0.2, (16, 3)).astype(np.float32)
  k = np.asarray(pinhole_intrinsics(128, 96, fov_x_deg=70.0))
  pose = np.asarray(look_at(eye, np.zeros(3)))
  camera = make_camera(k, pose, width=128, height=96)
  pixels, depth = project(camera, points)
  expected_pixels, expected_depth = _numpy_project(k.astype(np.float64), pose.astype(np.float64),
                                                   points.astype(np.float64))
  np.testing.assert_allclose(depth, expected_depth, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(pixels, expected_pixels, rtol=1e-3, atol=1e-2)


def test_camera_inverse_and_batching():
  eyes = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 1.0], [-1.0, -1.0, 0.5]], np.float32)
  cameras = make_camera(pinhole_intrinsics(32, 32, fov_x_deg=60.0),
                        look_at(eyes, np.zeros(3)), width=32, height=32)
  assert cameras.batch_shape == (3,)
  assert cameras.intrinsics.shape == (3, 3, 3)
  identity = np.einsum("nij,njk->nik", np.asarray(cameras.camera_from_world),
                       np.asarray(cameras.world_from_camera))
  np.testing.assert_allclose(identity, np.broadcast_to(np.eye(4), (3, 4, 4)), atol=1e-5)
  np.testing.assert_allclose(cameras.center, eyes)
  # Camera is a pytree whose sizes are static: jit sees them as Python ints.
  leaves, treedef = jax.tree_util.tree_flatten(cameras)
  assert len(leaves) == 2
  rebuilt = jax.tree_util.tree_unflatten(treedef, leaves)
  assert isinstance(rebuilt, Camera) and rebuilt.width == 32
  widths = jax.jit(lambda c: jnp.zeros(c.width))(cameras)
  assert widths.shape == (32,)


def test_bad_camera_inputs_raise():
  k = pinhole_intrinsics(32, 32, fov_x_deg=60.0)
  pose = look_at(np.array([1.0, 0.0, 0.0]), np.zeros(3))
  with pytest.raises(ValueError, match="intrinsics"):
    make_camera(np.eye(4), pose, width=32, height=32)
  with pytest.raises(ValueError, match="world_from_camera"):
    make_camera(k, np.eye(3), width=32, height=32)
  with pytest.raises(ValueError, match="world_from_camera"):
    make_camera(k, np.full((4, 4), np.nan), width=32, height=32)
  with pytest.raises(ValueError, match="intrinsics"):
    make_camera(np.full((3, 3), np.inf), pose, width=32, height=32)
  with pytest.raises(ValueError, match="focal"):
    make_camera(np.diag([0.0, 1.0, 1.0]), pose, width=32, height=32)
  with pytest.raises(ValueError, match="width"):
    make_camera(k, pose, width=0, height=32)
  with pytest.raises(ValueError, match="eye and target"):
    look_at(np.zeros(3), np.zeros(3))
  with pytest.raises(ValueError, match="eye"):
    look_at(np.zeros(2), np.zeros(3))
  with pytest.raises(ValueError, match="fov_x_deg"):
    pinhole_intrinsics(32, 32, fov_x_deg=180.0)
  # Under jit the value checks are skipped and a result is still defined.
  pose = jax.jit(look_at)(jnp.zeros(3), jnp.zeros(3))
  assert pose.shape == (4, 4)


def test_look_at_is_differentiable_and_the_old_name_is_a_deprecated_alias():
  eye, target = jnp.array([0.3, -0.2, 0.9]), jnp.zeros(3)
  grad = jax.jacfwd(lambda e: mj.look_at(e, target))(eye)
  assert np.all(np.isfinite(np.asarray(grad)))
  above = jax.jacfwd(lambda e: mj.look_at(e, target))(jnp.array([0.0, 0.0, 1.0]))  # fallback up
  assert np.all(np.isfinite(np.asarray(above)))
  with pytest.warns(DeprecationWarning, match="look_at"):
    old = refine.look_at_pose(eye, target)
  np.testing.assert_array_equal(old, mj.look_at(eye, target))


def test_a_batched_camera_indexes_like_an_array():
  k = pinhole_intrinsics(32, 32, fov_x_deg=60.0)
  eyes = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 2.0]])
  cameras = make_camera(jnp.broadcast_to(k, (3, 3, 3)), look_at(eyes, jnp.zeros(3)),
                        width=32, height=32)
  assert cameras.batch_shape == (3,) and len(cameras) == 3
  one = cameras[1]
  assert one.batch_shape == () and (one.width, one.height) == (32, 32)
  np.testing.assert_array_equal(one.center, eyes[1])
  np.testing.assert_array_equal(jax.jit(lambda c, i: c[i].center)(cameras, 2), eyes[2])
  assert cameras[jnp.array([True, False, True])].batch_shape == (2,)
  with pytest.raises(TypeError, match="unbatched"):
    one[0]


def test_an_unbatched_camera_for_the_batched_function_names_the_fix():
  k = pinhole_intrinsics(32, 32, fov_x_deg=60.0)
  camera = make_camera(k, look_at(jnp.array([1.0, 0.0, 0.0]), jnp.zeros(3)), width=32, height=32)
  with pytest.raises(ValueError, match="use visible_tokens for one camera"):
    mj.visible_tokens_batched(camera, jnp.zeros((1, 3)), jnp.ones(1, bool), token_size=0.1)
  with pytest.raises(ValueError, match=r"\[O, Q, 3\]"):
    mj.scene_gains(camera, jnp.zeros((4, 3)), jnp.ones((1, 4), bool), jnp.ones((1, 4)),
                   jnp.ones(1, bool), token_size=0.1)
