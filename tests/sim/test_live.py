"""Live observation: a candidate's live view equals its precomputed row; an
off-grid pose carves conservatively and sees only true surface; the refined
episode with refinement off replays run_episode(planner="matisse-g")."""

import functools

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy import ndimage

import matisse_jax as mj
from matisse_jax import refine as refine_lib
from matisse_jax.camera import make_camera, look_at
from matisse_jax.episode import run_episode
from matisse_jax.sim.metrics import episode_metrics
from matisse_jax.sim import (carve_view, carving, initial_reconstruction, object_scene,
                             precompute, reconstruction_metrics)
from matisse_jax import sim
from matisse_jax.sim import live
from tests._fixtures import object_case

BUDGET = 4


def _scene():
  return object_case()  # the session's scenes (tests/_fixtures.py)


def _solid():
  # A solid, round object: a thin one (the fork) has parts between the rays
  # at 64x64, which carving cannot keep (see matisse_jax.sim.carving).
  return object_case("013_apple")


def test_live_observation_of_a_candidate_equals_its_precomputed_row():
  scene, arrays = _scene()
  samples = np.asarray(arrays.samples)
  for view in np.flatnonzero(scene.valid):
    row = live.render_observation(scene, scene.camera(int(view)), samples)
    assert row.evidence.dtype == np.float32 and row.free_bits.dtype == np.uint8
    np.testing.assert_array_equal(row.evidence, np.asarray(arrays.evidence[view]))
    np.testing.assert_array_equal(row.free_bits, np.asarray(arrays.free_bits[view]))
    np.testing.assert_array_equal(row.observed, np.asarray(arrays.observed[view]))


def _camera_at(scene, direction, distance):
  direction = np.asarray(direction, np.float64)
  eye = np.asarray(scene.target, np.float64) + distance * direction / np.linalg.norm(direction)
  pose = look_at(jnp.asarray(eye, jnp.float32), jnp.asarray(scene.target))
  return make_camera(scene.cameras.intrinsics[0], pose, width=scene.width, height=scene.height)


# Up to 0.7 m: carving is conservative while the rays sample the surface densely enough
# (matisse_jax.sim.carving); from straight below, the apple's flat bottom layer falls
# between the rays past about 0.75 m (7 true cells carved at 0.75 m, 50 at 0.8 m).
@settings(max_examples=6)
@given(direction=st.tuples(*[st.floats(-1.0, 1.0)] * 3).filter(
    lambda d: np.linalg.norm(d) > 0.2), distance=st.floats(0.3, 0.7))
def test_an_off_grid_pose_carves_conservatively_and_sees_true_surface(direction, distance):
  scene, arrays = _solid()
  row = live.render_observation(scene, _camera_at(scene, direction, distance),
                                np.asarray(arrays.samples))
  true = np.asarray(arrays.true_occupancy)[0]
  free = np.asarray(carving.unpack_cells(jnp.asarray(row.free_bits)))[0]
  interior = ndimage.binary_erosion(true.reshape(32, 32, 32)).reshape(-1)
  assert not np.any(free & interior)
  assert np.sum(free & true) <= 0.002 * true.sum() + 2
  true_tokens = np.asarray(carving.token_occupancy(arrays.true_occupancy, grid_size=32,
                                                   token_grid=8))[0]
  seen = row.evidence[0] > 0
  assert np.all(row.evidence >= 0) and np.all(true_tokens[seen])
  assert (row.evidence.sum() > 0) == row.observed.any()


def test_observe_rejects_bad_inputs():
  scene, arrays = _scene()
  samples = np.asarray(arrays.samples)
  with pytest.raises(ValueError, match="camera"):
    live.render_observation(scene, arrays.cameras, samples)
  with pytest.raises(ValueError, match="samples"):
    live.render_observation(scene, scene.camera(0), samples[0])
  with pytest.raises(ValueError, match="scene"):
    live.render_observation(arrays, scene.camera(0), samples)
  small = make_camera(scene.cameras.intrinsics[0], scene.cameras.world_from_camera[0],
                      width=32, height=32)
  with pytest.raises(ValueError, match="camera"):
    live.render_observation(scene, small, samples)


def _config(**overrides):
  options = dict(tau_occ=0.0, horizon=2, budget=BUDGET)
  options.update(overrides)
  return mj.planner_config(**options)


