"""Stream3D's mass-relative evidence from cross-attention logits, in torch.

The computation is spelled out in :mod:`matisse_jax.attention_evidence` (the JAX twin,
which gives the same numbers): softmax per head over all condition tokens,
patch mass and entropy confidence of the renormalized patch attention, both
averaged over heads (and batch rows), then across the V views
``evidence_v = max(1 + kappa (mass_v - mean_u mass_u), 1e-6) * conf_v``.

Everything runs under ``torch.no_grad`` on the logits' device, in float32
(float64 for float64 logits). The renormalized patch attention is the
softmax of the patch logits alone, which is how it is computed (see
:func:`token_patch_statistics`). :func:`patch_attention_statistics` accepts a
``query_chunk`` so that the [..., Q, L] softmax never has to exist for all Q
tokens at once (SAM3D's block gives 16 heads x 4096 x 1374 logits per view).
"""

from __future__ import annotations

import math

import torch

from matisse_jax import checks

MIN_RELATIVE_MASS = 1e-6  # Stream3D's floor on the relative mass


def _check_patch_range(patch_start, patch_end, num_condition: int) -> tuple[int, int]:
  for name, value in (("patch_start", patch_start), ("patch_end", patch_end)):
    if isinstance(value, bool) or not isinstance(value, int):
      raise ValueError(f"{name} must be a Python int, got {type(value).__name__}")
  if not 0 <= patch_start < patch_end <= num_condition:
    raise ValueError(f"patch_start and patch_end must satisfy 0 <= patch_start < patch_end "
                     f"<= L = {num_condition}, got [{patch_start}, {patch_end})")
  return patch_start, patch_end


def _check_kappa(kappa) -> float:
  if isinstance(kappa, bool) or not isinstance(kappa, (int, float)):
    raise ValueError(f"kappa must be a Python float, got {type(kappa).__name__}")
  kappa = float(kappa)
  if not math.isfinite(kappa) or kappa < 0:
    raise ValueError(f"kappa must be finite and >= 0, got {kappa}")
  return kappa


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
  return torch.float64 if dtype == torch.float64 else torch.float32


@torch.no_grad()
def token_patch_statistics(logits: torch.Tensor, *, patch_start: int, patch_end: int
                           ) -> tuple[torch.Tensor, torch.Tensor]:
  """Patch mass and entropy confidence of every attention row (no averaging).

  The patch attention renormalized to sum 1 is the softmax of the patch
  logits alone, so it is computed that way (one fused, stable softmax), and
  its entropy with ``torch.special.entr`` (``0 log 0 = 0``).

  Args:
    logits: [..., L] float pre-softmax logits; each row is one (head, token).
    patch_start: first image-patch token.
    patch_end: end (exclusive) of the image-patch tokens.

  Returns:
    ``(mass, confidence)``: [...] each (float32, or float64 for float64);
    non-finite where a row has non-finite logits.
  """
  logits = logits.to(_compute_dtype(logits.dtype))
  mass = torch.softmax(logits, dim=-1)[..., patch_start:patch_end].sum(dim=-1)
  num_patches = patch_end - patch_start
  if num_patches == 1:
    return mass, torch.where(torch.isfinite(mass), torch.ones_like(mass), mass)
  patch = torch.softmax(logits[..., patch_start:patch_end], dim=-1)
  entropy = torch.special.entr(patch).sum(dim=-1)
  confidence = (1.0 - entropy / math.log(num_patches)).clamp(0.0, 1.0)
  return mass, confidence


