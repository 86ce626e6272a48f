"""Stream3D's mass-relative evidence from cross-attention logits, in pure JAX.

The same computation as :func:`bridges.mass_relative_evidence` (the torch
version, ``bridges/evidence.py``), for logits that are already JAX arrays
(for example moved over with :func:`bridges.to_jax`). Part of the core: this
module imports JAX, NumPy and ``matisse_jax._checks`` only, so it works
without torch (``bridges`` re-exports its functions).

Per view ``v``, head ``h`` (and batch row ``b``) and query token ``q``:

1. ``p = softmax(logits[v, (b,) h, q, :])`` over all ``L`` condition tokens;
2. ``mass = sum(p[patch_start:patch_end])``, the attention on the image
   patches;
3. ``conf = clip(1 - H(p_patch / mass) / log(P), 0, 1)`` with ``P =
   patch_end - patch_start`` and ``H`` the entropy (``0 log 0 = 0``); with
   ``P = 1`` the confidence is 1;
4. ``mass`` and ``conf`` are averaged over heads (and batch rows);
5. across views, ``evidence_v = max(1 + kappa (mass_v - mean_u mass_u),
   1e-6) * conf_v``.

The renormalized patch attention is the softmax of the patch logits alone,
so the entropy is computed from those logits directly (stable, no ``0 log
0`` guard), and the mass in the log domain.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from matisse_jax import _checks

MIN_RELATIVE_MASS = 1e-6  # Stream3D's floor on the relative mass


def _check_patch_range(patch_start, patch_end, num_condition: int) -> tuple[int, int]:
  patch_start = _checks.check_static_int("patch_start", patch_start, minimum=0)
  patch_end = _checks.check_static_int("patch_end", patch_end, minimum=1)
  if not patch_start < patch_end <= num_condition:
    raise ValueError(f"patch_start and patch_end must satisfy 0 <= patch_start < patch_end "
                     f"<= L = {num_condition}, got [{patch_start}, {patch_end})")
  return patch_start, patch_end


def _check_kappa(kappa) -> jax.Array:
  kappa = jnp.asarray(kappa)
  if kappa.ndim != 0 or kappa.dtype == jnp.bool_ or not (
      jnp.issubdtype(kappa.dtype, jnp.floating) or jnp.issubdtype(kappa.dtype, jnp.integer)):
    raise ValueError(f"kappa must be a real scalar, got shape {kappa.shape} dtype {kappa.dtype}")
  if _checks.is_concrete(kappa):
    value = float(kappa)
    if not np.isfinite(value) or value < 0:
      raise ValueError(f"kappa must be finite and >= 0, got {value}")
  return kappa


@functools.partial(jax.jit, static_argnames=("patch_start", "patch_end"))
def _statistics(logits, *, patch_start: int, patch_end: int):
  dtype = jnp.promote_types(logits.dtype, jnp.float32)
  logits = logits.astype(dtype)
  log_total = jax.scipy.special.logsumexp(logits, axis=-1)  # [..., Q]
  patch = logits[..., patch_start:patch_end]  # [..., Q, P]
  # The renormalized patch attention is the softmax of the patch logits
  # alone: with e = exp(l_p - max l_p), H = log sum e - sum e (l_p - max) / sum e.
  patch_max = jnp.max(patch, axis=-1, keepdims=True)
  shifted = patch - patch_max
  weights = jnp.exp(shifted)
  norm = jnp.sum(weights, axis=-1)
  log_norm = jnp.log(norm)
  mass = jnp.exp(patch_max[..., 0] + log_norm - log_total)
  num_patches = patch_end - patch_start
  if num_patches == 1:
    confidence = jnp.ones_like(mass)
  else:
    entropy = log_norm - jnp.sum(weights * shifted, axis=-1) / norm
    confidence = jnp.clip(1.0 - entropy / np.log(num_patches), 0.0, 1.0)
  # Average over heads (and batch rows): every axis between views and tokens.
  axes = tuple(range(1, logits.ndim - 2))
  return jnp.mean(mass, axis=axes), jnp.mean(confidence, axis=axes)


def patch_attention_statistics_jax(logits, *, patch_start: int, patch_end: int
                                   ) -> tuple[jax.Array, jax.Array]:
  """Per-view patch mass and entropy confidence of cross-attention logits.

  Args:
    logits: [V, H, Q, L] or [V, B, H, Q, L] float pre-softmax attention
      logits (``q k^T / sqrt(head_dim)``), finite.
    patch_start: static first image-patch token (5 for DINO with 1 class and
      4 register tokens).
    patch_end: static end (exclusive) of the patch tokens (1374 for 37x37
      DINO patches).

  Returns:
    ``(mass, confidence)``: [V, Q] each, float32 (float64 for float64
    logits), averaged over heads and batch rows; mass in [0, 1] and
    confidence in [0, 1].
  """
  logits = jnp.asarray(logits)
  _checks.check_floating("logits", logits)
  if logits.ndim not in (4, 5):
    raise ValueError(f"logits must have shape [V, H, Q, L] or [V, B, H, Q, L], got "
                     f"{logits.shape}")
  patch_start, patch_end = _check_patch_range(patch_start, patch_end, logits.shape[-1])
  _checks.check_finite("logits", logits)
  return _statistics(logits, patch_start=patch_start, patch_end=patch_end)


@jax.jit
def _relative(mass, confidence, kappa):
  kappa = kappa.astype(mass.dtype)
  relative = 1.0 + kappa * (mass - jnp.mean(mass, axis=0, keepdims=True))
  return jnp.maximum(relative, MIN_RELATIVE_MASS) * confidence


def evidence_from_statistics_jax(mass, confidence, *, kappa: float = 8.0) -> jax.Array:
  """Mass-relative evidence from per-view statistics (step 5 of the module docstring).

  Args:
    mass: [V, Q] float patch attention mass of each view.
    confidence: [V, Q] float entropy confidence of each view.
    kappa: scalar strength of the relative-mass term (>= 0; Stream3D uses 8),
      an array leaf (it may be traced, e.g. vmapped over a sweep).

  Returns:
    [V, Q] evidence ``max(1 + kappa (mass_v - mean_u mass_u), 1e-6) * conf_v``,
    >= 0.
  """
  mass, confidence = jnp.asarray(mass), jnp.asarray(confidence)
  _checks.check_floating("mass", mass)
  _checks.check_floating("confidence", confidence)
  _checks.check_rank("mass", mass, 2)
  _checks.check_shape("confidence", confidence, mass.shape)
  kappa = _check_kappa(kappa)
  return _relative(mass, confidence, kappa)


def mass_relative_evidence_jax(logits, *, patch_start: int, patch_end: int,
                               kappa: float = 8.0) -> jax.Array:
  """Stream3D's mass-relative evidence of V views, in JAX (see the module docstring).

  Args:
    logits: [V, H, Q, L] or [V, B, H, Q, L] float pre-softmax cross-attention
      logits from the Q query tokens to the L condition tokens of each view.
    patch_start: static first image-patch token.
    patch_end: static end (exclusive) of the image-patch tokens.
    kappa: scalar strength of the relative-mass term (>= 0); may be traced.

  Returns:
    [V, Q] evidence M_v[q] >= 0 (float32, or float64 for float64 logits).
  """
  mass, confidence = patch_attention_statistics_jax(
      logits, patch_start=patch_start, patch_end=patch_end)
  return evidence_from_statistics_jax(mass, confidence, kappa=kappa)
