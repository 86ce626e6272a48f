"""Visibility: against the exact cube rendering, a plain NumPy version of the
same algorithm, static occluder boxes, and the geometric invariants of occlusion."""

import functools

import chex
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from tests.reference.visibility import (exact_visible_tokens, f1_score,
                                        sampled_visible_numpy)
from matisse_jax.camera import Camera, look_at, make_camera, pinhole_intrinsics
from matisse_jax import visibility
from matisse_jax.sim.voxelize import load_mesh, voxelize
from matisse_jax.visibility import (exposed_tokens, lattice_exposed, visible_tokens,
                                   visible_tokens_batched)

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


def _per_view_f1(predicted, truth):
  return np.array([f1_score(p, t) for p, t in zip(predicted, truth)])


@pytest.mark.parametrize("name", ["006_mustard_bottle", "030_fork", "065-a_cups"])
def test_f1_floor_against_exact_rendering_on_ycb_meshes(name):
  obj, cameras, _, occupied, truth = _ycb_case(name)
  predicted = np.asarray(visible_tokens_batched(cameras, obj.token_centers, occupied,
                                                token_size=obj.token_size))
  f1 = _per_view_f1(predicted, truth)
  assert f1.mean() >= 0.97 and f1.min() >= 0.90, (f1.mean(), f1.min())


def test_interior_tokens_do_not_change_exact_visibility():
  obj, _, poses, surface, truth = _ycb_case("006_mustard_bottle")
  full = obj.occupied_tokens
  assert np.count_nonzero(full) > np.count_nonzero(surface)  # the test is not vacuous
  for index in (0, 7, 20):
    with_interior = exact_visible_tokens(INTRINSICS, poses[index], WIDTH, HEIGHT,
                                         obj.token_centers, full, obj.token_size)
    np.testing.assert_array_equal(with_interior, truth[index])


def test_default_compaction_drops_exactly_the_interior_tokens():
  obj, cameras, _, surface, _ = _ycb_case("006_mustard_bottle")
  np.testing.assert_array_equal(
      lattice_exposed(obj.token_centers, obj.occupied_tokens, obj.token_size), surface)
  # Shifted off the origin, per-point sizes: the same lattice is found.
  np.testing.assert_array_equal(
      lattice_exposed(obj.token_centers + 0.0123, obj.occupied_tokens,
                      np.full(len(surface), obj.token_size)), surface)
  # The default call (interior culled) equals the call given the surface.
  full = visible_tokens_batched(cameras, obj.token_centers, obj.occupied_tokens,
                                token_size=obj.token_size)
  culled = visible_tokens_batched(cameras, obj.token_centers, surface, token_size=obj.token_size)
  np.testing.assert_array_equal(full, culled)


def test_equals_numpy_version_of_the_same_algorithm():
  obj, cameras, poses, occupied, _ = _ycb_case("065-a_cups")
  table = np.array([[obj.center - (1.0, 1.0, 0.5), obj.center + (1.0, 1.0, -0.1)]], np.float32)
  for boxes in (None, table):
    predicted = np.asarray(visible_tokens_batched(cameras, obj.token_centers, occupied,
                                                  token_size=obj.token_size,
                                                  occluder_boxes=boxes))
    reference = np.stack([
        sampled_visible_numpy(INTRINSICS, poses[i], WIDTH, HEIGHT, obj.token_centers,
                              occupied, obj.token_size, occluder_boxes=boxes,
                              splats=visibility.resolve_splats(None, 320))
        for i in range(0, len(poses), 2)])
    # Identical up to rare float ties of two cubes entered at the same depth.
    assert np.count_nonzero(predicted[::2] != reference) <= 0.001 * reference.size