def test_without_refinement_the_live_episode_replays_run_episode():
  scene, arrays = _scene()
  first = int(np.flatnonzero(scene.valid)[0])
  # tau_occ = 0.05 lets objects freeze, so the termination path is compared too.
  for config in (_config(), _config(tau_occ=0.05)):
    reference = run_episode(arrays, config, initial_view=first, planner="matisse-g")
    expected = episode_metrics(arrays, reference, masks=False)
    result = live.run_refined_episode(scene, arrays, config, initial_view=first, refine=False)
    np.testing.assert_array_equal(result.views, np.asarray(reference.views))
    assert result.num_views == int(reference.num_views)
    np.testing.assert_array_equal(result.carved, np.asarray(reference.occupancy))
    np.testing.assert_array_equal(result.active, np.asarray(reference.active))
    np.testing.assert_allclose(result.deltas, np.asarray(reference.deltas), rtol=1e-6)
    for name in ("chamfer_mm", "iou", "coverage"):
      np.testing.assert_allclose(getattr(result.metrics, name), getattr(expected, name),
                                 rtol=1e-6)
    count = result.num_views
    np.testing.assert_array_equal(result.positions[:count],
                                  np.asarray(arrays.positions)[result.views[:count]])
    assert not result.kept.any()
    np.testing.assert_array_equal(result.true_gains[1:count], result.discrete_gains[1:count])
  # Per-view metrics (tau_occ = 0: nothing freezes) against a replay of the carving.
  carved, acquired = initial_reconstruction(arrays), np.zeros(arrays.num_candidates, bool)
  result = live.run_refined_episode(scene, arrays, _config(), initial_view=first, refine=False)
  for step, view in enumerate(result.views):
    carved = carve_view(carved, arrays, int(view))
    acquired[view] = True
    expected = reconstruction_metrics(arrays, carved, jnp.asarray(acquired), masks=False)
    for name in ("chamfer_mm", "iou", "coverage"):
      np.testing.assert_allclose(getattr(result.metrics_per_view, name)[step],
                                 getattr(expected, name), rtol=1e-6)


def test_refined_episode_takes_feasible_poses_and_never_lowers_the_planned_score():
  scene, arrays = _scene()
  first = int(np.flatnonzero(scene.valid)[0])
  space = refine_lib.action_space(scene)
  result = live.run_refined_episode(scene, arrays, _config(), initial_view=first, steps=8)
  count = result.num_views
  views = result.views[:count]
  assert count == BUDGET and len(set(views.tolist())) == count
  assert np.all(np.asarray(arrays.valid)[views]) and views[0] == first
  candidates = np.asarray(arrays.positions)[views]
  np.testing.assert_array_equal(result.positions[~result.kept], candidates[~result.kept[:count]])
  assert np.all(np.any(result.positions[result.kept] != candidates[result.kept[:count]], axis=1))
  assert np.all(result.true_gains[1:] >= result.discrete_gains[1:])
  true_tokens = carving.token_occupancy(arrays.true_occupancy, grid_size=32, token_grid=8)
  ok = refine_lib.feasible(space, jnp.asarray(result.positions[:count]), arrays.token_centers,
                           arrays.token_size, true_tokens)
  assert bool(jnp.all(ok))  # clear of the true geometry too
  assert np.all(np.isfinite(result.plan_seconds[1:])) and np.isnan(result.plan_seconds[0])
  assert 0.0 < float(result.metrics.coverage[0]) <= 1.0


def test_run_refined_episode_rejects_bad_inputs():
  scene, arrays = _scene()
  with pytest.raises(ValueError, match="initial_view"):
    live.run_refined_episode(scene, arrays, _config(), initial_view=int(np.flatnonzero(
        ~scene.valid)[0]))
  with pytest.raises(ValueError, match="planner"):
    live.run_refined_episode(scene, arrays, _config(), initial_view=0, planner="random")
  with pytest.raises(ValueError, match="config"):
    live.run_refined_episode(scene, arrays, None, initial_view=0)


def test_observe_is_a_deprecated_alias_of_render_observation():
  scene, arrays = object_case()
  samples = np.asarray(arrays.samples)
  with pytest.warns(DeprecationWarning, match="render_observation"):
    old = sim.observe(scene, scene.camera(0), samples)
  new = sim.render_observation(scene, scene.camera(0), samples)
  np.testing.assert_array_equal(old.evidence, new.evidence)
