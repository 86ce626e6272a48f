"""Space carving: the range-minimum table and the free-cell rule against
brute-force NumPy, bit packing, token pooling, and the carving invariants
(conservative: never removes solid cells; removes the cells in front of the
observed surface)."""

import functools

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from hypothesis import given
from scipy import ndimage

from matisse_jax.camera import look_at, make_camera, pinhole_intrinsics
from matisse_jax.sim import carving
from matisse_jax.sim.render import Raycaster, render_camera
from matisse_jax.sim.voxelize import voxelize


def _camera(eye, target, width=48, height=40, fov=60.0):
  intrinsics = pinhole_intrinsics(width, height, fov_x_deg=fov)
  pose = look_at(jnp.asarray(eye, jnp.float32), jnp.asarray(target, jnp.float32))
  return make_camera(intrinsics, pose, width=width, height=height)


_table = jax.jit(carving.range_min_table)
_query = jax.jit(carving.query_range_min)
_free_cells = jax.jit(carving.free_cells, static_argnames=("grid_size", "near"))


@given(st.sampled_from([(1, 1), (1, 9), (7, 5), (20, 13)]), st.data())
def test_range_min_query_bounds_the_exact_rectangle_minimum(shape, data):
  height, width = shape
  rng = np.random.default_rng(data.draw(st.integers(0, 2 ** 31)))
  image = rng.uniform(0, 10, (height, width)).astype(np.float32)
  table = _table(jnp.asarray(image))
  assert table.shape == (carving.table_levels(height, width), height, width)
  r0 = data.draw(st.integers(0, height - 1))
  r1 = data.draw(st.integers(r0, height - 1))
  c0 = data.draw(st.integers(0, width - 1))
  c1 = data.draw(st.integers(c0, width - 1))
  got = float(_query(table, jnp.int32(r0), jnp.int32(r1), jnp.int32(c0), jnp.int32(c1)))
  exact = image[r0:r1 + 1, c0:c1 + 1].min()
  # A superset's minimum: never above the exact one; exact for near-square
  # rectangles (both sides at least the largest power of two <= the longer).
  assert got <= exact
  longest = max(r1 - r0, c1 - c0) + 1
  block = 1 << (longest.bit_length() - 1)
  if min(r1 - r0, c1 - c0) + 1 >= block:
    assert got == exact
  else:
    wider = image[r0:min(r0 + max(block, r1 - r0 + 1), height),
                  c0:min(c0 + max(block, c1 - c0 + 1), width)].min()
    assert got >= wider


@given(st.lists(st.booleans(), min_size=8, max_size=8).map(lambda b: b * 3),
       st.integers(0, 3))
def test_pack_unpack_round_trip(bits, batch):
  cells = jnp.asarray(np.array(bits, bool).reshape(1, -1).repeat(batch + 1, 0))
  packed = carving.pack_cells(cells)
  assert packed.dtype == jnp.uint8 and packed.shape == (batch + 1, 3)
  np.testing.assert_array_equal(carving.unpack_cells(packed), cells)
  np.testing.assert_array_equal(packed, np.packbits(np.asarray(cells), axis=-1))


def test_pack_rejects_bad_inputs():
  with pytest.raises(ValueError, match="multiple of 8"):
    carving.pack_cells(jnp.zeros(7, bool))
  with pytest.raises(ValueError, match="cells must be a boolean"):
    carving.pack_cells(jnp.zeros(8, jnp.int32))
  with pytest.raises(ValueError, match="bits must be uint8"):
    carving.unpack_cells(jnp.zeros(2, jnp.int32))
  with pytest.raises(ValueError, match="carved has shape"):
    carving.carve(jnp.ones(16, bool), jnp.zeros(1, jnp.uint8))


@given(st.integers(0, 2 ** 31), st.sampled_from([(4, 2), (8, 2), (8, 4), (6, 3)]),
       st.integers(1, 2))