@torch.no_grad()
def patch_attention_statistics(logits: torch.Tensor, *, patch_start: int, patch_end: int,
                               query_chunk: int | None = None
                               ) -> tuple[torch.Tensor, torch.Tensor]:
  """Per-view patch mass and entropy confidence, averaged over heads (and batch).

  Args:
    logits: [V, H, Q, L] or [V, B, H, Q, L] float pre-softmax cross-attention
      logits (``q k^T / sqrt(head_dim)``), finite.
    patch_start: first image-patch token (5 for DINO with 1 class and 4
      register tokens).
    patch_end: end (exclusive) of the patch tokens (1374 for 37x37 patches).
    query_chunk: optional number of query tokens processed at once (bounds
      the temporary memory); ``None`` does all Q at once.

  Returns:
    ``(mass, confidence)``: [V, Q] each, in [0, 1].
  """
  checks.check_type("logits", logits, torch.Tensor)
  if not logits.dtype.is_floating_point:
    raise ValueError(f"logits must be a floating-point tensor, got dtype {logits.dtype}")
  if logits.dim() not in (4, 5):
    raise ValueError(f"logits must have shape [V, H, Q, L] or [V, B, H, Q, L], got "
                     f"{tuple(logits.shape)}")
  patch_start, patch_end = _check_patch_range(patch_start, patch_end, logits.shape[-1])
  num_tokens = logits.shape[-2]
  if query_chunk is None:
    query_chunk = max(num_tokens, 1)
  if isinstance(query_chunk, bool) or not isinstance(query_chunk, int) or query_chunk < 1:
    raise ValueError(f"query_chunk must be a positive Python int or None, got {query_chunk!r}")
  axes = tuple(range(1, logits.dim() - 2))
  masses, confidences = [], []
  for start in range(0, num_tokens, query_chunk):
    chunk = logits[..., start:start + query_chunk, :]
    mass, confidence = token_patch_statistics(chunk, patch_start=patch_start,
                                              patch_end=patch_end)
    masses.append(mass.mean(dim=axes))
    confidences.append(confidence.mean(dim=axes))
  if not masses:  # Q = 0
    empty = logits.new_zeros(logits.shape[0], 0, dtype=_compute_dtype(logits.dtype))
    return empty, empty.clone()
  mass, confidence = torch.cat(masses, dim=-1), torch.cat(confidences, dim=-1)
  # A NaN or inf logit makes its row's statistics non-finite; checking the
  # small results is much cheaper than checking every logit.
  if not bool(torch.isfinite(mass).all() and torch.isfinite(confidence).all()):
    raise ValueError("logits must be finite (no NaN or inf)")
  return mass, confidence


@torch.no_grad()
def evidence_from_statistics(mass: torch.Tensor, confidence: torch.Tensor, *,
                             kappa: float = 8.0) -> torch.Tensor:
  """Mass-relative evidence from per-view statistics.

  The relative mass compares each view with the mean over the views of the
  same call: a generator that caches each view's statistics (the batched
  loop, docs/bridge.md) forms the evidence of the current views from them.

  Args:
    mass: [..., V, Q] float patch attention mass of each view (leading axes:
      independent batches of V views, e.g. (episode, object) pairs).
    confidence: [..., V, Q] float entropy confidence of each view.
    kappa: strength of the relative-mass term (>= 0; Stream3D uses 8).

  Returns:
    [..., V, Q] evidence ``max(1 + kappa (mass_v - mean_u mass_u), 1e-6) * conf_v``,
    >= 0.
  """
  for name, value in (("mass", mass), ("confidence", confidence)):
    if not isinstance(value, torch.Tensor) or not value.dtype.is_floating_point:
      raise ValueError(f"{name} must be a floating-point torch.Tensor")
  if mass.dim() < 2:
    raise ValueError(f"mass must have shape [..., V, Q], got {tuple(mass.shape)}")
  if confidence.shape != mass.shape:
    raise ValueError(f"confidence must have shape {tuple(mass.shape)} like mass, got "
                     f"{tuple(confidence.shape)}")
  return differentiable_evidence(mass, confidence, kappa=_check_kappa(kappa))


def differentiable_evidence(mass: torch.Tensor, confidence: torch.Tensor, *,
                            kappa: float) -> torch.Tensor:
  """:func:`evidence_from_statistics` with gradients ([..., V, Q] in, [..., V, Q] out;
  no checks)."""
  relative = 1.0 + kappa * (mass - mass.mean(dim=-2, keepdim=True))
  return relative.clamp(min=MIN_RELATIVE_MASS) * confidence


def mass_relative_evidence(attention_logits: torch.Tensor, *, patch_start: int,
                           patch_end: int, kappa: float = 8.0,
                           query_chunk: int | None = None) -> torch.Tensor:
  """Stream3D's mass-relative evidence of V views from cross-attention logits.

  Args:
    attention_logits: [V, H, Q, L] or [V, B, H, Q, L] float pre-softmax
      logits from the Q query tokens to the L condition tokens of each view.
    patch_start: first image-patch token.
    patch_end: end (exclusive) of the image-patch tokens.
    kappa: strength of the relative-mass term (>= 0; Stream3D uses 8).
    query_chunk: optional query tokens per chunk (memory bound only).

  Returns:
    [V, Q] evidence M_v[q] >= 0 on the logits' device (float32, or float64
    for float64 logits).
  """
  mass, confidence = patch_attention_statistics(
      attention_logits, patch_start=patch_start, patch_end=patch_end, query_chunk=query_chunk)
  return evidence_from_statistics(mass, confidence, kappa=kappa)
