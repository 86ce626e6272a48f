"""Padded scenes: a padded scene plays exactly the episode of the unpadded one
(views, memory, carving, Deltas, metrics of the real objects); padding values,
stacking of scenes with different object counts, bad arguments."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import matisse_jax as mj
from matisse_jax.episode import run_episode
from matisse_jax.sim.metrics import episode_metrics
from matisse_jax.sim import initial_reconstruction, tabletop_scene
from matisse_jax.sim import precompute
from matisse_jax.sim.batch import num_scenes, pad_objects, scene_at, stack_scenes
from tests._fixtures import tabletop_case

PADDED = 4


def _tabletop(names=("025_mug", "011_banana"), seed=2):
  return tabletop_case(names, seed)[1]  # the session's scenes (tests/_fixtures.py)


def _config(arrays, **overrides):
  options = dict(tau_occ=0.05, horizon=2, budget=4,
                 ell=float(arrays.ell))
  options.update(overrides)
  return mj.planner_config(**options)


def _first(arrays):
  return int(np.flatnonzero(np.asarray(arrays.valid))[0])


@pytest.mark.parametrize("planner", ["matisse-g", "random", "oracle"])
def test_a_padded_scene_plays_the_same_episode(planner):
  arrays = _tabletop()
  padded = pad_objects(arrays, PADDED)
  real = arrays.num_objects
  key = jax.random.PRNGKey(1)
  config = _config(arrays)
  plain = run_episode(arrays, config, initial_view=_first(arrays), planner=planner, key=key)
  pad = run_episode(padded, config, initial_view=_first(arrays), planner=planner, key=key)
  np.testing.assert_array_equal(pad.views, plain.views)
  np.testing.assert_array_equal(pad.num_views, plain.num_views)
  np.testing.assert_array_equal(pad.acquired, plain.acquired)
  np.testing.assert_array_equal(pad.occupancy[:real], plain.occupancy)
  np.testing.assert_array_equal(pad.memory.evidence[:real], plain.memory.evidence)
  np.testing.assert_array_equal(pad.memory.frames[:real], plain.memory.frames)
  np.testing.assert_array_equal(pad.deltas[:, :real], plain.deltas)
  np.testing.assert_array_equal(pad.active[:real], plain.active)
  # Padded objects: inactive, never observed, never carved, no Delta.
  assert not np.any(np.asarray(pad.active[real:]))
  assert np.all(np.asarray(pad.memory.frames[real:]) == mj.EvidenceMemory.EMPTY)
  assert not np.any(np.asarray(pad.occupancy[real:]))
  assert np.all(np.asarray(pad.deltas[:, real:]) == 0.0)
  plain_metrics, pad_metrics = episode_metrics(arrays, plain, masks=False), episode_metrics(
      padded, pad, masks=False)
  for name in ("chamfer_mm", "iou", "coverage"):
    values = np.asarray(getattr(pad_metrics, name))
    np.testing.assert_array_equal(values[:real], getattr(plain_metrics, name))
    assert np.all(np.isnan(values[real:]))


def test_termination_ignores_padded_objects():
  # tau_occ = 1 freezes every real object at the second view; padded ones must not
  # keep the episode going.
  arrays = _tabletop()
  config = _config(arrays, tau_occ=1.0)
  result = run_episode(pad_objects(arrays, PADDED), config, initial_view=_first(arrays),
                       planner="matisse-g")
  assert int(result.num_views) == 2 and not np.any(np.asarray(result.active))


@settings(max_examples=6, deadline=None)
@given(extra=st.integers(0, 3))
def test_padding_values(extra):
  arrays = _tabletop()
  real = arrays.num_objects
  padded = pad_objects(arrays, real + extra)
  assert padded.num_objects == real + extra
  np.testing.assert_array_equal(padded.object_mask, np.arange(real + extra) < real)
  for field in dataclasses.fields(arrays):
    if field.metadata.get("static") or field.name == "object_mask":
      continue
    for a, b in zip(jax.tree_util.tree_leaves(getattr(arrays, field.name)),
                    jax.tree_util.tree_leaves(getattr(padded, field.name))):
      a, b = np.asarray(a), np.asarray(b)
      if a.shape == b.shape:  # fields without an object axis are unchanged
        np.testing.assert_array_equal(a, b)
        continue
      axis = 1 if field.name in ("evidence", "free_bits", "observed") else 0
      np.testing.assert_array_equal(np.take(b, range(real), axis=axis), a)
      tail = np.take(b, range(real, real + extra), axis=axis)
      if field.name in ("evidence", "free_bits", "observed", "true_occupancy"):
        assert not np.any(tail)
      else:
        assert np.all(np.isfinite(tail))
  cells = np.asarray(initial_reconstruction(padded))
  assert cells[:real].all() and not cells[real:].any()


def test_stack_scenes_pads_to_the_largest_and_round_trips():
  small = _tabletop()
  large = _tabletop(("025_mug", "011_banana", "061_foam_brick"), seed=3)
  stacked = stack_scenes([small, large])
  assert num_scenes(stacked) == 2
  np.testing.assert_array_equal(stacked.object_mask, [[True, True, False], [True] * 3])
  assert stacked.evidence.shape[:3] == (2, small.num_candidates, 3)
  back = scene_at(stacked, 0)
  np.testing.assert_array_equal(back.evidence, pad_objects(small, 3).evidence)
  np.testing.assert_array_equal(back.free_bits, pad_objects(small, 3).free_bits)
  np.testing.assert_array_equal(scene_at(stacked, 1).token_centers, large.token_centers)


def test_stacked_scenes_pad_their_static_boxes_with_a_far_box_that_hides_nothing():
  small = _tabletop()
  more = dataclasses.replace(small, occluder_boxes=jnp.concatenate(
      [small.occluder_boxes, small.occluder_boxes + 0.5]))
  stacked = stack_scenes([small, more])
  assert stacked.occluder_boxes.shape == (2, more.occluder_boxes.shape[0], 2, 3)
  padded = scene_at(stacked, 0)
  cameras = small.cameras
  occupied = jnp.ones((small.num_objects, small.num_tokens), bool)
  uncertainty = jnp.ones(occupied.shape, jnp.float32)
  active = jnp.ones(small.num_objects, bool)
  gains = lambda boxes: mj.scene_gains(cameras, small.token_centers, occupied, uncertainty,  # noqa: E731
                                       active, token_size=small.token_size,
                                       occluder_boxes=boxes)
  np.testing.assert_array_equal(gains(padded.occluder_boxes), gains(small.occluder_boxes))


def test_bad_arguments_raise():
  arrays = _tabletop()
  with pytest.raises(ValueError, match="num_objects"):
    pad_objects(arrays, arrays.num_objects - 1)
  with pytest.raises(ValueError, match="num_objects"):
    pad_objects(arrays, 2.0)
  with pytest.raises(ValueError, match="scenes"):
    stack_scenes([])
  with pytest.raises(ValueError, match="scenes"):
    stack_scenes([arrays, "not a scene"])
  fewer = dataclasses.replace(arrays, positions=arrays.positions[:5], valid=arrays.valid[:5])
  with pytest.raises(ValueError, match="num_candidates"):
    stack_scenes([arrays, fewer])