def test_token_occupancy_is_the_max_pool(seed, sizes, batch):
  grid, tokens = sizes
  rng = np.random.default_rng(seed)
  cells = rng.uniform(size=(batch, grid ** 3)) < 0.05
  got = np.asarray(carving.token_occupancy(jnp.asarray(cells), grid_size=grid, token_grid=tokens))
  pool = grid // tokens
  want = np.zeros((batch, tokens, tokens, tokens), bool)
  for b in range(batch):
    for x, y, z in np.argwhere(cells[b].reshape(grid, grid, grid)):
      want[b, x // pool, y // pool, z // pool] = True
  np.testing.assert_array_equal(got, want.reshape(batch, -1))


def test_token_occupancy_rejects_bad_sizes():
  with pytest.raises(ValueError, match="multiple of token_grid"):
    carving.token_occupancy(jnp.ones(27, bool), grid_size=3, token_grid=2)
  with pytest.raises(ValueError, match="cells must have shape"):
    carving.token_occupancy(jnp.ones(10, bool), grid_size=2, token_grid=1)


def _reference_free(camera, depth, origin, cell, grid):
  """The carving rule cell by cell in float64 NumPy, exact footprint minimum."""
  pose = np.asarray(camera.world_from_camera, np.float64)
  k = np.asarray(camera.intrinsics, np.float64)
  height, width = depth.shape
  free = np.zeros((grid,) * 3, bool)
  square = np.zeros((grid,) * 3, bool)
  offsets = np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, -1).T
  for ijk in np.ndindex(grid, grid, grid):
    corners = origin + (np.array(ijk) + offsets) * cell
    local = (corners - pose[:3, 3]) @ pose[:3, :3]
    if local[:, 2].min() <= carving.DEFAULT_NEAR:
      continue
    u = k[0, 0] * local[:, 0] / local[:, 2] + k[0, 2]
    v = k[1, 1] * local[:, 1] / local[:, 2] + k[1, 2]
    c0, c1 = int(np.floor(u.min())) - 1, int(np.floor(u.max())) + 1
    r0, r1 = int(np.floor(v.min())) - 1, int(np.floor(v.max())) + 1
    if r0 < 0 or c0 < 0 or r1 >= height or c1 >= width:
      continue
    longest = max(r1 - r0, c1 - c0) + 1
    square[ijk] = min(r1 - r0, c1 - c0) + 1 >= 1 << (longest.bit_length() - 1)
    free[ijk] = depth[r0:r1 + 1, c0:c1 + 1].min() > local[:, 2].max()
  return free.reshape(-1), square.reshape(-1)


@pytest.mark.parametrize("eye", [(0.9, 0.3, 0.5), (-0.2, -1.0, 0.1), (0.05, 0.1, 1.2)])
def test_free_cells_match_the_brute_force_rule(eye):
  box = trimesh.creation.box(extents=(0.2, 0.3, 0.25))
  camera = _camera(eye, (0.0, 0.0, 0.0))
  obs = render_camera(Raycaster([box]), camera)
  grid = 8
  origin = np.array([-0.25, -0.25, -0.25])
  cell = 0.5 / grid
  depth = np.asarray(carving.effective_depth(obs.depth, obs.object_id, num_objects=1,
                                             static_margin=0.0))
  table = _table(jnp.asarray(depth))
  got = np.asarray(_free_cells(camera, table, jnp.asarray(origin, jnp.float32), cell,
                               grid_size=grid))
  want, square = _reference_free(camera, depth, origin, cell, grid)
  assert want.any() and square.any()
  assert not np.any(got & ~want), "the JAX rule carved a cell the exact rule keeps"
  np.testing.assert_array_equal(got[square], want[square])


def test_effective_depth_marks_static_no_hit_and_not_cast():
  depth = jnp.array([[1.0, 2.0, jnp.inf, jnp.nan]])
  ids = jnp.array([[0, 1, -1, -2]])
  got = carving.effective_depth(depth, ids, num_objects=1, static_margin=0.5)
  np.testing.assert_array_equal(got, [[1.0, 2.5, np.inf, 0.0]])


