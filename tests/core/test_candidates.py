"""Tests for matisse_jax.candidates: grids, spherical caps, cameras, validity."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from matisse_jax import candidates
from matisse_jax.camera import pinhole_intrinsics, project

GOLDEN = np.pi * (3.0 - np.sqrt(5.0))


# ---------------------------------------------------------------- cube grid


def test_cube_grid_3x3x3_includes_faces_and_centre():
  center = np.array([0.2, -0.1, 0.4])
  grid = np.asarray(candidates.cube_grid_positions(center=center, size=1.0, per_axis=3))
  assert grid.shape == (27, 3)
  offsets = grid - center
  for axis in range(3):
    np.testing.assert_allclose(np.unique(np.round(offsets[:, axis], 6)), [-0.5, 0.0, 0.5],
                               atol=1e-6)
  assert np.min(np.linalg.norm(offsets, axis=1)) < 1e-6  # the centre is a candidate
  # Every grid point appears exactly once.
  assert len({tuple(np.round(row, 5)) for row in offsets}) == 27


@pytest.mark.parametrize("per_axis,size", [(3, 1.0), (8, 6.0), (2, 0.5)])
def test_cube_grid_matches_product_of_linspaces(per_axis, size):
  center = np.array([1.0, 2.0, -0.5])
  grid = np.asarray(candidates.cube_grid_positions(center=center, size=size,
                                                   per_axis=per_axis))
  axis = np.linspace(-size / 2, size / 2, per_axis)
  expected = np.array([center + np.array([x, y, z])
                       for x, y, z in itertools.product(axis, axis, axis)])
  np.testing.assert_allclose(grid, expected, atol=1e-5)


def test_cube_grid_single_point_is_centre():
  grid = candidates.cube_grid_positions(center=(1.0, 2.0, 3.0), size=4.0, per_axis=1)
  np.testing.assert_allclose(np.asarray(grid), [[1.0, 2.0, 3.0]])


def test_cube_grid_jit_with_traced_center_and_size_equals_eager():
  fn = jax.jit(lambda c, s: candidates.cube_grid_positions(center=c, size=s, per_axis=4))
  c = jnp.array([0.1, 0.2, 0.3])
  np.testing.assert_allclose(
      np.asarray(fn(c, 2.0)),
      np.asarray(candidates.cube_grid_positions(center=c, size=2.0, per_axis=4)), atol=1e-6)


@pytest.mark.parametrize("kwargs,match", [
    (dict(center=(0.0, 0.0, 0.0), size=1.0, per_axis=0), "per_axis"),
    (dict(center=(0.0, 0.0, 0.0), size=1.0, per_axis=3.0), "per_axis"),
    (dict(center=(0.0, 0.0, 0.0), size=0.0, per_axis=3), "size"),
    (dict(center=(0.0, 0.0, 0.0), size=-1.0, per_axis=3), "size"),
    (dict(center=(0.0, 0.0), size=1.0, per_axis=3), "center"),
    (dict(center=(0.0, np.nan, 0.0), size=1.0, per_axis=3), "center"),
    (dict(center=(0.0, 0.0, 0.0), size=(1.0, 2.0), per_axis=3), "size"),
])
def test_cube_grid_rejects_bad_input(kwargs, match):
  with pytest.raises(ValueError, match=match):
    candidates.cube_grid_positions(**kwargs)


# ---------------------------------------------------------------- spherical cap


def _cap_frame(axis):
  axis = np.asarray(axis, np.float64)
  pole = axis / np.linalg.norm(axis)
  helper = np.array([1.0, 0.0, 0.0]) if abs(pole[0]) < 0.5 else np.array([0.0, 0.0, 1.0])
  u = np.cross(pole, helper)
  u /= np.linalg.norm(u)
  return pole, u, np.cross(pole, u)


def _equal_area_band_edges(half_angle_deg, count):
  """Polar angles splitting the cap into equal-area bands, by numerical integration."""
  theta = np.linspace(0.0, np.deg2rad(half_angle_deg), 200001)
  # Area element of the unit sphere: 2 pi sin(theta) dtheta (trapezoid rule).
  density = 2 * np.pi * np.sin(theta)
  area = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(theta))])
  return np.interp(np.linspace(0.0, area[-1], count + 1), area, theta)


@pytest.mark.parametrize("axis", [(0.0, 0.0, 1.0), (1.0, 1.0, 0.0), (0.0, 0.0, -2.0)])
def test_spherical_cap_tabletop_points_are_equal_area(axis):
  center = np.array([0.3, -0.2, 0.1])
  radius, half_angle, count = 1.5, 30.0, 30
  points = np.asarray(candidates.spherical_cap_positions(
      center=center, radius=radius, half_angle_deg=half_angle, count=count, axis=axis),
      np.float64)
  assert points.shape == (count, 3)
  offsets = points - center
  np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), radius, rtol=1e-5)
  pole, u, v = _cap_frame(axis)
  polar = np.arccos(np.clip(offsets @ pole / radius, -1, 1))
  assert np.all(polar <= np.deg2rad(half_angle) + 1e-5)
  # One point in each equal-area band, at the band's middle height.
  edges = _equal_area_band_edges(half_angle, count)
  band = np.searchsorted(edges, polar) - 1
  assert sorted(band.tolist()) == list(range(count))
  heights = np.sort(offsets @ pole / radius)[::-1]
  mid_heights = 0.5 * (np.cos(edges[1:]) + np.cos(edges[:-1]))
  np.testing.assert_allclose(heights, mid_heights, atol=2e-5)
  # Successive azimuths step by the golden angle (either handedness).
  azimuth = np.arctan2(offsets @ v, offsets @ u)
  step = np.mod(np.diff(azimuth), 2 * np.pi)
  assert (np.allclose(step, GOLDEN, atol=1e-4)
          or np.allclose(step, 2 * np.pi - GOLDEN, atol=1e-4))


@given(
    center=st.tuples(*[st.floats(-5, 5)] * 3),
    radius=st.floats(0.1, 10.0),
    half_angle=st.floats(1.0, 180.0),
    count=st.sampled_from([1, 2, 7, 30]),
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1),
)
def test_spherical_cap_points_lie_on_sphere_inside_cap(center, radius, half_angle, count, axis):
  points = np.asarray(candidates.spherical_cap_positions(
      center=center, radius=radius, half_angle_deg=half_angle, count=count, axis=axis),
      np.float64)
  assert points.shape == (count, 3)
  offsets = points - np.asarray(center)
  np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), radius, rtol=1e-4, atol=1e-4)
  pole = np.asarray(axis) / np.linalg.norm(axis)
  cos_polar = offsets @ pole / np.linalg.norm(offsets, axis=1)
  assert np.all(cos_polar >= np.cos(np.deg2rad(half_angle)) - 1e-4)
  # Heights are the cell-centred quantiles of the uniform height distribution.
  lowest = np.cos(np.deg2rad(half_angle))
  quantiles = 1 - (np.arange(count) + 0.5) / count * (1 - lowest)
  np.testing.assert_allclose(np.sort(cos_polar)[::-1], quantiles, atol=1e-4)


def test_spherical_cap_jit_equals_eager():
  kwargs = dict(center=jnp.zeros(3), radius=2.0, half_angle_deg=30.0, count=30)
  fn = jax.jit(lambda r, a: candidates.spherical_cap_positions(
      center=jnp.zeros(3), radius=r, half_angle_deg=a, count=30))
  np.testing.assert_allclose(np.asarray(fn(2.0, 30.0)),
                             np.asarray(candidates.spherical_cap_positions(**kwargs)),
                             atol=1e-6)


@pytest.mark.parametrize("kwargs,match", [
    (dict(half_angle_deg=0.0), "half_angle_deg"),
    (dict(half_angle_deg=190.0), "half_angle_deg"),
    (dict(radius=0.0), "radius"),
    (dict(count=0), "count"),
    (dict(axis=(0.0, 0.0, 0.0)), "axis"),
    (dict(axis=(0.0, 1.0)), "axis"),
    (dict(center=np.zeros((2, 3))), "center"),
])
def test_spherical_cap_rejects_bad_input(kwargs, match):
  base = dict(center=(0.0, 0.0, 0.0), radius=1.0, half_angle_deg=30.0, count=30)
  base.update(kwargs)
  with pytest.raises(ValueError, match=match):
    candidates.spherical_cap_positions(**base)


# ---------------------------------------------------------------- cameras


def test_cameras_look_at_target_from_their_positions():
  positions = candidates.spherical_cap_positions(
      center=(0.0, 0.0, 0.0), radius=1.0, half_angle_deg=60.0, count=12)
  k = pinhole_intrinsics(64, 48, fov_x_deg=60.0)
  target = np.array([0.1, 0.0, -0.1])
  cams = candidates.cameras_looking_at(positions, target, intrinsics=k, width=64, height=48)
  assert cams.batch_shape == (12,)
  assert (cams.width, cams.height) == (64, 48)
  np.testing.assert_allclose(np.asarray(cams.center), np.asarray(positions), atol=1e-6)
  direction = target - np.asarray(positions, np.float64)
  direction /= np.linalg.norm(direction, axis=1, keepdims=True)
  np.testing.assert_allclose(np.asarray(cams.forward), direction, atol=1e-5)
  rotation = np.asarray(cams.world_from_camera)[:, :3, :3]
  np.testing.assert_allclose(rotation @ rotation.transpose(0, 2, 1),
                             np.broadcast_to(np.eye(3), (12, 3, 3)), atol=1e-5)
  # The target projects to the principal point of every camera.
  pixels, depth = jax.vmap(project, in_axes=(0, None))(cams, jnp.asarray(target[None],
                                                                         jnp.float32))
  np.testing.assert_allclose(np.asarray(pixels)[:, 0], np.tile([32.0, 24.0], (12, 1)),
                             atol=1e-3)
  assert np.all(np.asarray(depth) > 0)


def test_cameras_at_the_target_are_defined():
  grid = candidates.cube_grid_positions(center=(0.0, 0.0, 0.5), size=1.0, per_axis=3)
  k = pinhole_intrinsics(32, 32, fov_x_deg=60.0)
  cams = candidates.cameras_looking_at(grid, (0.0, 0.0, 0.5), intrinsics=k, width=32,
                                       height=32)
  poses = np.asarray(cams.world_from_camera)
  assert np.all(np.isfinite(poses))
  rotation = poses[:, :3, :3]
  np.testing.assert_allclose(rotation @ rotation.transpose(0, 2, 1),
                             np.broadcast_to(np.eye(3), (27, 3, 3)), atol=1e-5)


def test_cameras_per_position_targets_and_jit():
  positions = jnp.array([[2.0, 0.0, 0.0], [0.0, 3.0, 1.0]])
  targets = jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
  k = pinhole_intrinsics(16, 16, fov_x_deg=90.0)
  fn = jax.jit(lambda p, t: candidates.cameras_looking_at(p, t, intrinsics=k, width=16,
                                                          height=16))
  cams = fn(positions, targets)
  np.testing.assert_allclose(np.asarray(cams.forward), [[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]],
                             atol=1e-6)


@pytest.mark.parametrize("positions,target,match", [
    (np.zeros((4, 2)), np.ones(3), "positions"),
    (np.zeros((4, 3), np.int32), np.ones(3), "positions"),
    (np.zeros((4, 3)), np.ones((2, 3)), "target"),
])
def test_cameras_reject_bad_input(positions, target, match):
  k = pinhole_intrinsics(16, 16, fov_x_deg=90.0)
  with pytest.raises(ValueError, match=match):
    candidates.cameras_looking_at(positions, target, intrinsics=k, width=16, height=16)


# ---------------------------------------------------------------- validity


def _brute_force_distances(positions, points, occupied, token_size):
  """[N] distance from each position to the nearest occupied closed cube (inf if none)."""
  positions = np.asarray(positions, np.float64)
  points = np.asarray(points, np.float64)
  sizes = np.broadcast_to(np.asarray(token_size, np.float64), (len(points),))
  result = np.full(len(positions), np.inf)
  for n, position in enumerate(positions):
    for p, point in enumerate(points):
      if not occupied[p]:
        continue
      low, high = point - sizes[p] / 2, point + sizes[p] / 2
      closest = np.clip(position, low, high)
      result[n] = min(result[n], float(np.linalg.norm(position - closest)))
  return result


def _check_against_brute_force(positions, points, occupied, token_size, min_distance):
  got = np.asarray(candidates.valid_positions(positions, points, occupied,
                                              token_size=token_size,
                                              min_distance=min_distance))
  distance = _brute_force_distances(positions, points, occupied, token_size)
  expected = (distance > 0) & (distance >= min_distance)
  # float32 rounding may flip positions within a hair of a threshold.
  clear = (np.abs(distance - min_distance) > 1e-4) & (distance > 1e-4)
  assert got.shape == (len(positions),)
  assert got.dtype == np.bool_
  np.testing.assert_array_equal(got[clear], expected[clear])
  return got, expected


@given(seed=st.integers(0, 2 ** 32 - 1), per_point_size=st.booleans(),
       min_distance=st.sampled_from([0.0, 0.05, 0.3]))
def test_validity_matches_brute_force(seed, per_point_size, min_distance):
  rng = np.random.default_rng(seed)
  positions = rng.uniform(-1.0, 1.0, (12, 3)).astype(np.float32)
  points = rng.uniform(-0.8, 0.8, (20, 3)).astype(np.float32)
  occupied = rng.uniform(size=20) < 0.5
  token_size = (rng.uniform(0.05, 0.6, 20).astype(np.float32) if per_point_size
                else np.float32(rng.uniform(0.05, 0.6)))
  _check_against_brute_force(positions, points, occupied, token_size, min_distance)


def test_validity_inside_face_and_clearance():
  points = np.array([[0.0, 0.0, 0.0]], np.float32)
  occupied = np.array([True])
  positions = np.array([
      [0.1, 0.1, 0.1],   # inside
      [0.5, 0.0, 0.0],   # on the face
      [0.75, 0.0, 0.0],  # 0.25 from the face
      [1.5, 0.0, 0.0],   # 1.0 from the face
      [1.0, 1.0, 0.0],   # sqrt(0.5) from the edge
  ], np.float32)
  got0 = candidates.valid_positions(positions, points, occupied, token_size=1.0,
                                    min_distance=0.0)
  np.testing.assert_array_equal(np.asarray(got0), [False, False, True, True, True])
  got = candidates.valid_positions(positions, points, occupied, token_size=1.0,
                                   min_distance=0.6)
  np.testing.assert_array_equal(np.asarray(got), [False, False, False, True, True])
  got = candidates.valid_positions(positions, points, occupied, token_size=1.0,
                                   min_distance=0.75)
  np.testing.assert_array_equal(np.asarray(got), [False, False, False, True, False])


def test_validity_ignores_unoccupied_and_empty_sets():
  positions = np.zeros((3, 3), np.float32)
  points = np.zeros((4, 3), np.float32)
  none = candidates.valid_positions(positions, points, np.zeros(4, bool), token_size=1.0,
                                    min_distance=0.5)
  assert np.asarray(none).tolist() == [True] * 3
  no_points = candidates.valid_positions(positions, np.zeros((0, 3), np.float32),
                                         np.zeros(0, bool), token_size=1.0, min_distance=0.5)
  assert np.asarray(no_points).tolist() == [True] * 3
  no_candidates = candidates.valid_positions(np.zeros((0, 3), np.float32), points,
                                             np.ones(4, bool), token_size=1.0,
                                             min_distance=0.5)
  assert np.asarray(no_candidates).shape == (0,)


def test_grid_centre_inside_object_is_the_only_invalid_candidate():
  grid = candidates.cube_grid_positions(center=(0.0, 0.0, 0.0), size=1.0, per_axis=3)
  # A 0.2 m object of 4^3 tokens at the centre.
  axis = (np.arange(4) + 0.5) / 4 * 0.2 - 0.1
  tokens = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
  valid = np.asarray(candidates.valid_positions(grid, tokens.astype(np.float32),
                                                np.ones(64, bool), token_size=0.05,
                                                min_distance=0.1))
  assert valid.sum() == 26
  assert not valid[13]  # row 13 is the centre (offset indices 1, 1, 1)


def test_validity_at_planner_scale_matches_brute_force_sample():
  rng = np.random.default_rng(0)
  positions = rng.uniform(-3.0, 3.0, (512, 3)).astype(np.float32)
  points = rng.uniform(-1.0, 1.0, (4096, 3)).astype(np.float32)
  occupied = rng.uniform(size=4096) < 0.11
  fn = jax.jit(lambda a, b, c: candidates.valid_positions(a, b, c, token_size=0.125,
                                                          min_distance=0.3))
  got = np.asarray(fn(positions, points, occupied))
  assert got.shape == (512,)
  sample = rng.choice(512, 16, replace=False)
  distance = _brute_force_distances(positions[sample], points[occupied], np.ones(
      occupied.sum(), bool), 0.125)
  clear = np.abs(distance - 0.3) > 1e-4
  np.testing.assert_array_equal(got[sample][clear], ((distance > 0) & (distance >= 0.3))[clear])


def test_validity_vmap_over_scenes_equals_loop_and_jit_equals_eager():
  rng = np.random.default_rng(1)
  positions = rng.uniform(-1, 1, (3, 10, 3)).astype(np.float32)
  points = rng.uniform(-1, 1, (3, 15, 3)).astype(np.float32)
  occupied = rng.uniform(size=(3, 15)) < 0.5
  clearance = np.array([0.0, 0.1, 0.2], np.float32)
  fn = lambda a, b, c, m: candidates.valid_positions(a, b, c, token_size=0.2, min_distance=m)
  batched = np.asarray(jax.vmap(fn)(positions, points, occupied, clearance))
  looped = np.stack([np.asarray(fn(positions[i], points[i], occupied[i], clearance[i]))
                     for i in range(3)])
  np.testing.assert_array_equal(batched, looped)
  np.testing.assert_array_equal(
      np.asarray(jax.jit(fn)(positions[0], points[0], occupied[0], clearance[1])),
      np.asarray(fn(positions[0], points[0], occupied[0], clearance[1])))


@pytest.mark.parametrize("override,match", [
    (dict(positions=np.zeros((4, 2), np.float32)), "positions"),
    (dict(points=np.zeros((5,), np.float32)), "points"),
    (dict(points=np.zeros((5, 3), np.int32)), "points"),
    (dict(occupied=np.ones(5, np.float32)), "occupied"),
    (dict(occupied=np.ones(4, bool)), "occupied"),
    (dict(token_size=np.ones(4, np.float32)), "token_size"),
    (dict(token_size=-0.1), "token_size"),
    (dict(min_distance=-0.1), "min_distance"),
    (dict(min_distance=np.ones(2)), "min_distance"),
    (dict(positions=np.full((4, 3), np.nan, np.float32)), "positions"),
])
def test_validity_rejects_bad_input(override, match):
  args = dict(positions=np.zeros((4, 3), np.float32), points=np.zeros((5, 3), np.float32),
              occupied=np.ones(5, bool), token_size=0.1, min_distance=0.1)
  args.update(override)
  with pytest.raises(ValueError, match=match):
    candidates.valid_positions(args["positions"], args["points"], args["occupied"],
                               token_size=args["token_size"],
                               min_distance=args["min_distance"])