def test_max_occupied_compaction_gives_the_same_result():
  obj, cameras, _, occupied, _ = _ycb_case("030_fork")
  full = visible_tokens_batched(cameras, obj.token_centers, occupied, token_size=obj.token_size,
                                splats=3)
  compact = visible_tokens_batched(cameras, obj.token_centers, occupied,
                                   token_size=obj.token_size, splats=3,
                                   max_occupied=int(occupied.sum()) + 3)
  np.testing.assert_array_equal(full, compact)
  # visible_tokens takes a batched camera too, with the same result.
  np.testing.assert_array_equal(
      visible_tokens(cameras, obj.token_centers, occupied, token_size=obj.token_size, splats=3),
      full)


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
  # A traced occupancy compacts to every point (the static bound); eagerly the
  # same bound and splats give the same answer.
  np.testing.assert_array_equal(
      first, visible_tokens_batched(cameras, obj.token_centers, occupied,
                                    token_size=obj.token_size, max_occupied=len(occupied),
                                    splats=3))
  # The eager default (compacted to the count) agrees up to float ties.
  default = visible_tokens_batched(cameras, obj.token_centers, occupied,
                                   token_size=obj.token_size, splats=3)
  assert np.count_nonzero(np.asarray(first) != np.asarray(default)) <= 1e-3 * first.size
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
  with pytest.raises(ValueError, match="slivers"):
    visible_tokens(camera, points, occupied, token_size=0.1, slivers="yes")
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
      for size, splats in ((64, 2), (128, 8))]
  assert scores[1] >= 0.998
  assert scores[1] > scores[0]


def _voxel_sphere(radius=0.4, tokens=16, edge=1.0):
  """A voxelized sphere in a 1 m cube: token centres [T^3, 3], occupancy [T^3], size."""
  size = edge / tokens
  axis = (np.arange(tokens) + 0.5) * size - edge / 2
  grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
  return grid.astype(np.float32), np.linalg.norm(grid, axis=1) <= radius, size


@pytest.mark.parametrize("direction", [(1, 0, 0), (0.3, 0.8, 0.5), (-0.5, -0.5, 0.7)])
def test_oblique_views_of_a_voxel_sphere_match_the_exact_rendering(direction):
  points, occupied, size = _voxel_sphere()
  direction = np.asarray(direction, np.float32) / np.linalg.norm(direction)
  camera, pose = _camera(1.5 * direction, np.zeros(3))
  truth = exact_visible_tokens(INTRINSICS, pose, WIDTH, HEIGHT, points, occupied, size)
  assert np.count_nonzero(truth) > 100
  # The staircase of an oblique view shows many tokens by slivers of a few
  # pixels: the fine setting resolves them (the default, 3 samples per
  # footprint axis, is measured in docs/benchmarks.md).
  fine = np.asarray(visible_tokens(camera, points, occupied, token_size=size, buffer_size=256,
                                   splats=12))
  assert f1_score(fine, truth) >= 0.95
  default = np.asarray(visible_tokens(camera, points, occupied, token_size=size))
  assert f1_score(default, truth) >= 0.7
  # The sliver pass adds the tokens whose faces show as strips thinner than a
  # cell (F1 0.77 -> 0.91 and 0.80 -> 0.93 on the two oblique views) and
  # keeps every token the default finds.
  with_slivers = np.asarray(visible_tokens(camera, points, occupied, token_size=size,
                                           slivers=True))
  assert not np.any(default & ~with_slivers)
  assert f1_score(with_slivers, truth) >= max(0.9, f1_score(default, truth))


