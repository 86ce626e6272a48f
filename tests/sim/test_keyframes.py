"""Keyframe selection: the spiral, Stream3D's sequential baseline and Matisse-G's
selection against step-by-step replays, and the plateau fit against scipy."""

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, strategies as st

import matisse_jax as mj
from matisse_jax.sim import keyframes
from matisse_jax.sim import carve_view, initial_reconstruction, precompute, reconstruction_metrics
from matisse_jax.sim.trajectory import spiral_positions, trajectory_scene

FRAMES = 16


@functools.lru_cache(maxsize=None)
def _scene():
  return trajectory_scene("030_fork", num_frames=FRAMES, radius=0.5, width=64, height=64,
                          grid_size=32, token_grid=8)


@functools.lru_cache(maxsize=None)
def _arrays():
  return precompute(_scene(), num_samples=256, progress=False)


def _config(**overrides):
  options = dict(budget=6, tau_occ=0.1)
  options.update(overrides)
  return mj.planner_config(**options)


def _metrics_of(arrays, frames):
  carved = initial_reconstruction(arrays)
  acquired = np.zeros(arrays.num_candidates, bool)
  for frame in frames:
    carved = carve_view(carved, arrays, int(frame))
    acquired[int(frame)] = True
  metrics = reconstruction_metrics(arrays, carved, jnp.asarray(acquired), max_points=4096,
                                   masks=False)
  return [float(np.mean(np.asarray(m))) for m in (metrics.chamfer_mm, metrics.iou,
                                                  metrics.coverage)]


@given(st.floats(0.1, 2.0), st.integers(2, 200), st.floats(0.5, 5.0),
       st.floats(-80.0, 80.0), st.floats(-80.0, 80.0))
def test_spiral_positions_follow_their_definition(radius, frames, turns, first, last):
  center = np.array([0.3, -0.2, 0.1])
  positions = spiral_positions(center, radius=radius, num_frames=frames, turns=turns,
                               elevation_deg=(first, last))
  offsets = positions.astype(np.float64) - center
  assert positions.shape == (frames, 3)
  np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), radius, rtol=1e-5)
  elevation = np.rad2deg(np.arcsin(np.clip(offsets[:, 2] / radius, -1, 1)))
  np.testing.assert_allclose(elevation, np.linspace(first, last, frames), atol=2e-2)
  azimuth = np.arctan2(offsets[:, 1], offsets[:, 0])
  expected = 2 * np.pi * turns * np.arange(frames) / frames
  np.testing.assert_allclose(np.cos(azimuth - expected), 1.0, atol=1e-4)


def test_spiral_rejects_bad_arguments():
  with pytest.raises(ValueError, match="radius"):
    spiral_positions(np.zeros(3), radius=0.0)
  with pytest.raises(ValueError, match="num_frames"):
    spiral_positions(np.zeros(3), num_frames=1)
  with pytest.raises(ValueError, match="elevation_deg"):
    spiral_positions(np.zeros(3), elevation_deg=(90.0, 0.0))
  with pytest.raises(ValueError, match="center"):
    spiral_positions(np.zeros(2))


def test_trajectory_scene_frames_are_the_spiral_looking_at_the_object():
  scene = _scene()
  np.testing.assert_allclose(scene.positions, spiral_positions(scene.target, radius=0.5,
                                                               num_frames=FRAMES), atol=1e-6)
  pose = np.asarray(scene.cameras.world_from_camera)
  np.testing.assert_allclose(pose[:, :3, 3], scene.positions, atol=1e-6)
  to_target = scene.target[None] - scene.positions
  to_target /= np.linalg.norm(to_target, axis=1, keepdims=True)
  np.testing.assert_allclose(pose[:, :3, 2], to_target, atol=1e-5)  # optical axis (+z)
  assert scene.valid.all() and scene.setting == "object"


def test_sequential_baseline_equals_a_frame_by_frame_loop():
  arrays = _arrays()
  curve = keyframes.sequential_keyframes(arrays, memory_depth=3, num_keyframes=4)
  memory = mj.memory_init(arrays.num_objects * arrays.num_tokens, 3)
  for frame in range(FRAMES):
    evidence = np.asarray(arrays.evidence[frame]).reshape(1, -1)
    memory = mj.memory_update(memory, evidence, np.array([frame]))
    voted = np.asarray(mj.memory_vote(memory, 4))
    np.testing.assert_array_equal(curve.selected[frame], voted)
    expected = _metrics_of(arrays, voted[voted >= 0])
    got = [float(curve.chamfer_mm[frame]), float(curve.iou[frame]),
           float(curve.coverage[frame])]
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
  assert int(curve.num_views) == FRAMES == int(curve.stop)
  np.testing.assert_array_equal(curve.views, np.arange(FRAMES))


