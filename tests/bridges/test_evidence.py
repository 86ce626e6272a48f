"""Mass-relative evidence: torch and JAX agree with a straightforward NumPy loop."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")

import jax.numpy as jnp  # noqa: E402

from bridges import (evidence_from_statistics, mass_relative_evidence,  # noqa: E402
                     patch_attention_statistics, to_jax)
from matisse_jax.attention_evidence import (evidence_from_statistics_jax,  # noqa: E402
                                            mass_relative_evidence_jax,
                                            patch_attention_statistics_jax)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def reference_evidence(logits, patch_start, patch_end, kappa):
  """Loops over views, batch rows, heads and tokens, in float64."""
  logits = np.asarray(logits, np.float64)
  if logits.ndim == 4:
    logits = logits[:, None]
  num_views, batch, heads, num_tokens, _ = logits.shape
  num_patches = patch_end - patch_start
  mass = np.zeros((num_views, num_tokens))
  confidence = np.zeros((num_views, num_tokens))
  for v in range(num_views):
    for q in range(num_tokens):
      total_mass = total_conf = 0.0
      for b in range(batch):
        for h in range(heads):
          row = logits[v, b, h, q]
          p = np.exp(row - row.max())
          p /= p.sum()
          patch = p[patch_start:patch_end]
          m = patch.sum()
          renormalized = patch / m
          entropy = -sum(x * math.log(x) for x in renormalized if x > 0)
          if num_patches == 1:
            c = 1.0
          else:
            c = min(max(1.0 - entropy / math.log(num_patches), 0.0), 1.0)
          total_mass += m
          total_conf += c
      mass[v, q] = total_mass / (batch * heads)
      confidence[v, q] = total_conf / (batch * heads)
  evidence = np.zeros_like(mass)
  for v in range(num_views):
    for q in range(num_tokens):
      mean = sum(mass[u, q] for u in range(num_views)) / num_views
      evidence[v, q] = max(1.0 + kappa * (mass[v, q] - mean), 1e-6) * confidence[v, q]
  return mass, confidence, evidence


def random_logits(shape, seed=0, scale=3.0):
  generator = torch.Generator().manual_seed(seed)
  return torch.randn(shape, generator=generator) * scale


@pytest.mark.parametrize("shape, patch", [
    ((3, 2, 5, 12), (5, 12)),  # DINO-like: class + 4 registers, patches to the end
    ((4, 1, 7, 9), (2, 6)),  # patches in the middle
    ((2, 2, 3, 2, 10), (1, 10)),  # a batch axis
    ((1, 3, 4, 6), (0, 6)),  # one view: evidence = confidence
    ((3, 2, 4, 6), (2, 3)),  # one patch: confidence 1
])
def test_torch_and_jax_match_the_numpy_loop(shape, patch):
  logits = random_logits(shape)
  mass, confidence, evidence = reference_evidence(logits.numpy(), *patch, kappa=8.0)
  torch_mass, torch_conf = patch_attention_statistics(logits, patch_start=patch[0],
                                                      patch_end=patch[1])
  torch_evidence = mass_relative_evidence(logits, patch_start=patch[0], patch_end=patch[1])
  jax_evidence = mass_relative_evidence_jax(to_jax(logits), patch_start=patch[0],
                                            patch_end=patch[1])
  jax_mass, jax_conf = patch_attention_statistics_jax(jnp.asarray(logits.numpy()),
                                                      patch_start=patch[0], patch_end=patch[1])
  np.testing.assert_allclose(torch_mass.numpy(), mass, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(torch_conf.numpy(), confidence, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.asarray(jax_mass), mass, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.asarray(jax_conf), confidence, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(torch_evidence.numpy(), evidence, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.asarray(jax_evidence), evidence, rtol=1e-5, atol=1e-6)
  assert torch_evidence.shape == (shape[0], shape[-2]) == jax_evidence.shape


# Each example compiles the JAX path for a new shape: half the profile's examples.
@settings(max_examples=max(5, settings().max_examples // 2))
@given(views=st.integers(1, 4), batch=st.sampled_from([None, 1, 2]), heads=st.integers(1, 3),
       tokens=st.integers(1, 6), prefix=st.integers(0, 3), patches=st.integers(1, 8),
       suffix=st.integers(0, 2), kappa=st.floats(0.0, 16.0), seed=st.integers(0, 2 ** 16))
def test_torch_and_jax_agree_over_shapes(views, batch, heads, tokens, prefix, patches, suffix,
                                         kappa, seed):
  shape = (views,) + (() if batch is None else (batch,)) + (heads, tokens,
                                                            prefix + patches + suffix)
  logits = random_logits(shape, seed)
  start, end = prefix, prefix + patches
  expected = reference_evidence(logits.numpy(), start, end, kappa)[2]
  from_torch = mass_relative_evidence(logits, patch_start=start, patch_end=end, kappa=kappa)
  from_jax = mass_relative_evidence_jax(to_jax(logits), patch_start=start, patch_end=end,
                                        kappa=kappa)
  # float32 against the float64 loop: XLA's exp and log differ from torch's by a few ulp,
  # and the relative mass divides two such sums (one drawn case was 3.9e-5 off).
  np.testing.assert_allclose(from_torch.numpy(), expected, rtol=1e-4, atol=1e-6)
  np.testing.assert_allclose(np.asarray(from_jax), expected, rtol=1e-4, atol=1e-6)
  assert np.all(from_torch.numpy() >= 0)


def test_statistics_are_bounded_and_extreme_attention_is_handled():
  logits = random_logits((2, 2, 16, 20), scale=40.0)  # nearly one-hot rows
  mass, confidence = patch_attention_statistics(logits, patch_start=4, patch_end=20)
  assert torch.all((mass >= 0) & (mass <= 1 + 1e-6))
  assert torch.all((confidence >= 0) & (confidence <= 1))
  # All attention on the non-patch tokens: the mass underflows, the confidence
  # of the renormalized patch attention is still defined.
  far = torch.zeros(1, 1, 1, 6)
  far[..., :2] = 200.0
  far[..., 2] = 1.0
  mass, confidence = patch_attention_statistics(far, patch_start=2, patch_end=6)
  assert float(mass) < 1e-30 and torch.isfinite(confidence).all()


def test_uniform_patch_attention_has_zero_confidence_and_one_hot_has_one():
  uniform = torch.zeros(1, 1, 1, 8)
  _, confidence = patch_attention_statistics(uniform, patch_start=0, patch_end=8)
  assert float(confidence) == pytest.approx(0.0, abs=1e-6)
  peaked = torch.full((1, 1, 1, 8), -1e4)
  peaked[..., 3] = 0.0
  _, confidence = patch_attention_statistics(peaked, patch_start=0, patch_end=8)
  assert float(confidence) == pytest.approx(1.0, abs=1e-6)


def test_kappa_zero_gives_the_confidence_and_a_view_with_less_mass_gets_less():
  logits = random_logits((3, 2, 5, 9))
  mass, confidence = patch_attention_statistics(logits, patch_start=1, patch_end=9)
  np.testing.assert_allclose(
      evidence_from_statistics(mass, confidence, kappa=0.0).numpy(), confidence.numpy())
  same_conf = torch.ones_like(mass)
  evidence = evidence_from_statistics(mass, same_conf, kappa=8.0)
  less_mass = mass[:, None] < mass[None, :]  # [V, V, Q]: view a has less than view b
  assert torch.all(~less_mass | (evidence[:, None] <= evidence[None, :]))
  np.testing.assert_allclose(
      np.asarray(evidence_from_statistics_jax(mass.numpy(), same_conf.numpy(), kappa=8.0)),
      evidence.numpy(), rtol=1e-5)


def test_query_chunks_do_not_change_the_result():
  logits = random_logits((2, 3, 11, 7))
  whole = mass_relative_evidence(logits, patch_start=1, patch_end=7)
  chunked = mass_relative_evidence(logits, patch_start=1, patch_end=7, query_chunk=4)
  torch.testing.assert_close(whole, chunked)


def test_kappa_is_traceable_for_sweeps():
  import jax
  mass, confidence = patch_attention_statistics(random_logits((3, 2, 4, 6)), patch_start=1,
                                                patch_end=6)
  kappas = jnp.array([0.0, 1.0, 8.0])
  swept = jax.vmap(lambda k: evidence_from_statistics_jax(mass.numpy(), confidence.numpy(),
                                                          kappa=k))(kappas)
  for row, kappa in zip(swept, (0.0, 1.0, 8.0)):
    np.testing.assert_allclose(np.asarray(row), evidence_from_statistics(
        mass, confidence, kappa=kappa).numpy(), rtol=1e-6)


def test_float64_logits_stay_float64():
  logits = random_logits((2, 1, 3, 5)).double()
  assert mass_relative_evidence(logits, patch_start=1, patch_end=5).dtype == torch.float64


def test_half_precision_logits_are_reduced_in_float32():
  logits = random_logits((2, 1, 3, 5))
  half = mass_relative_evidence(logits.half(), patch_start=1, patch_end=5)
  assert half.dtype == torch.float32
  torch.testing.assert_close(half, mass_relative_evidence(logits.half().float(),
                                                          patch_start=1, patch_end=5))


@pytest.mark.parametrize("fn", [mass_relative_evidence, mass_relative_evidence_jax])
def test_invalid_arguments_are_named(fn):
  logits = random_logits((2, 1, 3, 5))
  if fn is mass_relative_evidence_jax:
    logits = jnp.asarray(logits.numpy())
  with pytest.raises(ValueError, match="patch_end"):
    fn(logits, patch_start=1, patch_end=6)
  with pytest.raises(ValueError, match="patch_start"):
    fn(logits, patch_start=3, patch_end=3)
  with pytest.raises(ValueError, match="kappa"):
    fn(logits, patch_start=1, patch_end=5, kappa=-1.0)
  with pytest.raises(ValueError, match="logits"):
    fn(logits[0], patch_start=1, patch_end=5)
  bad = logits.at[0, 0, 0, 0].set(jnp.nan) if fn is mass_relative_evidence_jax else (
      logits.clone().index_put_((torch.tensor(0),) * 4, torch.tensor(float("nan"))))
  with pytest.raises(ValueError, match="finite"):
    fn(bad, patch_start=1, patch_end=5)