def test_the_sliver_pass_equals_the_numpy_version_for_two_objects_and_a_box():
  """Face-centre rays with one buffer per object and a static box: the same tokens as the
  plain NumPy loop, and the scene gain of that visibility (one buffer: the property test
  with boxes below)."""
  from matisse_jax import scene_gains, scene_information_gain  # pylint: disable=import-outside-toplevel
  points, occupied, size = _voxel_sphere(tokens=10)
  occupied = lattice_exposed(points, occupied, size)
  # A second, smaller sphere beside the first, and a slab below both.
  points = np.concatenate([points, 0.5 * points + np.float32([0.0, 0.8, 0.0])])
  occupied = np.concatenate([occupied, occupied])
  shape = (2, len(occupied) // 2)
  ids = np.repeat([0, 1], shape[1])
  sizes = np.repeat(np.float32([size, 0.5 * size]), shape[1])
  box = np.array([[[-1.0, -1.0, -0.7], [1.0, 1.0, -0.3]]], np.float32)
  rng = np.random.default_rng(0)
  directions = rng.normal(size=(4, 3))
  directions[:, 2] = np.abs(directions[:, 2])
  target = np.float32([0.0, 0.4, 0.0])
  eyes = 2.0 * directions / np.linalg.norm(directions, axis=1, keepdims=True) + target
  poses = np.asarray(look_at(jnp.asarray(eyes, jnp.float32), jnp.asarray(target)))
  cameras = make_camera(INTRINSICS, jnp.asarray(poses), width=WIDTH, height=HEIGHT)
  splats = visibility.resolve_splats(None, -(-int(occupied.sum()) // 64) * 64)
  with_slivers = np.asarray(visible_tokens_batched(cameras, points, occupied, token_size=sizes,
                                                   object_ids=ids, occluder_boxes=box,
                                                   slivers=True))
  reference, default = (np.stack([
      sampled_visible_numpy(INTRINSICS, pose, WIDTH, HEIGHT, points, occupied, sizes,
                            object_ids=ids, occluder_boxes=box, splats=splats, slivers=flag)
      for pose in poses]) for flag in (True, False))
  assert np.count_nonzero(reference & ~default) > 50  # the pass has work to do
  assert np.count_nonzero(with_slivers != reference) <= 0.001 * reference.size
  uncertainty = rng.uniform(0.1, 1.0, shape).astype(np.float32)
  gains = scene_gains(cameras, points.reshape(*shape, 3), occupied.reshape(shape), uncertainty,
                      np.ones(2, bool), token_size=np.float32([size, 0.5 * size]),
                      occluder_boxes=box, slivers=True)
  expected = scene_information_gain(uncertainty, with_slivers.reshape(-1, *shape),
                                    occupied.reshape(shape), np.ones(2, bool))
  np.testing.assert_allclose(gains, expected, rtol=1e-5, atol=1e-7)


def _first_hits(pose, cubes, width, height):
  """[H, W] index of the first cube (lo, hi) hit by each pixel centre's ray, -1 for none."""
  k = np.asarray(INTRINSICS, np.float64)
  uu, vv = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
  rays = np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], -1)
  rays = rays @ np.asarray(pose, np.float64)[:3, :3].T
  origin = np.asarray(pose, np.float64)[:3, 3]
  best = np.full(uu.shape, np.inf)
  first = np.full(uu.shape, -1)
  with np.errstate(divide="ignore", invalid="ignore"):
    for i, (lo, hi) in enumerate(cubes):
      t0, t1 = (lo - origin) / rays, (hi - origin) / rays
      enter = np.nanmax(np.minimum(t0, t1), axis=-1)
      leave = np.nanmin(np.maximum(t0, t1), axis=-1)
      hit = (leave >= np.maximum(enter, 0)) & (enter < best)
      best, first = np.where(hit, enter, best), np.where(hit, i, first)
  return first


def test_a_token_seen_through_a_one_pixel_sliver_is_visible():
  # Few small tokens: the default sampling is one sample per pixel, exact.
  size = 0.01
  camera, pose = _camera((0.8, 0.0, 0.0), (0.0, 0.0, 0.0))
  target = np.zeros(3, np.float32)
  # An occluder halfway to the camera, moved sideways until the target shows
  # in one pixel column only.
  for shift in np.linspace(0.0, 0.01, 201):
    blocker = np.array([0.4, shift, 0.0], np.float32)
    cubes = [(p - size / 2, p + size / 2) for p in (target, blocker)]
    first = _first_hits(pose, cubes, WIDTH, HEIGHT)
    columns = np.unique(np.nonzero(first == 0)[1])
    if len(columns) == 1:
      break
  else:
    pytest.fail("no one-pixel sliver found")
  points = np.stack([target, blocker])
  visible = np.asarray(visible_tokens(camera, points, np.ones(2, bool), token_size=size))
  assert visible[0] and visible[1]
  # One step less shifted, the target is hidden and reported so.
  hidden = np.array([0.4, shift - 0.01 / 200, 0.0], np.float32)
  visible = np.asarray(visible_tokens(camera, np.stack([target, hidden]), np.ones(2, bool),
                                      token_size=size))
  first = _first_hits(pose, [(p - size / 2, p + size / 2) for p in (target, hidden)],
                      WIDTH, HEIGHT)
  assert visible[0] == np.any(first == 0)


def test_a_table_top_and_a_wall_hide_the_tokens_behind_them():
  size = 0.02
  points, occupied = _grid_tokens(np.ones((4, 4, 4), bool), origin=(-0.04, -0.04, 0.0), size=size)
  table = np.array([[-0.5, -0.5, -0.05], [0.5, 0.5, 0.0]], np.float32)  # top at z = 0
  wall = np.array([[0.2, -0.5, -0.5], [0.25, 0.5, 0.5]], np.float32)
  # From below the table top: everything on the table is hidden.
  below, _ = _camera((0.3, 0.1, -0.4), (0.0, 0.0, 0.04))
  assert np.any(visible_tokens(below, points, occupied, token_size=size))
  assert not np.any(visible_tokens(below, points, occupied, token_size=size,
                                   occluder_boxes=table[None]))
  # From above, the table hides nothing.
  above, _ = _camera((0.3, 0.1, 0.4), (0.0, 0.0, 0.04))
  np.testing.assert_array_equal(
      visible_tokens(above, points, occupied, token_size=size, occluder_boxes=table[None]),
      visible_tokens(above, points, occupied, token_size=size))
  # Behind a wall between the camera and the tokens: hidden.
  behind, _ = _camera((0.6, 0.0, 0.04), (0.0, 0.0, 0.04))
  assert np.any(visible_tokens(behind, points, occupied, token_size=size))
  assert not np.any(visible_tokens(behind, points, occupied, token_size=size,
                                   occluder_boxes=np.stack([table, wall])))


_FAR_BOX = np.array([[50.0, 50.0, 50.0], [51.0, 51.0, 51.0]], np.float32)


@settings(max_examples=10)
@given(seed=st.integers(0, 2 ** 16), count=st.integers(1, 3))
def test_boxes_only_ever_hide_and_equal_the_numpy_algorithm(seed, count):
  rng = np.random.default_rng(seed)
  points, occupied = _grid_tokens(rng.random((6, 6, 6)) < 0.5, origin=(-0.06, -0.06, -0.06),
                                  size=0.02)
  low = rng.uniform(-0.3, 0.2, (count, 3))
  boxes = np.stack([low, low + rng.uniform(0.02, 0.3, (count, 3))], 1).astype(np.float32)
  eye = rng.normal(size=3)
  eye = 0.6 * eye / np.linalg.norm(eye)
  inside = np.all((eye >= boxes[:, 0] - 0.01) & (eye <= boxes[:, 1] + 0.01), axis=1)
  boxes[inside] = _FAR_BOX  # no camera inside a box
  # Three boxes always (far ones pad) and a fixed bound: one compiled program.
  boxes = np.concatenate([boxes, np.broadcast_to(_FAR_BOX, (3 - count, 2, 3))])
  camera, pose = _camera(eye, (0.0, 0.0, 0.0))
  options = dict(token_size=0.02, splats=4, max_occupied=len(points))
  # Three far boxes hide nothing: the same compiled program as with the boxes.
  nothing = np.broadcast_to(_FAR_BOX, (3, 2, 3))
  free = np.asarray(visible_tokens(camera, points, occupied, occluder_boxes=nothing, **options))
  hidden = np.asarray(visible_tokens(camera, points, occupied, occluder_boxes=boxes, **options))
  assert not np.any(hidden & ~free)
  reference = sampled_visible_numpy(INTRINSICS, pose, WIDTH, HEIGHT, points, occupied, 0.02,
                                    occluder_boxes=boxes, splats=4)
  assert np.count_nonzero(hidden != reference) <= 1
  # The sliver pass only ever adds tokens, and boxes still only hide.
  free_slivers = np.asarray(visible_tokens(camera, points, occupied, occluder_boxes=nothing,
                                           slivers=True, **options))
  hidden_slivers = np.asarray(visible_tokens(camera, points, occupied, occluder_boxes=boxes,
                                             slivers=True, **options))
  assert not np.any(hidden & ~hidden_slivers)
  assert not np.any(hidden_slivers & ~free_slivers)
  reference = sampled_visible_numpy(INTRINSICS, pose, WIDTH, HEIGHT, points, occupied, 0.02,
                                    occluder_boxes=boxes, splats=4, slivers=True)
  assert np.count_nonzero(hidden_slivers != reference) <= 1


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
  object_ids = np.repeat(np.arange(3), centers.shape[1])
  visible = np.asarray(visible_tokens_batched(cameras, centers.reshape(-1, 3),
                                              occupied.reshape(-1), token_size=size,
                                              object_ids=object_ids))
  expected = scene_information_gain(uncertainty, visible.reshape(3, 3, -1), occupied, active)
  gains = scene_gains(cameras, centers, occupied, uncertainty, active, token_size=size)
  np.testing.assert_allclose(gains, expected, rtol=1e-5, atol=1e-7)
  # Brute force for camera 0: mean over the two counted objects.
  per_object = [uncertainty[i][visible[0].reshape(3, -1)[i]].sum() / occupied[i].sum()
                for i in (0, 1)]
  np.testing.assert_allclose(gains[0], np.mean(per_object), rtol=1e-5)
  assert np.all(np.asarray(gains) > 0)
  # One buffer per object: the NumPy algorithm, where the empty (padded)
  # object has no buffer at all, so it neither shows nor hides anything.
  splats = visibility.resolve_splats(None, 64 * -(-int(occupied.sum()) // 64))
  for i, pose in enumerate(np.asarray(poses)):
    reference = sampled_visible_numpy(INTRINSICS, pose, WIDTH, HEIGHT, centers.reshape(-1, 3),
                                      occupied.reshape(-1), size, object_ids=object_ids,
                                      splats=splats)
    assert np.count_nonzero(visible[i] != reference) <= 1
  assert not visible.reshape(3, 3, -1)[:, 2].any()
  # The objects' numbering changes nothing (same shapes: no new compilation).
  renumbered = np.asarray(visible_tokens_batched(cameras, centers.reshape(-1, 3),
                                                 occupied.reshape(-1), token_size=size,
                                                 object_ids=(object_ids + 1) % 3))
  np.testing.assert_array_equal(renumbered, visible)
  for bad in (object_ids[:-1], object_ids - 1, object_ids.astype(np.float32)):
    with pytest.raises(ValueError, match="object_ids"):
      visible_tokens_batched(cameras, centers.reshape(-1, 3), occupied.reshape(-1),
                             token_size=size, object_ids=bad)


@settings(max_examples=10)
@given(seed=st.integers(0, 2 ** 16))
def test_static_boxes_never_add_gain(seed):
  from matisse_jax import scene_gains  # pylint: disable=import-outside-toplevel
  rng = np.random.default_rng(seed)
  size = 0.02
  points, occupied = _grid_tokens(rng.random((6, 6, 6)) < 0.6, origin=(-0.06, -0.06, 0.0),
                                  size=size)
  uncertainty = rng.uniform(0.1, 1.0, (1, len(points))).astype(np.float32)
  eyes = rng.normal(size=(4, 3))
  eyes = 0.7 * eyes / np.linalg.norm(eyes, axis=1, keepdims=True) + (0.0, 0.0, 0.06)
  cameras = make_camera(INTRINSICS, look_at(jnp.asarray(eyes, jnp.float32),
                                            jnp.asarray((0.0, 0.0, 0.06))),
                        width=WIDTH, height=HEIGHT)
  table = np.array([[[-0.4, -0.4, -0.05], [0.4, 0.4, 0.0]]], np.float32)
  args = (cameras, points[None], occupied[None], uncertainty, np.ones(1, bool))
  options = dict(token_size=size, splats=3, max_occupied=len(points))  # one compiled program
  free = np.asarray(scene_gains(*args, **options))
  hidden = np.asarray(scene_gains(*args, occluder_boxes=table, **options))
  assert np.all(hidden <= free + 1e-7)
  # Seen from under the table top (every line of sight crosses it): nothing.
  below = (eyes[:, 2] < -0.05) & np.all(np.abs(eyes[:, :2]) < 0.4, axis=1)
  assert np.all(hidden[below] == 0)
  # A scene of boxes alone has no gain.
  nothing = scene_gains(*args[:2], np.zeros_like(occupied[None]), *args[3:],
                        occluder_boxes=table, **options)
  assert not np.any(np.asarray(nothing))


def test_boxes_clear_of_every_camera_and_token_are_dropped_without_a_change():
  rng = np.random.default_rng(1)
  points, occupied = _grid_tokens(rng.random((5, 5, 5)) < 0.6, origin=(-0.05, -0.05, 0.0),
                                  size=0.02)
  eyes = np.array([[0.5, 0.0, 0.2], [-0.3, 0.4, 0.3], [0.0, -0.5, 0.1]], np.float32)
  boxes = np.array([
      [[-3.0, -3.0, -0.1], [3.0, 3.0, 0.0]],  # a floor under everything: kept (it touches)
      [[-3.0, -3.0, 1.0], [3.0, 3.0, 1.1]],  # a ceiling above every camera: dropped
      [[2.0, -3.0, 0.0], [2.1, 3.0, 1.0]],  # a wall beyond every camera: dropped
      [[0.2, -0.1, 0.0], [0.25, 0.1, 0.2]],  # a box between: kept
  ], np.float32)
  kept = visibility.occluding_boxes(boxes, eyes, points, 0.02)
  np.testing.assert_array_equal(kept, boxes[[0, 3]])
  cameras = make_camera(INTRINSICS, look_at(jnp.asarray(eyes), jnp.zeros(3)), width=WIDTH,
                        height=HEIGHT)
  np.testing.assert_array_equal(
      visible_tokens_batched(cameras, points, occupied, token_size=0.02, occluder_boxes=boxes),
      visible_tokens_batched(cameras, points, occupied, token_size=0.02, occluder_boxes=kept))


def test_footprint_scale_is_deprecated_and_bad_boxes_are_named():
  camera, _ = _camera((1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
  points, occupied = np.zeros((1, 3), np.float32), np.ones(1, bool)
  with pytest.warns(DeprecationWarning, match="footprint_scale"):
    visible_tokens(camera, points, occupied, token_size=0.1, footprint_scale=1.0)
  with pytest.raises(ValueError, match="occluder_boxes"):
    visible_tokens(camera, points, occupied, token_size=0.1,
                   occluder_boxes=np.zeros((2, 3), np.float32))
  with pytest.raises(ValueError, match="occluder_boxes"):
    visible_tokens(camera, points, occupied, token_size=0.1,
                   occluder_boxes=np.array([[[1.0, 0, 0], [0.0, 1, 1]]], np.float32))


def test_default_calls_closed_over_numpy_under_jit_equal_the_eager_calls():
  from matisse_jax import scene_gains  # pylint: disable=import-outside-toplevel
  obj, cameras, _, _, _ = _ycb_case("030_fork")
  occupied = obj.occupied_tokens
  uncertainty = np.linspace(0.1, 1.0, occupied.size, dtype=np.float32)[None]
  args = (obj.token_centers[None], occupied[None], uncertainty, np.ones(1, bool))
  eager = scene_gains(cameras, *args, token_size=obj.token_size)
  jitted = jax.jit(lambda cams: scene_gains(cams, *args, token_size=obj.token_size))(cameras)
  np.testing.assert_allclose(jitted, eager, rtol=1e-6)
  visible = jax.jit(jax.vmap(lambda cam: visible_tokens(cam, obj.token_centers, occupied,
                                                        token_size=obj.token_size)))(cameras)
  np.testing.assert_array_equal(
      visible, visible_tokens_batched(cameras, obj.token_centers, occupied,
                                      token_size=obj.token_size))
