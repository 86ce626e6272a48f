"""Tests of evidential uncertainty and information gain against float64 NumPy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from matisse_jax.memory import accumulated_evidence, memory_init, memory_update
from matisse_jax.uncertainty import (evidential_uncertainty, token_information_gain,
                                     view_information_gain)

# A scalar, a vector and a matrix (with a side of 1): every new shape compiles each
# eager op again, so a few fixed shapes stand for the ranks 0 to 2.
_shapes = st.sampled_from([(), (1,), (4,), (3, 1), (2, 4)])
_evidence = st.floats(0.0, 1e4, width=32)
_alphas = st.floats(1e-3, 1e3)


def _evidence_arrays(shape):
  return hnp.arrays(np.float32, shape, elements=_evidence)


@given(data=st.data(), shape=_shapes, alpha=_alphas)
def test_uncertainty_is_in_unit_interval_and_non_increasing(data, shape, alpha):
  accumulated = data.draw(_evidence_arrays(shape))
  more = accumulated + data.draw(_evidence_arrays(shape))
  u = np.asarray(evidential_uncertainty(accumulated, alpha))
  u_more = np.asarray(evidential_uncertainty(more, alpha))
  assert u.shape == shape
  assert np.all(u > 0) and np.all(u <= 1)
  assert np.all(u_more <= u)
  expected = alpha / (alpha + accumulated.astype(np.float64))
  np.testing.assert_allclose(u, expected, rtol=2e-6)


def test_uncertainty_is_one_without_evidence():
  u = evidential_uncertainty(np.zeros((3,), np.float32), 0.7)
  np.testing.assert_allclose(np.asarray(u), np.ones(3), rtol=1e-7)


def test_uncertainty_broadcasts_over_alpha_and_vmaps():
  accumulated = np.linspace(0, 5, 6, dtype=np.float32)
  alphas = np.array([0.5, 1.0, 3.0], np.float32)
  broadcast = evidential_uncertainty(accumulated, alphas[:, None])
  vmapped = jax.vmap(evidential_uncertainty, in_axes=(None, 0))(accumulated, alphas)
  looped = np.stack([np.asarray(evidential_uncertainty(accumulated, a)) for a in alphas])
  np.testing.assert_allclose(np.asarray(broadcast), looped, rtol=1e-7)
  np.testing.assert_allclose(np.asarray(vmapped), looped, rtol=1e-7)
  jitted = jax.jit(evidential_uncertainty)(accumulated, alphas[:, None])
  np.testing.assert_allclose(np.asarray(jitted), looped, rtol=1e-7)


def test_uncertainty_of_the_memory_never_grows():
  rng = np.random.default_rng(0)
  memory = memory_init(32, 3)
  previous = np.asarray(evidential_uncertainty(accumulated_evidence(memory), 1.0))
  for step in range(6):
    evidence = rng.random((4, 32), np.float32) * (rng.random((4, 32)) < 0.5)
    memory = memory_update(memory, evidence, rng.integers(0, 10, 4))
    current = np.asarray(evidential_uncertainty(accumulated_evidence(memory), 1.0))
    assert np.all(current <= previous), step
    previous = current
  assert np.any(previous < 1)


@given(data=st.data(), shape=_shapes, alpha=_alphas, dim=st.integers(1, 64))
def test_token_gain_is_nonnegative_and_the_log_formula(data, shape, alpha, dim):
  accumulated = data.draw(_evidence_arrays(shape))
  candidate = data.draw(_evidence_arrays(shape))
  gain = np.asarray(token_information_gain(accumulated, candidate, alpha, dim))
  assert gain.shape == shape
  assert np.all(gain >= 0)
  # float64 log1p: np.log(1 + x) would itself round tiny ratios to 0.
  expected = dim / 2 * np.log1p(candidate.astype(np.float64)
                                / (alpha + accumulated.astype(np.float64)))
  np.testing.assert_allclose(gain, expected, rtol=1e-5, atol=1e-30)


@given(data=st.data(), alpha=_alphas)
def test_token_gain_grows_with_candidate_evidence_and_shrinks_with_evidence(data, alpha):
  accumulated = data.draw(_evidence_arrays((5,)))
  candidate = data.draw(_evidence_arrays((5,)))
  extra = data.draw(_evidence_arrays((5,)))
  base = np.asarray(token_information_gain(accumulated, candidate, alpha, 8))
  assert np.all(np.asarray(token_information_gain(accumulated, candidate + extra, alpha, 8))
                >= base)
  assert np.all(np.asarray(token_information_gain(accumulated + extra, candidate, alpha, 8))
                <= base)


def test_token_gain_with_array_dim_broadcasts():
  accumulated = np.array([0.0, 1.0, 4.0], np.float32)
  candidate = np.array([1.0, 1.0, 2.0], np.float32)
  dims = np.array([[2.0], [8.0]], np.float32)
  gain = np.asarray(token_information_gain(accumulated, candidate, 1.0, dims))
  assert gain.shape == (2, 3)
  expected = dims / 2 * np.log1p(candidate / (1.0 + accumulated))
  np.testing.assert_allclose(gain, expected, rtol=1e-6)


def test_token_gain_of_a_view_without_evidence_is_zero():
  gain = token_information_gain(np.array([0.0, 3.0], np.float32),
                                np.zeros(2, np.float32), 1.0, 8)
  np.testing.assert_array_equal(np.asarray(gain), np.zeros(2))


def test_view_gain_is_first_order_of_token_gain():
  # Theorem 3: with M_c = eps * 1[visible] and small eps, the summed exact gain
  # is (d / 2) (eps / alpha) IG_hat.
  rng = np.random.default_rng(1)
  accumulated = (rng.random(50) * 5).astype(np.float32)
  visible = rng.random(50) < 0.5
  occupied = rng.random(50) < 0.7
  alpha, eps, dim = 2.0, 1e-3, 8
  candidate = (eps * (visible & occupied)).astype(np.float32)
  exact = np.sum(np.asarray(token_information_gain(accumulated, candidate, alpha, dim)))
  u = evidential_uncertainty(accumulated, alpha)
  approx = dim / 2 * eps / alpha * float(view_information_gain(u, visible, occupied))
  np.testing.assert_allclose(exact, approx, rtol=2e-3)


@given(data=st.data(), num_candidates=st.sampled_from([1, 3]), num_tokens=st.sampled_from([1, 6]))
def test_view_gain_matches_numpy_and_broadcasts(data, num_candidates, num_tokens):
  u = data.draw(hnp.arrays(np.float32, (num_tokens,), elements=st.floats(0, 1, width=32)))
  visible = data.draw(hnp.arrays(np.bool_, (num_candidates, num_tokens)))
  occupied = data.draw(hnp.arrays(np.bool_, (num_tokens,)))
  gain = np.asarray(view_information_gain(u, visible, occupied))
  assert gain.shape == (num_candidates,)
  expected = [sum(float(u[q]) for q in range(num_tokens) if visible[c, q] and occupied[q])
              for c in range(num_candidates)]
  np.testing.assert_allclose(gain, expected, rtol=1e-6, atol=1e-7)
  vmapped = jax.vmap(view_information_gain, in_axes=(None, 0, None))(u, visible, occupied)
  np.testing.assert_allclose(np.asarray(vmapped), gain, rtol=1e-7)
  jitted = jax.jit(view_information_gain)(u, visible, occupied)
  np.testing.assert_allclose(np.asarray(jitted), gain, rtol=1e-7)


@pytest.mark.parametrize("accumulated,alpha,match", [
    (np.ones(3, np.float32), 0.0, "alpha"),
    (np.ones(3, np.float32), -1.0, "alpha"),
    (np.ones(3, np.float32), np.array([1.0, 0.0, 1.0]), "alpha"),
    (-np.ones(3, np.float32), 1.0, "accumulated"),
    (np.array([np.nan], np.float32), 1.0, "accumulated"),
    (np.ones(3, np.int32), 1.0, "accumulated"),
    (np.ones(3, np.float32), np.ones(2), "broadcast"),
])
def test_uncertainty_rejects_bad_inputs(accumulated, alpha, match):
  with pytest.raises(ValueError, match=match):
    evidential_uncertainty(accumulated, alpha)
  with pytest.raises(ValueError, match=match):
    token_information_gain(accumulated, np.ones(3, np.float32), alpha, 4)


@pytest.mark.parametrize("candidate,dim,match", [
    (-np.ones(3, np.float32), 4, "candidate_evidence"),
    (np.ones(3, np.int32), 4, "candidate_evidence"),
    (np.ones(3, np.float32), 0, "dim"),
    (np.ones(3, np.float32), True, "dim"),
    (np.ones(3, np.float32), np.array([2.0, -1.0, 2.0]), "dim"),
    (np.ones(4, np.float32), 4, "broadcast"),
])
def test_token_gain_rejects_bad_inputs(candidate, dim, match):
  with pytest.raises(ValueError, match=match):
    token_information_gain(np.ones(3, np.float32), candidate, 1.0, dim)


@pytest.mark.parametrize("u,visible,occupied,match", [
    (np.ones(3, np.float32), np.ones(3), np.ones(3, bool), "visible"),
    (np.ones(3, np.float32), np.ones(3, bool), np.ones(3, np.int32), "occupied"),
    (np.ones(3, np.int32), np.ones(3, bool), np.ones(3, bool), "uncertainty"),
    (np.ones(3, np.float32), np.ones(4, bool), np.ones(3, bool), "broadcast"),
    (np.float32(1.0), np.ones(3, bool), np.ones(3, bool), "uncertainty"),
])
def test_view_gain_rejects_bad_inputs(u, visible, occupied, match):
  with pytest.raises(ValueError, match=match):
    view_information_gain(u, visible, occupied)


def test_value_checks_are_skipped_under_jit():
  accumulated = jnp.array([-0.5, 1.0])
  u = jax.jit(evidential_uncertainty)(accumulated, jnp.float32(-1.0))
  gain = jax.jit(token_information_gain, static_argnums=3)(accumulated, accumulated, 0.0, 4)
  assert u.shape == (2,) and gain.shape == (2,)
