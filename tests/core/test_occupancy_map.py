"""The occupancy baselines: their persistent map, gain and path-cost search (NBVP's)."""

import functools
import itertools

import hypothesis
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np

import matisse_jax as mj
from matisse_jax import occupancy_map
from matisse_jax.camera import look_at, make_camera, pinhole_intrinsics
from tests._fixtures import object_case
from tests.reference import occupancy_map as reference

TOKENS = 4
IMAGE_WIDTH, IMAGE_HEIGHT = 32, 24
MAP_WIDTH = 16
INTRINSICS = pinhole_intrinsics(IMAGE_WIDTH, IMAGE_HEIGHT, fov_x_deg=60.0)
BOX = np.array([[[-0.6, -0.6, -0.45], [0.9, 0.6, -0.3]]], np.float32)


def _lattice(origin, size):
  axis = (np.arange(TOKENS) + 0.5) * size
  grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
  return (grid + np.asarray(origin)).astype(np.float32)


def _two_objects(seed):
  """[2, Q] occupancy, [2, Q, 3] centres, [2] sizes of two small random objects."""
  rng = np.random.default_rng(seed)
  occupied = rng.random((2, TOKENS ** 3)) < 0.3
  centers = np.stack([_lattice((-0.5, -0.2, -0.3), 0.1), _lattice((0.15, -0.1, -0.3), 0.07)])
  return occupied, centers, np.array([0.1, 0.07], np.float32)


def _camera(eye):
  pose = look_at(jnp.asarray(eye, jnp.float32), jnp.zeros(3, jnp.float32))
  return make_camera(INTRINSICS, pose, width=IMAGE_WIDTH, height=IMAGE_HEIGHT), np.asarray(pose)


_depth = jax.jit(occupancy_map.ray_cast_depth, static_argnames=("token_grid", "width"))
_seen = jax.jit(occupancy_map.visible_cells, static_argnames=("token_grid", "width"))


@hypothesis.settings(max_examples=12, deadline=None)
@hypothesis.given(seed=st.integers(0, 10_000), azimuth=st.floats(0.0, 2 * np.pi),
                  elevation=st.floats(0.1, 1.2))
