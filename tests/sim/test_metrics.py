"""Metrics against scipy/NumPy references: Chamfer (cKDTree), coverage,
IoU, surface cells; the fixed subsampling; jit."""

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from scipy import ndimage
from scipy.spatial import cKDTree

from matisse_jax.sim import metrics


def _cloud(seed, size):
  rng = np.random.default_rng(seed)
  return rng.normal(size=(size, 3)).astype(np.float32), rng.uniform(size=size) < 0.7


def _chamfer_reference(a, b):
  if len(a) == 0 or len(b) == 0:
    return np.inf
  return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


_chamfer = jax.jit(metrics.chamfer_distance, static_argnames=("chunk",))
_coverage = jax.jit(metrics.surface_coverage, static_argnames=("chunk",))


def _padded(points, mask, size):
  """Pads to a fixed size with masked-out junk, so that one compilation serves all examples."""
  junk = np.full((size - len(points), 3), 1e3, np.float32)
  return (np.concatenate([points, junk]), np.concatenate([mask, np.zeros(len(junk), bool)]))


@given(st.integers(0, 2 ** 31), st.integers(1, 40), st.integers(1, 40),
       st.sampled_from([1, 7, 64]))
def test_chamfer_matches_ckdtree(seed, size_a, size_b, chunk):
  a, a_mask = _cloud(seed, size_a)
  b, b_mask = _cloud(seed + 1, size_b)
  want = _chamfer_reference(a[a_mask], b[b_mask])
  a, a_mask = _padded(a, a_mask, 40)
  b, b_mask = _padded(b, b_mask, 40)
  got = float(_chamfer(a, b, a_mask=jnp.asarray(a_mask), b_mask=jnp.asarray(b_mask),
                       chunk=chunk))
  if np.isinf(want):
    assert np.isinf(got)
  else:
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def test_chamfer_is_symmetric_and_zero_on_equal_sets():
  a, _ = _cloud(0, 50)
  b, _ = _cloud(1, 30)
  ab, ba = metrics.chamfer_distance(a, b), metrics.chamfer_distance(b, a)
  np.testing.assert_allclose(ab, ba, rtol=1e-6)
  assert float(metrics.chamfer_distance(a, a)) < 1e-3
  assert np.isinf(float(metrics.chamfer_distance(a, b, b_mask=jnp.zeros(30, bool))))


def test_chamfer_of_shifted_copies_is_the_shift_on_a_fine_grid():
  axis = np.linspace(0, 1, 11)
  grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
  shifted = grid + np.array([0.0, 0.0, 0.02])
  np.testing.assert_allclose(metrics.chamfer_distance(grid, shifted), 0.02, rtol=1e-3)


@given(st.integers(0, 2 ** 31), st.integers(1, 60), st.integers(0, 60),
       st.floats(0.0, 1.5))
def test_surface_coverage_matches_ckdtree(seed, num_samples, num_points, radius):
  samples, samples_mask = _cloud(seed, num_samples)
  points, points_mask = _cloud(seed + 7, num_points)
  kept = samples[samples_mask]
  if len(kept) == 0 or points_mask.sum() == 0:
    want = 0.0
  else:
    distance = cKDTree(points[points_mask]).query(kept)[0]
    want = np.mean(distance <= radius)
  samples, samples_mask = _padded(samples, samples_mask, 60)
  points, points_mask = _padded(points, points_mask, 60)
  got = float(_coverage(samples, points, radius=radius, points_mask=jnp.asarray(points_mask),
                        samples_mask=jnp.asarray(samples_mask), chunk=16))
  # Points exactly at the radius may round either way.
  assert abs(got - want) <= 1.0 / max(len(kept), 1) + 1e-6


@given(st.integers(0, 2 ** 31), st.sampled_from([(5,), (2, 3, 4), (3, 4, 4, 4)]))
def test_iou_matches_numpy(seed, shape):
  rng = np.random.default_rng(seed)
  a = rng.uniform(size=shape) < 0.4
  b = rng.uniform(size=shape) < 0.4
  got = metrics.occupancy_iou(jnp.asarray(a), jnp.asarray(b), batch_dims=1)
  axes = tuple(range(1, len(shape)))
  union = (a | b).sum(axis=axes)
  want = np.where(union > 0, (a & b).sum(axis=axes) / np.maximum(union, 1), 1.0)
  np.testing.assert_allclose(got, want, rtol=1e-6)
  assert float(metrics.occupancy_iou(jnp.zeros(4, bool), jnp.zeros(4, bool))) == 1.0
  with pytest.raises(ValueError, match="same shape"):
    metrics.occupancy_iou(jnp.zeros(4, bool), jnp.zeros(5, bool))


# (batch, grid) pairs rather than their product: each shape compiles every eager op.
@given(st.integers(0, 2 ** 31), st.sampled_from([(1, 3), (2, 6)]))
def test_surface_cells_match_scipy_erosion(seed, sizes):
  batch, grid = sizes
  rng = np.random.default_rng(seed)
  occupancy = rng.uniform(size=(batch, grid, grid, grid)) < 0.7
  got = np.asarray(metrics.surface_cells(jnp.asarray(occupancy)))
  for b in range(batch):
    interior = ndimage.binary_erosion(occupancy[b], border_value=0)
    np.testing.assert_array_equal(got[b], occupancy[b] & ~interior)


