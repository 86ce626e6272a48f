"""Visibility: against the exact cube rendering, a plain NumPy version of the
same algorithm, and the geometric invariants of occlusion."""

import functools

import chex
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given

from tests.reference.visibility import (exact_visible_tokens, f1_score,
                                        footprint_visible_numpy)
from matisse_jax.camera import Camera, look_at, make_camera, pinhole_intrinsics
from matisse_jax.sim.voxelize import load_mesh, voxelize
from matisse_jax.visibility import exposed_tokens, visible_tokens, visible_tokens_batched

WIDTH = HEIGHT = 256
INTRINSICS = pinhole_intrinsics(WIDTH, HEIGHT, fov_x_deg=60.0)


def _cube_grid_offsets(per_axis=3, size=1.0):
  axis = np.linspace(-size / 2, size / 2, per_axis)
  grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
  return grid[np.linalg.norm(grid, axis=1) > 1e-6]  # the centre lies inside the object


def _grid_tokens(occupancy, origin, size):
  """Token centres [T^3, 3] of an occupancy grid [T, T, T] with cell edge ``size``."""
  t = occupancy.shape[0]
  axis = (np.arange(t) + 0.5) * size
  grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
  return (grid + np.asarray(origin)).astype(np.float32), occupancy.reshape(-1)


def _camera(eye, target):
  pose = look_at(jnp.asarray(eye, jnp.float32), jnp.asarray(target, jnp.float32))
  return make_camera(INTRINSICS, pose, width=WIDTH, height=HEIGHT), np.asarray(pose)


@functools.lru_cache(maxsize=None)
def _ycb_case(name):
  obj = voxelize(load_mesh(name))
  eyes = obj.center + _cube_grid_offsets()
  poses = look_at(jnp.asarray(eyes), jnp.asarray(obj.center))
  cameras = make_camera(INTRINSICS, poses, width=WIDTH, height=HEIGHT)
  # Interior tokens can never be hit first; dropping them keeps the exact
  # rendering identical and makes it cheaper.
  occupied = np.asarray(exposed_tokens(jnp.asarray(obj.token_occupancy))).reshape(-1)
  truth = np.stack([
      exact_visible_tokens(INTRINSICS, pose, WIDTH, HEIGHT, obj.token_centers, occupied,
                           obj.token_size) for pose in np.asarray(poses)])
  return obj, cameras, np.asarray(poses), occupied, truth


@pytest.mark.parametrize("name", ["006_mustard_bottle", "030_fork", "065-a_cups"])
def test_f1_against_exact_rendering_on_ycb_meshes(name):
  obj, cameras, _, occupied, truth = _ycb_case(name)
  predicted = np.asarray(visible_tokens_batched(cameras, obj.token_centers, occupied,
                                                token_size=obj.token_size))
  assert f1_score(predicted, truth) >= 0.90


def test_interior_tokens_do_not_change_exact_visibility():
  obj, _, poses, surface, truth = _ycb_case("006_mustard_bottle")
  full = obj.occupied_tokens
  assert np.count_nonzero(full) > np.count_nonzero(surface)  # the test is not vacuous
  for index in (0, 7, 20):
    with_interior = exact_visible_tokens(INTRINSICS, poses[index], WIDTH, HEIGHT,
                                         obj.token_centers, full, obj.token_size)
    np.testing.assert_array_equal(with_interior, truth[index])


def test_interior_tokens_do_not_change_fast_visibility_much():
  obj, cameras, _, surface, _ = _ycb_case("006_mustard_bottle")
  fast = functools.partial(visible_tokens_batched, cameras, obj.token_centers,
                           token_size=obj.token_size)
  assert f1_score(fast(obj.occupied_tokens), fast(surface)) >= 0.99


def test_equals_numpy_version_of_the_same_algorithm():
  obj, cameras, poses, occupied, _ = _ycb_case("065-a_cups")
  predicted = np.asarray(visible_tokens_batched(cameras, obj.token_centers, occupied,
                                                token_size=obj.token_size))
  reference = np.stack([
      footprint_visible_numpy(INTRINSICS, pose, WIDTH, HEIGHT, obj.token_centers, occupied,
                              obj.token_size) for pose in poses])
  # Identical up to rare float ties at cell borders.
  assert np.count_nonzero(predicted != reference) <= 0.002 * predicted.size


