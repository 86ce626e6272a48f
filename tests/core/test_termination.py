"""Tests for matisse_jax.termination: occupancy change and stability."""

import jax
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from matisse_jax import termination

_SHAPES = st.sampled_from([(5,), (3, 4), (2, 3, 4), (4, 4, 4)])


def reference_change(previous, current):
  """Counts over every cell, by a flat Python loop."""
  changed = union = 0
  for p, c in zip(np.ravel(previous).tolist(), np.ravel(current).tolist()):
    changed += p != c
    union += p or c
  return 0.0 if union == 0 else changed / union


def _grids(seed, shape, density):
  rng = np.random.default_rng(seed)
  previous = rng.uniform(size=shape) < density
  flips = rng.uniform(size=shape) < rng.choice([0.0, 0.05, 0.5])
  return previous, previous ^ flips


@given(seed=st.integers(0, 2 ** 32 - 1), shape=_SHAPES,
       density=st.sampled_from([0.0, 0.1, 0.5, 1.0]))
def test_change_matches_reference_is_bounded_symmetric_and_zero_iff_equal(seed, shape, density):
  previous, current = _grids(seed, shape, density)
  forward = float(termination.occupancy_change(previous, current))
  backward = float(termination.occupancy_change(current, previous))
  np.testing.assert_allclose(forward, reference_change(previous, current), rtol=1e-6)
  assert 0.0 <= forward <= 1.0
  assert forward == backward
  assert (forward == 0.0) == bool(np.array_equal(previous, current))
  assert float(termination.occupancy_change(previous, previous)) == 0.0


def test_change_known_values():
  empty = np.zeros((4, 4, 4), bool)
  assert float(termination.occupancy_change(empty, empty)) == 0.0
  one = empty.copy()
  one[0, 0, 0] = True
  assert float(termination.occupancy_change(empty, one)) == 1.0
  a = np.array([True, True, True, False])
  b = np.array([True, True, False, True])
  np.testing.assert_allclose(float(termination.occupancy_change(a, b)), 0.5)  # 2 of 4


@given(seed=st.integers(0, 2 ** 32 - 1))
def test_batch_dims_vmap_and_jit_equal_a_loop(seed):
  rng = np.random.default_rng(seed)
  previous = rng.uniform(size=(2, 3, 4, 4)) < 0.3
  current = previous ^ (rng.uniform(size=(2, 3, 4, 4)) < 0.2)
  looped = np.array([[reference_change(previous[i, j], current[i, j]) for j in range(3)]
                     for i in range(2)])
  batched = np.asarray(termination.occupancy_change(previous, current, batch_dims=2))
  assert batched.shape == (2, 3) and batched.dtype == np.float32
  np.testing.assert_allclose(batched, looped, rtol=1e-6)
  vmapped = jax.vmap(jax.vmap(termination.occupancy_change))(previous, current)
  np.testing.assert_allclose(np.asarray(vmapped), looped, rtol=1e-6)
  jitted = jax.jit(termination.occupancy_change, static_argnames="batch_dims")(
      previous, current, batch_dims=1)
  expected = [reference_change(previous[i], current[i]) for i in range(2)]
  np.testing.assert_allclose(np.asarray(jitted), expected, rtol=1e-6)


def test_is_stable_threshold_is_strict_and_needs_a_previous_grid():
  a = np.array([True, True, True, False])
  b = np.array([True, True, True, True])  # change 1/4
  assert not bool(termination.is_stable(a, b, tau_occ=0.25, has_previous=True))
  assert bool(termination.is_stable(a, b, tau_occ=0.3, has_previous=True))
  assert not bool(termination.is_stable(a, b, tau_occ=0.3, has_previous=False))
  assert not bool(termination.is_stable(a, a, tau_occ=0.0, has_previous=True))
  assert bool(termination.is_stable(a, a, tau_occ=0.1, has_previous=True))


def test_is_stable_batched_and_traced():
  rng = np.random.default_rng(0)
  previous = rng.uniform(size=(4, 3, 3, 3)) < 0.5
  current = previous.copy()
  current[1] = ~current[1]
  has_previous = np.array([True, True, False, True])
  fn = jax.jit(lambda p, c, t, h: termination.is_stable(p, c, tau_occ=t, has_previous=h,
                                                        batch_dims=1))
  got = np.asarray(fn(previous, current, 0.1, has_previous))
  change = np.array([reference_change(p, c) for p, c in zip(previous, current)])
  np.testing.assert_array_equal(got, has_previous & (change < 0.1))
  np.testing.assert_array_equal(
      got, np.asarray(termination.is_stable(previous, current, tau_occ=0.1,
                                            has_previous=has_previous, batch_dims=1)))


@pytest.mark.parametrize("previous,current,kwargs,match", [
    (np.zeros((4, 4), bool), np.zeros((4, 5), bool), {}, "same shape"),
    (np.zeros((4, 4), np.int32), np.zeros((4, 4), bool), {}, "previous"),
    (np.zeros((4, 4), bool), np.zeros((4, 4), np.float32), {}, "current"),
    (np.zeros((4, 4), bool), np.zeros((4, 4), bool), dict(batch_dims=3), "batch_dims"),
    (np.zeros((4, 4), bool), np.zeros((4, 4), bool), dict(batch_dims=-1), "batch_dims"),
])
def test_change_rejects_bad_input(previous, current, kwargs, match):
  with pytest.raises(ValueError, match=match):
    termination.occupancy_change(previous, current, **kwargs)


@pytest.mark.parametrize("kwargs,match", [
    (dict(tau_occ=-0.1, has_previous=True), "tau_occ"),
    (dict(tau_occ=np.ones(2), has_previous=True), "tau_occ"),
    (dict(tau_occ=0.1, has_previous=1), "has_previous"),
    (dict(tau_occ=0.1, has_previous=np.ones(3, bool)), "has_previous"),
])
def test_is_stable_rejects_bad_input(kwargs, match):
  grid = np.zeros((2, 4), bool)
  with pytest.raises(ValueError, match=match):
    termination.is_stable(grid, grid, batch_dims=1, **kwargs)