def test_greedy_keyframes_replay_selection_metrics_and_stop():
  arrays, config = _arrays(), _config()
  curve = keyframes.greedy_keyframes(arrays, config, initial_frame=2)
  episode = mj.run_episode(arrays, dataclasses.replace(config, tau_occ=jnp.float32(0.0)),
                           initial_view=2, planner="matisse-g")
  np.testing.assert_array_equal(curve.views, episode.views)
  views = np.asarray(curve.views)
  assert views[0] == 2 and len(set(views.tolist())) == config.budget
  carved, stop = initial_reconstruction(arrays), None
  for step, view in enumerate(views):
    new = carve_view(carved, arrays, int(view))
    if step >= 1 and stop is None and bool(jnp.all(mj.occupancy_change(
        carved, new, batch_dims=1) < 0.1)):
      stop = step + 1
    carved = new
    expected = _metrics_of(arrays, views[:step + 1])
    got = [float(curve.chamfer_mm[step]), float(curve.iou[step]), float(curve.coverage[step])]
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
  assert int(curve.stop) == (stop if stop is not None else config.budget)


def test_keyframes_reject_bad_arguments():
  with pytest.raises(ValueError, match="budget"):
    keyframes.greedy_keyframes(_arrays(), _config(budget=FRAMES + 1))
  with pytest.raises(ValueError, match="arrays"):
    keyframes.sequential_keyframes(None)
  with pytest.raises(ValueError, match="num_keyframes"):
    keyframes.sequential_keyframes(_arrays(), num_keyframes=0)


def _plateau(n, initial, plateau, scale):
  return plateau + (initial - plateau) * np.exp(-(n - 1.0) / scale)


# Every plateau fit below uses curves of CURVE views: the fit compiles once per length,
# and 96 is also the length of the sequential curve fitted by test_cli's keyframes run.
CURVE = 96


@given(st.floats(5.0, 50.0), st.floats(0.5, 4.0), st.floats(1.0, 15.0))
def test_plateau_fit_recovers_an_exact_curve(initial, plateau, scale):
  views = np.arange(1, CURVE + 1, dtype=np.float64)
  fit = keyframes.fit_plateau(views, _plateau(views, initial, plateau, scale))
  np.testing.assert_allclose(fit(views), _plateau(views, initial, plateau, scale),
                             atol=2e-2 * (initial - plateau))
  np.testing.assert_allclose(float(fit.scale), scale, rtol=0.05)
  expected = 1 + int(np.ceil(float(fit.scale) * np.log(1 / keyframes.PLATEAU_TOLERANCE)))
  assert int(fit.views_to_plateau) == expected


def test_plateau_fit_matches_scipy_on_noisy_data():
  rng = np.random.default_rng(0)
  views = np.arange(1, CURVE + 1, dtype=np.float64)
  values = _plateau(views, 14.0, 3.0, 6.0) + rng.normal(0, 0.3, views.shape)
  fit = keyframes.fit_plateau(views, values)
  reference, _ = scipy.optimize.curve_fit(_plateau, views, values, p0=(10.0, 2.0, 3.0))
  np.testing.assert_allclose([float(fit.initial), float(fit.plateau), float(fit.scale)],
                             reference, rtol=2e-2)


@given(st.floats(0.1, 10.0), st.floats(-5.0, 5.0))
def test_plateau_fit_is_equivariant_to_affine_units(scale_y, offset):
  views = np.arange(1, CURVE + 1, dtype=np.float64)
  values = _plateau(views, 10.0, 2.0, 4.0) + np.sin(views) * 0.2
  base = keyframes.fit_plateau(views, values)
  moved = keyframes.fit_plateau(views, scale_y * values + offset)
  np.testing.assert_allclose(float(moved.plateau), scale_y * float(base.plateau) + offset,
                             rtol=1e-3, atol=1e-3 * scale_y)
  np.testing.assert_allclose(float(moved.scale), float(base.scale), rtol=1e-3)


def test_plateau_fit_ignores_masked_and_nan_points_and_flat_curves():
  views = np.arange(1, CURVE + 1, dtype=np.float64)
  values = _plateau(views, 9.0, 1.0, 3.0)
  spoiled = values.copy()
  spoiled[15:] = np.nan
  fit = keyframes.fit_plateau(views, spoiled)
  np.testing.assert_allclose(fit(views[:15]), values[:15], atol=0.1)
  rising = keyframes.fit_plateau(views, 1.0 + 0.01 * views)
  assert int(rising.views_to_plateau) == 1
  with pytest.raises(ValueError, match="3 finite"):
    keyframes.fit_plateau(views[:2], values[:2])
  with pytest.raises(ValueError, match="values"):
    keyframes.fit_plateau(views, values[:-1])