def test_max_occupied_compaction_gives_the_same_result():
  obj, cameras, _, occupied, _ = _ycb_case("030_fork")
  full = visible_tokens_batched(cameras, obj.token_centers, occupied, token_size=obj.token_size)
  compact = visible_tokens_batched(cameras, obj.token_centers, occupied,
                                   token_size=obj.token_size,
                                   max_occupied=int(occupied.sum()) + 3)
  np.testing.assert_array_equal(full, compact)
  # visible_tokens takes a batched camera too, with the same result.
  np.testing.assert_array_equal(
      visible_tokens(cameras, obj.token_centers, occupied, token_size=obj.token_size), full)


def test_max_occupied_smaller_than_count_is_rejected():
  obj, cameras, _, occupied, _ = _ycb_case("030_fork")
  with pytest.raises(ValueError, match="max_occupied"):
    visible_tokens_batched(cameras, obj.token_centers, occupied, token_size=obj.token_size,
                           max_occupied=int(occupied.sum()) - 1)


def _solid_sphere(t=16, radius=7.0):
  idx = np.arange(t) + 0.5 - t / 2
  grid = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), -1)
  return np.linalg.norm(grid, axis=-1) <= radius


@pytest.mark.parametrize("direction", [(1, 0, 0), (1, 1, 1), (-0.3, 0.8, -0.5), (0, 0, -1)])
def test_no_far_side_tokens_of_a_solid_sphere(direction):
  size = 0.01
  points, occupied = _grid_tokens(_solid_sphere(), origin=(-0.08, -0.08, -0.08), size=size)
  direction = np.asarray(direction, np.float32) / np.linalg.norm(direction)
  camera, _ = _camera(0.4 * direction, np.zeros(3))
  visible = np.asarray(visible_tokens(camera, points, occupied, token_size=size))
  assert np.count_nonzero(visible) > 50
  far_side = (points @ direction) < -size  # beyond the sphere's middle plane
  assert np.count_nonzero(visible & far_side) <= 0.005 * np.count_nonzero(visible)


