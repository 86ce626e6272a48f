"""Precomputation: SceneArrays shapes and pytree structure, agreement with a
direct rendering, conservative carving and metrics on real scenes, and a
whole episode under one jit."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from matisse_jax.sim import (SceneArrays, carve_view, evidence as evidence_lib,
                             initial_reconstruction, object_scene, precompute,
                             reconstruction_metrics, reconstruction_tokens, room_scene,
                             tabletop_scene, unpack_cells)
from matisse_jax.sim import carving

SAMPLES = 512


@functools.lru_cache(maxsize=None)
def _object():
  scene = object_scene("006_mustard_bottle", width=96, height=96, grid_size=32, token_grid=8)
  return scene, precompute(scene, num_samples=SAMPLES, progress=False)


@functools.lru_cache(maxsize=None)
def _tabletop():
  scene = tabletop_scene(("003_cracker_box", "025_mug", "011_banana"), seed=2, count=10,
                         width=128, height=96, grid_size=32, token_grid=8)
  return scene, precompute(scene, num_samples=SAMPLES, progress=False)


@functools.lru_cache(maxsize=None)
def _room():
  # Full resolution: at room distances a coarser image leaves parts of the
  # object between the rays (see matisse_jax.sim.carving); few candidates.
  scene = room_scene("006_mustard_bottle", seed=0, per_axis=4, grid_size=32, token_grid=8)
  return scene, precompute(scene, num_samples=SAMPLES, progress=False)


@pytest.mark.parametrize("case", [_object, _tabletop, _room])
def test_scene_arrays_have_the_documented_shapes(case):
  scene, arrays = case()
  n, o = scene.num_candidates, scene.num_objects
  q, g3 = 8 ** 3, 32 ** 3
  expected = dict(positions=((n, 3), jnp.float32), valid=((n,), jnp.bool_),
                  evidence=((n, o, q), jnp.float32), free_bits=((n, o, g3 // 8), jnp.uint8),
                  token_centers=((o, q, 3), jnp.float32), token_size=((o,), jnp.float32),
                  cube_origin=((o, 3), jnp.float32), cell_size=((o,), jnp.float32),
                  samples=((o, SAMPLES, 3), jnp.float32),
                  observed=((n, o, SAMPLES), jnp.bool_), true_occupancy=((o, g3), jnp.bool_),
                  object_centers=((o, 3), jnp.float32), target=((3,), jnp.float32),
                  ell=((), jnp.float32))
  for name, (shape, dtype) in expected.items():
    value = getattr(arrays, name)
    assert value.shape == shape and value.dtype == dtype, name
  assert arrays.cameras.batch_shape == (n,)
  assert (arrays.num_candidates, arrays.num_objects, arrays.num_tokens) == (n, o, q)
  assert arrays.metric == scene.metric and arrays.grid_size == 32 and arrays.token_grid == 8
  assert arrays.nbytes == sum(arrays.field_nbytes().values())
  np.testing.assert_array_equal(arrays.valid, scene.valid)


def test_scene_arrays_are_a_pytree_with_static_sizes():
  _, arrays = _object()
  leaves, treedef = jax.tree_util.tree_flatten(arrays)
  assert all(isinstance(leaf, jax.Array) for leaf in leaves)
  rebuilt = jax.tree_util.tree_unflatten(treedef, leaves)
  assert isinstance(rebuilt, SceneArrays) and rebuilt.metric == arrays.metric
  # ell is a leaf: it can be swept by vmap.
  swept = jax.vmap(lambda ell: arrays.__class__(**{
      **{f: getattr(arrays, f) for f in arrays.__dataclass_fields__}, "ell": ell}).ell)(
          jnp.array([0.25, 0.5]))
  np.testing.assert_allclose(swept, [0.25, 0.5])


def test_invalid_candidates_have_no_observation():
  for case in (_object, _room):
    _, arrays = case()
    invalid = ~np.asarray(arrays.valid)
    assert invalid.any()
    assert not np.asarray(arrays.evidence)[invalid].any()
    assert not np.asarray(arrays.free_bits)[invalid].any()
    assert not np.asarray(arrays.observed)[invalid].any()


def test_windowed_precompute_agrees_with_a_full_rendering():
  scene, arrays = _tabletop()
  view = int(np.flatnonzero(scene.valid)[3])
  camera = scene.camera(view)
  obs = scene.render(view)  # the whole image
  origin = arrays.cube_origin
  free = carving.view_free_cells(camera, obs.depth, obs.object_id, origin, arrays.cell_size,
                                 2.0 * float(arrays.cell_size.max()), grid_size=32,
                                 num_objects=scene.num_objects)
  np.testing.assert_array_equal(free, arrays.free_bits[view])
  evidence = evidence_lib.view_evidence(camera, np.nan_to_num(obs.points), obs.object_id,
                                        obs.cos_incidence, origin, arrays.token_size,
                                        token_grid=8, num_objects=scene.num_objects)
  np.testing.assert_allclose(evidence, arrays.evidence[view], rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("case", [_object, _tabletop, _room])
def test_no_view_carves_the_interior_of_a_true_solid(case):
  scene, arrays = case()
  free = np.asarray(unpack_cells(arrays.free_bits))  # [N, O, G^3]
  true = np.asarray(arrays.true_occupancy)
  for i in range(scene.num_objects):
    interior = ndimage.binary_erosion(true[i].reshape(32, 32, 32)).reshape(-1)
    assert not np.any(free[:, i] & interior)
    # Cells the surface passes through are kept too, up to structures thinner
    # than the spacing of the rays (a few cells at most).
    assert np.sum(np.any(free[:, i], axis=0) & true[i]) <= 0.002 * true[i].sum() + 2


def test_evidence_only_where_the_object_is_seen():
  scene, arrays = _tabletop()
  evidence = np.asarray(arrays.evidence)
  observed = np.asarray(arrays.observed)
  assert np.all(evidence >= 0)
  # A view with evidence for an object observes some of its surface, and back.
  np.testing.assert_array_equal(evidence.sum(-1) > 0, observed.any(-1))
  # Seen tokens hold true surface (the token occupancy of the truth).
  true_tokens = np.asarray(carving.token_occupancy(arrays.true_occupancy, grid_size=32,
                                                   token_grid=8))
  seen = evidence.max(axis=0) > 0
  assert np.mean(true_tokens[seen]) > 0.99


def test_tabletop_cells_resting_on_the_table_get_carved():
  scene, arrays = _tabletop()
  free = np.asarray(unpack_cells(arrays.free_bits)).any(axis=0)
  true = np.asarray(arrays.true_occupancy)
  for i in range(scene.num_objects):
    bottom = free[i].reshape(32, 32, 32)[:, :, 0]
    empty = ~true[i].reshape(32, 32, 32)[:, :, 0]
    assert bottom[empty].mean() > 0.5


@pytest.mark.parametrize("case", [_object, _tabletop])
def test_an_episode_runs_under_one_jit_and_improves_the_reconstruction(case):
  scene, arrays = case()
  views = jnp.asarray(np.flatnonzero(scene.valid)[::2][:5], jnp.int32)

  @jax.jit
  def episode(arrays, views):
    def step(carry, view):
      carved, acquired = carry
      carved = carve_view(carved, arrays, view)
      acquired = acquired.at[view].set(True)
      quality = reconstruction_metrics(arrays, carved, acquired, max_points=1024, masks=False)
      return (carved, acquired), (quality, reconstruction_tokens(carved, arrays).sum(-1))
    start = (initial_reconstruction(arrays), jnp.zeros(arrays.num_candidates, bool))
    return jax.lax.scan(step, start, views)

  (carved, _), (quality, tokens) = episode(arrays, views)
  before = reconstruction_metrics(arrays, initial_reconstruction(arrays),
                                  jnp.zeros(arrays.num_candidates, bool), max_points=1024,
                                  masks=False)
  assert np.all(np.asarray(quality.iou[-1]) > np.asarray(before.iou))
  assert np.all(np.asarray(quality.chamfer_mm[-1]) < np.asarray(before.chamfer_mm))
  assert np.all(np.diff(np.asarray(quality.coverage), axis=0) >= 0)
  assert np.all(np.diff(np.asarray(quality.iou), axis=0) >= -1e-6)
  assert np.all(np.diff(np.asarray(tokens), axis=0) <= 0)  # carving only removes
  assert float(np.asarray(quality.coverage[-1]).min()) > 0.3
  assert episode._cache_size() == 1


def test_metrics_of_the_true_occupancy():
  _, arrays = _object()
  everything = jnp.ones(arrays.num_candidates, bool)
  truth = reconstruction_metrics(arrays, arrays.true_occupancy, everything, masks=False)
  np.testing.assert_allclose(truth.iou, 1.0)
  # Surface cell centres lie within about half a cell of the true surface.
  assert float(truth.chamfer_mm[0]) < 1000 * float(arrays.cell_size[0])
  assert 0.9 < float(truth.coverage[0]) <= 1.0


def test_precompute_reports_progress_and_rejects_bad_inputs(capsys):
  scene = object_scene("061_foam_brick", width=32, height=32, grid_size=16, token_grid=4)
  precompute(scene, num_samples=64)
  assert "precompute object: view 26/26" in capsys.readouterr().err
  with pytest.raises(ValueError, match="scene must be a Scene"):
    precompute("not a scene")
  with pytest.raises(ValueError, match="num_samples"):
    precompute(scene, num_samples=0)
  _, arrays = _object()
  with pytest.raises(ValueError, match="carved must have shape"):
    reconstruction_metrics(arrays, jnp.ones((2, 5), bool), jnp.zeros(27, bool))
  with pytest.raises(ValueError, match="view must be a scalar"):
    carve_view(initial_reconstruction(arrays), arrays, jnp.array([1, 2]))