def test_ray_cast_depth_is_the_exact_first_cube_or_box(seed, azimuth, elevation):
  occupied, centers, sizes = _two_objects(seed)
  eye = 1.6 * np.array([np.cos(azimuth) * np.cos(elevation),
                        np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
  camera, pose = _camera(eye)
  depth = np.asarray(_depth(camera, occupied, centers, sizes, BOX, token_grid=TOKENS,
                            width=MAP_WIDTH))
  directions, _ = reference.pixel_directions(np.asarray(INTRINSICS), pose, IMAGE_WIDTH,
                                             IMAGE_HEIGHT, MAP_WIDTH)
  exact = reference.exact_depth(pose[:3, 3], directions, occupied, centers, sizes, BOX)
  # The traversal is exact: the same first cube, to rounding.
  np.testing.assert_array_equal(np.isfinite(depth), np.isfinite(exact))
  hit = np.isfinite(exact)
  np.testing.assert_allclose(depth[hit], exact[hit], atol=1e-4)


def test_visible_cells_apply_the_depth_rule_and_agree_with_the_exact_depth():
  occupied, centers, sizes = _two_objects(3)
  camera, pose = _camera((1.1, -1.0, 0.6))
  seen = np.asarray(_seen(camera, occupied, centers, sizes, BOX, token_grid=TOKENS,
                          width=MAP_WIDTH))
  depth = np.asarray(_depth(camera, occupied, centers, sizes, BOX, token_grid=TOKENS,
                            width=MAP_WIDTH))
  rule = reference.seen_cells(np.asarray(INTRINSICS), pose, IMAGE_WIDTH, IMAGE_HEIGHT, MAP_WIDTH,
                              depth, centers, sizes)
  np.testing.assert_array_equal(seen, rule)
  directions, _ = reference.pixel_directions(np.asarray(INTRINSICS), pose, IMAGE_WIDTH,
                                             IMAGE_HEIGHT, MAP_WIDTH)
  exact = reference.exact_depth(pose[:3, 3], directions, occupied, centers, sizes, BOX)
  truth = reference.seen_cells(np.asarray(INTRINSICS), pose, IMAGE_WIDTH, IMAGE_HEIGHT, MAP_WIDTH,
                               exact, centers, sizes)
  assert truth.any() and not truth.all()
  np.testing.assert_array_equal(seen, truth)
  # Free cells count: the camera sees more cells than occupied ones.
  assert (seen & ~occupied).any()
  # A box around the camera hides everything.
  around = np.array([[pose[:3, 3] - 0.05, pose[:3, 3] + 0.05]], np.float32)
  assert not np.asarray(_seen(camera, occupied, centers, sizes, around, token_grid=TOKENS,
                              width=MAP_WIDTH)).any()


_path_cost_horizon = jax.jit(functools.partial(occupancy_map.path_cost_horizon, coefficient=0.25),
                             static_argnames=("horizon",))


@hypothesis.settings(max_examples=25, deadline=None)
@hypothesis.given(seed=st.integers(0, 10_000), num=st.integers(1, 6), horizon=st.integers(1, 3),
                  has_start=st.booleans())
def test_path_cost_horizon_finds_the_best_branch(seed, num, horizon, has_start):
  rng = np.random.default_rng(seed)
  gains = rng.integers(0, 5, num).astype(np.float32)
  positions = rng.normal(size=(num, 3)).astype(np.float32) * 2
  start = rng.normal(size=3).astype(np.float32)
  allowed = rng.random(num) < 0.8
  # Padded to 6 candidates that are never allowed: one compiled program per horizon.
  pad = 6 - num
  view, value = _path_cost_horizon(
      jnp.asarray(np.pad(gains, (0, pad))), jnp.asarray(np.pad(positions, ((0, pad), (0, 0)))),
      jnp.asarray(start), jnp.asarray(has_start), jnp.asarray(np.pad(allowed, (0, pad))),
      horizon=horizon)
  best = reference.best_branch_value(gains, positions, start, has_start, allowed, horizon, 0.25)
  if not allowed.any():
    assert int(view) == -1
    return
  np.testing.assert_allclose(float(value), best, rtol=1e-5, atol=1e-6)
  assert allowed[int(view)]
  only_first = allowed & (np.arange(num) == int(view))
  rest = allowed & ~only_first
  tail = [reference.branch_value((int(view),) + b, gains, positions, start, has_start, 0.25)
          for b in itertools.permutations(np.flatnonzero(rest).tolist(),
                                          int(min(horizon, allowed.sum())) - 1)]
  np.testing.assert_allclose(max(tail), best, rtol=1e-5, atol=1e-6)


def _after_first_view(arrays, *, scene):
  config = mj.planner_config(tau_occ=0.0, horizon=2, budget=3)
  state = mj.init_state(arrays, memory_depth=config.memory_depth, budget=config.budget)
  view = int(np.flatnonzero(np.asarray(arrays.valid))[0])
  state = mj.observe(state, jnp.int32(view), arrays.evidence[view],
                     mj.carve(state.occupancy, arrays.free_bits[view]),
                     pose=arrays.positions[view], tau_occ=0.0,
                     scene=arrays if scene else None)
  return state, config, view


def test_observe_maps_what_the_view_sees_and_the_occupancy_planners_read_the_map():
  arrays = object_case()[1]
  state, config, first = _after_first_view(arrays, scene=True)
  tokens = np.asarray(mj.planning.token_occupancy(state, arrays))
  def cells_seen(camera):  # one compiled program for every camera below
    return np.asarray(_seen(camera, jnp.asarray(tokens), arrays.token_centers, arrays.token_size,
                            arrays.occluder_boxes, token_grid=arrays.token_grid,
                            width=occupancy_map.MAP_IMAGE_WIDTH))

  seen = cells_seen(arrays.cameras[first])
  np.testing.assert_array_equal(state.mapped, seen)
  assert seen.any()
  unmapped = _after_first_view(arrays, scene=False)[0]
  assert not np.asarray(unmapped.mapped).any()

  # Occupancy-F: the most unmapped cells seen, times exp(-0.25 * metres from the last view).
  choice = mj.select_view(state, arrays, config, planner="occupancy-f")
  counts = np.array([(cells_seen(arrays.cameras[c]) & ~seen).sum()
                     for c in range(arrays.num_candidates)], np.float32)
  positions = np.asarray(arrays.positions)
  discount = np.exp(-0.25 * np.linalg.norm(positions - positions[first], axis=-1))
  np.testing.assert_allclose(choice.gains, counts * discount, rtol=1e-6)
  allowed = np.asarray(arrays.valid).copy()
  allowed[first] = False
  assert int(choice.view) == int(np.argmax(np.where(allowed, counts * discount, -np.inf)))

  # Occupancy-RH: the first view of the best branch of length L = 2.
  choice = mj.select_view(state, arrays, config, planner="occupancy-rh")
  np.testing.assert_allclose(choice.gains, counts, rtol=1e-6)
  best = reference.best_branch_value(counts, positions, positions[first], True, allowed, 2, 0.25)
  tail = max(reference.branch_value((int(choice.view), c), counts, positions, positions[first],
                                    True, 0.25)
             for c in np.flatnonzero(allowed) if c != int(choice.view))
  np.testing.assert_allclose(tail, best, rtol=1e-5)


def test_the_map_only_grows_and_a_mapped_scene_has_no_gain():
  occupied, centers, sizes = _two_objects(5)
  cameras = [_camera(eye)[0] for eye in ((1.2, 0.4, 0.8), (-1.0, -1.1, 0.5))]
  # One compiled program each for the map update and the gain (not one per operation).
  integrate = jax.jit(lambda mapped, camera: occupancy_map.integrate_view(
      mapped, camera, occupied, centers, sizes, BOX, token_grid=TOKENS, width=MAP_WIDTH))
  gains_of = jax.jit(lambda cameras, mapped, counted: occupancy_map.unmapped_gains(
      cameras, mapped, occupied, counted, centers, sizes, BOX, token_grid=TOKENS,
      width=MAP_WIDTH))
  mapped = np.zeros_like(occupied)
  for camera in cameras:
    after = np.asarray(integrate(jnp.asarray(mapped), camera))
    assert np.all(after >= mapped) and after.sum() > mapped.sum()
    mapped = after
  batched = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *cameras)
  counted = jnp.ones(2, bool)
  gains = np.asarray(gains_of(batched, jnp.asarray(mapped), counted))
  np.testing.assert_array_equal(gains, 0.0)  # every cell these cameras see is mapped
  fresh = np.asarray(gains_of(batched, jnp.zeros_like(mapped), counted))
  assert np.all(fresh > 0) and np.all(fresh <= occupied.size)
  # Frozen objects do not count.
  none = np.asarray(gains_of(batched, jnp.zeros_like(mapped), jnp.zeros(2, bool)))
  np.testing.assert_array_equal(none, 0.0)