def _sphere_case(grid=24):
  sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
  obj = voxelize(sphere, grid_size=grid, token_grid=grid // 4, method="surface")
  origin = (np.asarray(obj.center) - obj.edge / 2).astype(np.float32)
  return sphere, obj, origin, obj.edge / grid


def _orbit(count, radius, width=64, height=48, seed=0):
  rng = np.random.default_rng(seed)
  directions = rng.normal(size=(count, 3))
  directions /= np.linalg.norm(directions, axis=1, keepdims=True)
  return [_camera(radius * d, (0.0, 0.0, 0.0), width=width, height=height) for d in directions]


@functools.lru_cache(maxsize=None)
def _sphere_free():
  sphere, obj, origin, cell = _sphere_case()
  raycaster = Raycaster([sphere])
  free = []
  for camera in _orbit(12, 0.45):
    obs = render_camera(raycaster, camera)
    bits = carving.view_free_cells(camera, obs.depth, obs.object_id, jnp.asarray(origin[None]),
                                   jnp.asarray([cell], jnp.float32), 0.0, grid_size=obj.grid_size,
                                   num_objects=1)
    free.append(np.asarray(carving.unpack_cells(bits))[0])
  return obj, origin, cell, np.stack(free)


def test_carving_never_removes_a_cell_of_the_true_solid():
  obj, origin, cell, free = _sphere_free()
  # The surface-aligned voxelization marks every cell the surface passes
  # through; none of them (and no interior cell) is ever proven empty.
  assert not np.any(free & obj.occupancy.reshape(1, -1))


def test_carving_removes_the_cells_in_front_of_the_surface():
  obj, origin, cell, free = _sphere_free()
  grid = obj.grid_size
  centers = origin + (np.argwhere(np.ones((grid,) * 3)) + 0.5) * cell
  radius = np.linalg.norm(centers, axis=1)
  carved = np.any(free, axis=0)
  # Cells clearly outside the sphere (two cells beyond it) are seen empty by
  # a dozen views from all around; far from the surface all of them are.
  outside = radius > 0.1 + 2 * cell
  assert carved[outside].mean() > 0.95
  assert carved[radius > 0.1 + 4 * cell].all()


def test_carving_is_monotone_and_order_free():
  obj, _, _, free = _sphere_free()
  rng = np.random.default_rng(1)
  bits = jnp.asarray(np.packbits(free, axis=-1))
  carved = jnp.ones(free.shape[1], bool)
  previous = carved
  for view in rng.permutation(len(free)):
    carved = carving.carve(carved, bits[view])
    assert not np.any(np.asarray(carved) & ~np.asarray(previous))
    previous = carved
  np.testing.assert_array_equal(carved, ~np.any(free, axis=0))


def test_static_margin_carves_the_cells_resting_on_a_table():
  table = trimesh.creation.box(extents=(1.0, 1.0, 0.05),
                               transform=trimesh.transformations.translation_matrix(
                                   (0, 0, -0.025)))
  grid = 16
  origin = np.array([-0.1, -0.1, 0.0], np.float32)
  cell = 0.2 / grid
  camera = _camera((0.3, 0.2, 0.6), (0.0, 0.0, 0.05), width=96, height=80)
  obs = render_camera(Raycaster([table]), camera)
  # The table is static geometry here: id 0 >= num_objects = 0 is not an
  # object; give the kernel one (absent) object grid.
  results = {}
  for margin in (0.0, 2 * cell):
    depth = carving.effective_depth(obs.depth, obs.object_id, num_objects=0,
                                    static_margin=margin)
    free = _free_cells(camera, _table(depth), jnp.asarray(origin), cell, grid_size=grid)
    results[margin] = np.asarray(free).reshape(grid, grid, grid)
  bottom = (slice(2, -2), slice(2, -2), 0)
  assert not results[0.0][bottom].any()
  assert results[2 * cell][bottom].all()


def test_view_free_cells_jits_once_per_shape():
  sphere, obj, origin, cell = _sphere_case(grid=8)
  raycaster = Raycaster([sphere])
  cameras = _orbit(3, 0.5, seed=3)
  before = carving.view_free_cells._cache_size()
  for camera in cameras:
    obs = render_camera(raycaster, camera)
    carving.view_free_cells(camera, obs.depth, obs.object_id, jnp.asarray(origin[None]),
                            jnp.asarray([cell], jnp.float32), 0.0, grid_size=8, num_objects=1)
  assert carving.view_free_cells._cache_size() - before <= 1


def test_carve_runs_under_jit_with_a_traced_view():
  _, _, _, free = _sphere_free()
  bits = jnp.asarray(np.packbits(free, axis=-1))

  @jax.jit
  def run(views):
    def step(carved, view):
      return carving.carve(carved, bits[view]), None
    return jax.lax.scan(step, jnp.ones(free.shape[1], bool), views)[0]

  np.testing.assert_array_equal(run(jnp.array([0, 3, 5])), ~(free[0] | free[3] | free[5]))


def test_interior_never_free_on_a_mesh_with_a_concavity():
  # An L-shaped solid (two overlapping boxes): the inner corner is free space
  # seen only from some views; the solid part stays.
  translate = trimesh.transformations.translation_matrix
  mesh = trimesh.util.concatenate([
      trimesh.creation.box(extents=(0.2, 0.06, 0.2), transform=translate((0, -0.07, 0))),
      trimesh.creation.box(extents=(0.06, 0.2, 0.2), transform=translate((-0.07, 0, 0)))])
  grid = 16
  obj = voxelize(mesh, grid_size=grid, token_grid=4, method="surface")
  origin = (np.asarray(obj.center) - obj.edge / 2).astype(np.float32)
  cell = obj.edge / grid
  raycaster = Raycaster([mesh])
  interior = ndimage.binary_erosion(obj.occupancy).reshape(-1)
  for camera in _orbit(6, 0.6, seed=5):
    obs = render_camera(raycaster, camera)
    bits = carving.view_free_cells(camera, obs.depth, obs.object_id, jnp.asarray(origin[None]),
                                   jnp.asarray([cell], jnp.float32), 0.0, grid_size=grid,
                                   num_objects=1)
    free = np.asarray(carving.unpack_cells(bits))[0]
    assert not np.any(free & obj.occupancy.reshape(-1))
    assert not np.any(free & interior)