def test_token_behind_a_wall_is_hidden_and_the_wall_is_seen():
  size = 0.02
  wall = [(0.0, y, z) for y in np.arange(-3, 4) * size for z in np.arange(-3, 4) * size]
  points = np.array(wall + [(-0.2, 0.0, 0.0)], np.float32)
  occupied = np.ones(len(points), bool)
  camera, _ = _camera((0.5, 0.0, 0.0), (-0.2, 0.0, 0.0))
  visible = np.asarray(visible_tokens(camera, points, occupied, token_size=size))
  assert not visible[-1]
  assert visible[len(wall) // 2]  # the wall token on the line of sight
  # Without the wall, the same token is visible.
  alone = np.asarray(visible_tokens(camera, points[-1:], occupied[-1:], token_size=size))
  assert alone[0]


def test_one_object_hides_another_behind_it():
  size = 0.01
  block = np.ones((8, 8, 8), bool)
  near_points, near_occ = _grid_tokens(block, origin=(0.1, -0.04, -0.04), size=size)
  far_points, far_occ = _grid_tokens(block[:4, :4, :4], origin=(-0.1, -0.02, -0.02), size=size)
  points = np.concatenate([near_points, far_points])
  occupied = np.concatenate([near_occ, far_occ])
  camera, _ = _camera((0.6, 0.0, 0.0), (0.0, 0.0, 0.0))
  visible = np.asarray(visible_tokens(camera, points, occupied, token_size=size))
  assert np.count_nonzero(visible[:len(near_points)]) > 0
  assert np.count_nonzero(visible[len(near_points):]) == 0
  alone = np.asarray(visible_tokens(camera, far_points, far_occ, token_size=size))
  assert np.count_nonzero(alone) > 0


@given(
    eye=st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(lambda e: np.linalg.norm(e) > 0.3),
    offset=st.tuples(*[st.floats(-0.05, 0.05)] * 3),
    size=st.floats(0.02, 0.05),  # at least ~2.5 px: the exact rendering sees it too
)
def test_isolated_token_in_view_is_visible(eye, offset, size):
  target = np.asarray(offset, np.float32)
  camera, _ = _camera(eye, (0.0, 0.0, 0.0))
  visible = visible_tokens(camera, target[None], np.ones(1, bool), token_size=size)
  assert bool(visible[0])


def test_nothing_behind_the_camera_or_outside_the_image_is_visible():
  size = 0.02
  rng = np.random.default_rng(0)
  points = rng.uniform(-1.0, 1.0, (400, 3)).astype(np.float32)
  occupied = np.ones(len(points), bool)
  camera, pose = _camera((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))
  visible = np.asarray(visible_tokens(camera, points, occupied, token_size=size))
  truth = exact_visible_tokens(INTRINSICS, pose, WIDTH, HEIGHT, points, occupied, size)
  behind = points[:, 0] <= 0
  assert not np.any(visible & behind)
  # Outside the image: the cube's whole projection misses it.
  local = (points - pose[:3, 3]) @ pose[:3, :3]
  k = np.asarray(INTRINSICS)
  reach = size * np.sqrt(3) / 2 * k[0, 0] / np.maximum(local[:, 2], 1e-6)
  u = k[0, 0] * local[:, 0] / np.maximum(local[:, 2], 1e-6) + k[0, 2]
  v = k[1, 1] * local[:, 1] / np.maximum(local[:, 2], 1e-6) + k[1, 2]
  outside = ~behind & ((u + reach < 0) | (u - reach > WIDTH) | (v + reach < 0) |
                       (v - reach > HEIGHT))
  assert np.count_nonzero(outside) > 50 and np.count_nonzero(~behind & ~outside) > 20
  assert not np.any(visible & outside)
  assert not np.any(truth & (behind | outside))  # the reference agrees


def test_only_occupied_tokens_are_visible_and_empty_input_is_defined():
  obj, cameras, _, occupied, _ = _ycb_case("030_fork")
  visible = np.asarray(visible_tokens_batched(cameras, obj.token_centers, occupied,
                                              token_size=obj.token_size))
  assert not np.any(visible[:, ~occupied])
  nothing = visible_tokens_batched(cameras, obj.token_centers, np.zeros_like(occupied),
                                   token_size=obj.token_size)
  assert not np.any(np.asarray(nothing))


def test_per_point_token_size_equals_scalar():
  obj, cameras, _, occupied, _ = _ycb_case("030_fork")
  scalar = visible_tokens_batched(cameras, obj.token_centers, occupied, token_size=obj.token_size)
  per_point = visible_tokens_batched(cameras, obj.token_centers, occupied,
                                     token_size=np.full(len(occupied), obj.token_size))
  np.testing.assert_array_equal(scalar, per_point)


def test_vmap_over_batched_camera_equals_batched_form_and_loop():
  obj, cameras, _, occupied, _ = _ycb_case("030_fork")
  batched = np.asarray(visible_tokens_batched(cameras, obj.token_centers, occupied,
                                              token_size=obj.token_size))
  vmapped = jax.vmap(lambda cam: visible_tokens(cam, obj.token_centers, occupied,
                                                token_size=obj.token_size))(cameras)
  chex.assert_trees_all_equal(batched, np.asarray(vmapped))
  for i in (0, 5, 25):
    camera = jax.tree_util.tree_map(lambda leaf, i=i: leaf[i], cameras)
    single = visible_tokens(camera, obj.token_centers, occupied, token_size=obj.token_size)
    np.testing.assert_array_equal(batched[i], single)


def test_jit_equals_eager_and_does_not_retrace():
  obj, cameras, _, occupied, _ = _ycb_case("030_fork")
  traces = []

  @jax.jit
  def run(cams, occ):
    traces.append(None)
    return visible_tokens_batched(cams, obj.token_centers, occ, token_size=obj.token_size)

  first = run(cameras, occupied)
  second = run(cameras, ~occupied & np.roll(occupied, 1))
  assert len(traces) == 1
  np.testing.assert_array_equal(
      first, visible_tokens_batched(cameras, obj.token_centers, occupied,
                                    token_size=obj.token_size))
  assert second.shape == first.shape


def test_exposed_tokens_against_a_neighbour_loop():
  rng = np.random.default_rng(3)
  grid = rng.random((2, 6, 6, 6)) < 0.7
  expected = np.zeros_like(grid)
  for b, x, y, z in zip(*np.nonzero(grid)):
    neighbours = [(x + dx, y + dy, z + dz) for dx, dy, dz in
                  [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]]
    expected[b, x, y, z] = any(
        not (0 <= i < 6 and 0 <= j < 6 and 0 <= k < 6) or not grid[b, i, j, k]
        for i, j, k in neighbours)
  np.testing.assert_array_equal(exposed_tokens(jnp.asarray(grid)), expected)


def test_bad_inputs_raise_value_errors_naming_the_argument():
  camera, _ = _camera((1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
  points = np.zeros((4, 3), np.float32)
  occupied = np.ones(4, bool)
  with pytest.raises(ValueError, match="points"):
    visible_tokens(camera, np.zeros((4, 2), np.float32), occupied, token_size=0.1)
  with pytest.raises(ValueError, match="occupied"):
    visible_tokens(camera, points, np.ones(4, np.int32), token_size=0.1)
  with pytest.raises(ValueError, match="occupied"):
    visible_tokens(camera, points, np.ones(5, bool), token_size=0.1)
  with pytest.raises(ValueError, match="token_size"):
    visible_tokens(camera, points, occupied, token_size=-0.1)
  with pytest.raises(ValueError, match="token_size"):
    visible_tokens(camera, points, occupied, token_size=np.ones(3))
  with pytest.raises(ValueError, match="points"):
    visible_tokens(camera, np.full((4, 3), np.nan, np.float32), occupied, token_size=0.1)
  with pytest.raises(ValueError, match="camera"):
    visible_tokens_batched(camera, points, occupied, token_size=0.1)  # unbatched camera
  empty = jax.tree_util.tree_map(lambda leaf: leaf[None][:0], camera)
  with pytest.raises(ValueError, match="empty candidate set"):
    visible_tokens_batched(empty, points, occupied, token_size=0.1)
  bad_pose = Camera(intrinsics=camera.intrinsics,
                    world_from_camera=jnp.full((4, 4), jnp.nan), width=WIDTH, height=HEIGHT)
  with pytest.raises(ValueError, match="world_from_camera"):
    visible_tokens(bad_pose, points, occupied, token_size=0.1)
  # Under jit the value checks are skipped; the result is defined (nothing seen).
  traced = jax.jit(lambda cam: visible_tokens(cam, points, occupied, token_size=0.1))(bad_pose)
  assert not np.any(np.asarray(traced))


def test_finer_buffer_approaches_the_exact_rendering():
  obj, cameras, _, occupied, truth = _ycb_case("006_mustard_bottle")
  scores = [
      f1_score(visible_tokens_batched(cameras, obj.token_centers, occupied,
                                      token_size=obj.token_size, buffer_size=size,
                                      splats=splats), truth)
      for size, splats in ((64, 2), (128, 6))]
  assert scores[1] >= 0.99
  assert scores[1] > scores[0]


def test_scene_gains_equals_gain_of_the_visibility_for_several_objects():
  from matisse_jax import scene_gains, scene_information_gain  # pylint: disable=import-outside-toplevel
  rng = np.random.default_rng(5)
  size = 0.01
  block = rng.random((3, 8, 8, 8)) < 0.6
  origins = [(0.1, -0.04, -0.04), (-0.1, -0.02, 0.0), (0.0, 0.15, 0.0)]
  grids = [_grid_tokens(block[i], origin=origins[i], size=size) for i in range(3)]
  centers = np.stack([g[0] for g in grids])
  occupied = np.stack([g[1] for g in grids])
  occupied[2] = False  # an object without occupied tokens is not counted
  uncertainty = rng.uniform(0.1, 1.0, occupied.shape).astype(np.float32)
  active = np.array([True, True, True])
  eyes = np.array([[0.6, 0.0, 0.0], [0.0, 0.6, 0.2], [-0.5, -0.3, 0.3]], np.float32)
  poses = look_at(jnp.asarray(eyes), jnp.zeros(3))
  cameras = make_camera(INTRINSICS, poses, width=WIDTH, height=HEIGHT)
  visible = np.asarray(visible_tokens_batched(cameras, centers.reshape(-1, 3),
                                              occupied.reshape(-1), token_size=size))
  expected = scene_information_gain(uncertainty, visible.reshape(3, 3, -1), occupied, active)
  gains = scene_gains(cameras, centers, occupied, uncertainty, active, token_size=size)
  np.testing.assert_allclose(gains, expected, rtol=1e-5, atol=1e-7)
  # Brute force for camera 0: mean over the two counted objects.
  per_object = [uncertainty[i][visible[0].reshape(3, -1)[i]].sum() / occupied[i].sum()
                for i in (0, 1)]
  np.testing.assert_allclose(gains[0], np.mean(per_object), rtol=1e-5)
  assert np.all(np.asarray(gains) > 0)