def test_sample_cells_takes_all_or_a_fixed_subset():
  # One shape (5000 cells, 100 points) for both cases: each shape compiles every eager op.
  cells = np.zeros(5000, bool)
  cells[[3, 500, 4999]] = True
  index, mask = metrics.sample_cells(jnp.asarray(cells), max_points=100)
  assert set(np.asarray(index)[np.asarray(mask)]) == {3, 500, 4999}
  assert int(mask.sum()) == 3
  many = np.random.default_rng(0).uniform(size=5000) < 0.5
  index, mask = metrics.sample_cells(jnp.asarray(many), max_points=100)
  real = np.asarray(index)[np.asarray(mask)]
  assert index.shape == (100,) and 60 <= len(real) <= 100 and len(set(real)) == len(real)
  assert many[real].all()
  again, _ = metrics.sample_cells(jnp.asarray(many), max_points=100)
  np.testing.assert_array_equal(index, again)
  # Spread over the whole index range, not the first cells.
  assert real.max() > 4000 and real.min() < 1000
  assert np.histogram(real, bins=5, range=(0, 5000))[0].min() >= 10


def test_metrics_run_under_jit_and_vmap():
  a, _ = _cloud(0, 40)
  b, _ = _cloud(1, 20)
  jitted = jax.jit(lambda a, b: metrics.chamfer_distance(a, b, chunk=8))
  np.testing.assert_allclose(jitted(a, b), _chamfer_reference(a, b), rtol=1e-4)
  batched = jax.vmap(lambda r: metrics.surface_coverage(a, b, radius=r))(jnp.array([0.0, 10.0]))
  np.testing.assert_allclose(batched, [0.0, 1.0])


def test_metrics_reject_bad_inputs():
  with pytest.raises(ValueError, match="a must have shape"):
    metrics.chamfer_distance(jnp.zeros((3, 2)), jnp.zeros((3, 3)))
  with pytest.raises(ValueError, match="b_mask"):
    metrics.chamfer_distance(jnp.zeros((3, 3)), jnp.zeros((3, 3)), b_mask=jnp.ones(2, bool))
  with pytest.raises(ValueError, match="radius"):
    metrics.surface_coverage(jnp.zeros((3, 3)), jnp.zeros((3, 3)), radius=-1.0)
  with pytest.raises(ValueError, match="occupancy"):
    metrics.surface_cells(jnp.zeros((4, 4), bool))


def _silhouette_loop(arrays, cells, camera_index, width):
  """[R] bool one object's silhouette from one camera, one object at a time (plain loop)."""
  from matisse_jax import occupancy_map  # pylint: disable=import-outside-toplevel
  camera = arrays.cameras[camera_index]
  depth = jax.jit(occupancy_map.lattice_depth, static_argnames=("grid", "width"))(
      camera, cells[None], arrays.cube_origin[:1], arrays.cell_size[:1], grid=arrays.grid_size,
      width=width)
  return np.isfinite(np.asarray(depth))


def test_mask_iou_averages_the_held_out_silhouettes_and_is_one_on_the_truth():
  from tests._fixtures import object_case  # pylint: disable=import-outside-toplevel
  arrays = object_case()[1]
  truth = np.asarray(arrays.true_occupancy)
  acquired = np.zeros(arrays.num_candidates, bool)
  acquired[[0, 5]] = True
  # A reconstruction: the truth with its upper half filled in (a coarse blob).
  grid = arrays.grid_size
  blob = truth.reshape(-1, grid, grid, grid).copy()
  blob[:, :, :, grid // 2:] |= np.any(blob, axis=-1, keepdims=True)
  blob = blob.reshape(truth.shape)
  width = 16
  got = np.asarray(metrics.mask_iou(arrays, jnp.asarray(blob), jnp.asarray(acquired), width=width))
  ious = []
  for c in np.flatnonzero(np.asarray(arrays.valid) & ~acquired):
    mine = _silhouette_loop(arrays, jnp.asarray(blob[0]), int(c), width)
    true = _silhouette_loop(arrays, jnp.asarray(truth[0]), int(c), width)
    if (mine | true).any():
      ious.append((mine & true).sum() / (mine | true).sum())
  np.testing.assert_allclose(got, [np.mean(ious)], rtol=1e-5)
  assert 0.0 < got[0] < 1.0
  np.testing.assert_allclose(metrics.mask_iou(arrays, jnp.asarray(truth), jnp.asarray(acquired),
                                              width=width), [1.0])
  assert float(metrics.mask_iou(arrays, jnp.zeros_like(truth), jnp.asarray(acquired),
                                width=width)[0]) == 0.0
  # Nothing held out: no view to judge by.
  assert np.isnan(metrics.mask_iou(arrays, jnp.asarray(truth),
                                   jnp.ones(arrays.num_candidates, bool), width=width)[0])
  with pytest.raises(ValueError, match="carved"):
    metrics.mask_iou(arrays, jnp.asarray(truth[:, :8]), jnp.asarray(acquired))
