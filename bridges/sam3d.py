"""Evidence from SAM 3D Objects' sparse-structure flow model, by a forward hook.

Stream3D reads the cross-attention of one block of the sparse-structure (SS)
flow backbone at one warm-up denoising step with fixed noise, and turns the
attention logits of the conditional pass into per-view evidence. This module
does the same against SAM3D's module layout:

* the backbone is reached as ``<root>...backbone.blocks[i]`` (an
  ``nn.ModuleList`` of blocks), and each block has ``cross_attn``, an
  ``nn.ModuleDict`` keyed by latent name; ``cross_attn["shape"]`` attends
  from the shape tokens to the image condition tokens;
* that module is a multi-head cross-attention with ``to_q`` (a Linear
  ``C -> C``), ``to_kv`` (a Linear ``C_ctx -> 2 C`` whose output reshapes to
  ``[..., 2, heads, head_dim]``, keys first), ``num_heads``, and, when
  ``qk_rms_norm`` is set, ``q_rms_norm`` / ``k_rms_norm`` applied per head
  on ``[B, L, heads, head_dim]``; it is called as ``module(x, context)``
  with ``x`` [B, Q, C] and ``context`` [B, L, C_ctx].

The hook recomputes ``q k^T / sqrt(head_dim)`` from the module's inputs (the
module's own forward uses a fused attention kernel that never materializes
the logits), reduces them to per-view patch statistics chunk by chunk, and
leaves the module's output untouched.

The real package and its weights were not available here; this code path
was tested on miniature torch networks with the same attribute layout (see
``bridges/README.md``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

from bridges.evidence import evidence_from_statistics, token_patch_statistics
from matisse_jax import checks

# Stream3D's settings for SAM3D's SS stage.
DEFAULT_BLOCK = 9
DEFAULT_LATENT = "shape"
# DINO condition tokens: 1 class token, 4 register tokens, 37 x 37 patches.
DINO_PATCH_START = 5
DINO_PATCH_END = 5 + 37 * 37  # 1374


def find_cross_attention(model: torch.nn.Module, *, block: int = DEFAULT_BLOCK,
                         latent: str = DEFAULT_LATENT) -> torch.nn.Module:
  """The cross-attention module ``...backbone.blocks[block].cross_attn[latent]``.

  ``model`` may be the backbone itself (it has ``blocks``) or any module that
  contains it; the first submodule (in ``named_modules`` order) whose name is
  ``backbone`` or ends in ``.backbone`` and that has ``blocks`` is used.

  Args:
    model: a torch module containing SAM3D's SS flow backbone.
    block: index of the block (Stream3D uses 9).
    latent: key of the per-latent cross-attention dict (``"shape"``).

  Returns:
    The multi-head cross-attention module.

  Raises:
    ValueError: when no such module exists, naming what is missing.
  """
  checks.check_type("model", model, torch.nn.Module)
  if isinstance(block, bool) or not isinstance(block, int):
    raise ValueError(f"block must be a Python int, got {type(block).__name__}")
  backbone = None
  if isinstance(getattr(model, "blocks", None), torch.nn.ModuleList):
    backbone = model
  else:
    for name, module in model.named_modules():
      if (name == "backbone" or name.endswith(".backbone")) and isinstance(
          getattr(module, "blocks", None), torch.nn.ModuleList):
        backbone = module
        break
  if backbone is None:
    raise ValueError("model has no backbone with a `blocks` ModuleList")
  blocks = backbone.blocks
  if not -len(blocks) <= block < len(blocks):
    raise ValueError(f"block must index the {len(blocks)} backbone blocks, got {block}")
  cross = getattr(blocks[block], "cross_attn", None)
  if not isinstance(cross, torch.nn.ModuleDict):
    raise ValueError(f"backbone.blocks[{block}] has no `cross_attn` ModuleDict")
  if latent not in cross or cross[latent] is None:
    raise ValueError(f"latent must be one of {list(cross.keys())} in "
                     f"backbone.blocks[{block}].cross_attn, got {latent!r}")
  module = cross[latent]
  for attribute in ("to_q", "to_kv", "num_heads"):
    if not hasattr(module, attribute):
      raise ValueError(f"backbone.blocks[{block}].cross_attn[{latent!r}] has no "
                       f"`{attribute}`; it is not a multi-head cross-attention module")
  return module


@torch.no_grad()
def cross_attention_logits(module: torch.nn.Module, x: torch.Tensor, context: torch.Tensor,
                           *, query_slice: slice | None = None) -> torch.Tensor:
  """Recomputes the pre-softmax logits ``q k^T / sqrt(head_dim)`` of a call.

  Args:
    module: a SAM3D-layout cross-attention module (see the module docstring).
    x: [B, Q, C] or [Q, C] query-token input of the call.
    context: [B, L, C_ctx] or [L, C_ctx] condition-token input.
    query_slice: optional slice of the query tokens to compute (chunking).

  Returns:
    [B, heads, Q', L] float32 logits (Q' tokens in ``query_slice``).
  """
  if x.dim() == 2:
    x = x.unsqueeze(0)
  if context.dim() == 2:
    context = context.unsqueeze(0)
  if x.dim() != 3 or context.dim() != 3:
    raise ValueError(f"x and context must have shapes [B, Q, C] and [B, L, C_ctx], got "
                     f"{tuple(x.shape)} and {tuple(context.shape)}")
  if context.shape[0] != x.shape[0]:
    if context.shape[0] != 1:
      raise ValueError(f"context batch {context.shape[0]} does not match x batch {x.shape[0]}")
    context = context.expand(x.shape[0], -1, -1)
  if query_slice is not None:
    x = x[:, query_slice]
  heads = int(module.num_heads)
  batch, num_queries, _ = x.shape
  num_condition = context.shape[1]
  q = module.to_q(x)
  head_dim = q.shape[-1] // heads
  q = q.reshape(batch, num_queries, heads, head_dim)
  kv = module.to_kv(context).reshape(batch, num_condition, 2, heads, head_dim)
  k = kv[:, :, 0]
  if getattr(module, "qk_rms_norm", False):
    # SAM3D normalizes per head on [B, L, heads, head_dim], before attention.
    q = module.q_rms_norm(q)
    k = module.k_rms_norm(k)
  # In float32 even when the model runs in half precision (or under autocast).
  with torch.autocast(device_type=q.device.type, enabled=False):
    return torch.einsum("bqhd,blhd->bhql", q.float(), k.float()) * head_dim ** -0.5


@dataclasses.dataclass(frozen=True)
class AttentionEvidence:
  """Per-view evidence read from a cross-attention block.

  Attributes:
    evidence: [V, Q] float32 mass-relative evidence M_v[q].
    mass: [V, Q] float32 patch attention mass (mean over heads and batch).
    confidence: [V, Q] float32 entropy confidence.
    logits: with ``keep_logits``, a tuple of V tensors [B, heads, Q, L] (the
      recomputed logits of each view's captured call); otherwise None.
  """

  evidence: torch.Tensor  # [V, Q]
  mass: torch.Tensor  # [V, Q]
  confidence: torch.Tensor  # [V, Q]
  logits: tuple[torch.Tensor, ...] | None = None


class CrossAttentionRecorder:
  """A context manager that hooks one cross-attention module and records views.

  Inside the ``with`` block, call :meth:`start_view` before each view's
  warm-up step; the hook captures the ``call_index``-th call of the module
  after it (0: the first, which is the conditional pass when classifier-free
  guidance runs the conditional branch first, as SAM3D does) and reduces its
  logits to patch statistics. The hook is removed on exit, also when the
  block raises.

  Args:
    module: the cross-attention module (see :func:`find_cross_attention`).
    patch_start: first image-patch condition token (5 for DINO).
    patch_end: end (exclusive) of the patch tokens (1374 for DINO).
    call_index: which call after :meth:`start_view` to capture.
    batch_rows: optional slice or list of batch rows to keep (e.g. the
      conditional half when both branches share one batched call); ``None``
      averages over all rows.
    num_query_tokens: optional number of query tokens to keep, from
      ``query_offset`` on (when the stream concatenates more tokens than the
      4096 shape tokens).
    query_offset: first query token kept (the shape tokens' offset when the
      flow model merges several latents into one stream).
    query_chunk: query tokens per chunk of the recomputation (memory bound).
    keep_logits: also keep each view's full logits (for tests and small
      models; SAM3D's are about 360 MB per view in float32).
  """

  def __init__(self, module: torch.nn.Module, *, patch_start: int = DINO_PATCH_START,
               patch_end: int = DINO_PATCH_END, call_index: int = 0, batch_rows=None,
               num_query_tokens: int | None = None, query_offset: int = 0,
               query_chunk: int = 1024, keep_logits: bool = False):
    for name, value, minimum in (("call_index", call_index, 0), ("query_chunk", query_chunk, 1),
                                 ("query_offset", query_offset, 0),
                                 ("patch_start", patch_start, 0), ("patch_end", patch_end, 1)):
      if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be a Python int >= {minimum}, got {value!r}")
    if patch_end <= patch_start:
      raise ValueError(f"patch_end ({patch_end}) must exceed patch_start ({patch_start})")
    if num_query_tokens is not None and (isinstance(num_query_tokens, bool) or not isinstance(
        num_query_tokens, int) or num_query_tokens < 1):
      raise ValueError(f"num_query_tokens must be a positive int or None, got "
                       f"{num_query_tokens!r}")
    self.module = module
    self.patch_start, self.patch_end = patch_start, patch_end
    self.call_index = call_index
    self.batch_rows = batch_rows
    self.num_query_tokens = num_query_tokens
    self.query_offset = query_offset
    self.query_chunk = query_chunk
    self.keep_logits = keep_logits
    self._handle = None
    self._view = None
    self._calls = 0
    self._mass: dict[int, torch.Tensor] = {}
    self._confidence: dict[int, torch.Tensor] = {}
    self._logits: dict[int, torch.Tensor] = {}

  def __enter__(self) -> "CrossAttentionRecorder":
    if self._handle is not None:
      raise RuntimeError("the recorder is already attached")
    self._handle = self.module.register_forward_hook(self._hook, with_kwargs=True)
    return self

  def __exit__(self, *exc_info) -> None:
    self.remove()

  def remove(self) -> None:
    """Removes the hook (idempotent)."""
    if self._handle is not None:
      self._handle.remove()
      self._handle = None

  @property
  def attached(self) -> bool:
    return self._handle is not None

  def start_view(self, view: int) -> None:
    """Starts recording view ``view`` (its next ``call_index``-th call is captured)."""
    self._view = int(view)
    self._calls = 0

  def captured(self, view: int) -> bool:
    return int(view) in self._mass

  def reset(self) -> None:
    """Forgets every recorded view (the hook stays as it is)."""
    self._view, self._calls = None, 0
    self._mass, self._confidence, self._logits = {}, {}, {}

  def recorded_mass(self, view: int) -> torch.Tensor:
    """[Q] patch mass of a recorded view (mean over heads and batch rows)."""
    return self._mass[int(view)]

  def recorded_confidence(self, view: int) -> torch.Tensor:
    """[Q] entropy confidence of a recorded view."""
    return self._confidence[int(view)]

  @property
  def views(self) -> list[int]:
    return sorted(self._mass)

  def _inputs(self, args, kwargs):
    x = args[0] if len(args) > 0 else kwargs.get("x")
    context = args[1] if len(args) > 1 else kwargs.get("context")
    if not isinstance(x, torch.Tensor) or not isinstance(context, torch.Tensor):
      raise ValueError("the hooked module must be called as module(x, context) with dense "
                       "tensors")
    return x, context

  def _hook(self, module, args, kwargs, output):
    if self._view is None:
      return None
    call = self._calls
    self._calls += 1
    if call != self.call_index or self._view in self._mass:
      return None
    x, context = self._inputs(args, kwargs)
    if x.dim() == 2:
      x = x.unsqueeze(0)
    if self.batch_rows is not None:
      x = x[self.batch_rows]
      context = context[self.batch_rows] if context.dim() == 3 and context.shape[0] > 1 else context
    first = self.query_offset
    num_tokens = x.shape[1] - first if self.num_query_tokens is None else self.num_query_tokens
    if first + num_tokens > x.shape[1]:
      raise ValueError(f"query tokens [{first}, {first + num_tokens}) exceed the {x.shape[1]} "
                       "query tokens of the call")
    masses, confidences, logits = [], [], []
    for start in range(first, first + num_tokens, self.query_chunk):
      chunk = slice(start, min(start + self.query_chunk, first + num_tokens))
      chunk_logits = cross_attention_logits(module, x, context, query_slice=chunk)
      if not self.patch_end <= chunk_logits.shape[-1]:
        raise ValueError(f"patch_end ({self.patch_end}) exceeds the {chunk_logits.shape[-1]} "
                         "condition tokens")
      mass, confidence = token_patch_statistics(
          chunk_logits, patch_start=self.patch_start, patch_end=self.patch_end)
      masses.append(mass.mean(dim=(0, 1)))
      confidences.append(confidence.mean(dim=(0, 1)))
      if self.keep_logits:
        logits.append(chunk_logits)
    self._mass[self._view] = torch.cat(masses).float()
    self._confidence[self._view] = torch.cat(confidences).float()
    if self.keep_logits:
      self._logits[self._view] = torch.cat(logits, dim=2)
    return None

  def result(self, *, kappa: float = 8.0) -> AttentionEvidence:
    """Evidence of the recorded views, in increasing view order.

    Args:
      kappa: strength of the relative-mass term (>= 0).

    Returns:
      An :class:`AttentionEvidence` with [V, Q] fields.
    """
    views = self.views
    if not views:
      raise ValueError("no view was captured: did the hooked block run after start_view()?")
    mass = torch.stack([self._mass[v] for v in views])
    confidence = torch.stack([self._confidence[v] for v in views])
    logits = tuple(self._logits[v] for v in views) if self.keep_logits else None
    return AttentionEvidence(evidence=evidence_from_statistics(mass, confidence, kappa=kappa),
                             mass=mass, confidence=confidence, logits=logits)


def fixed_noise(shape: tuple[int, ...], *, seed: int = 0, device=None,
                dtype: torch.dtype = torch.float32) -> torch.Tensor:
  """Standard normal noise from a private seeded generator (global RNG untouched).

  Stream3D warms up every view from the same noise, so that the attention
  differs between views only through their conditions.

  Args:
    shape: the noise shape, e.g. ``(1, 4096, 8)`` for SAM3D's shape latent.
    seed: the seed.
    device: torch device of the result.
    dtype: dtype of the result.

  Returns:
    [*shape] noise, identical for identical arguments.
  """
  generator = torch.Generator(device="cpu").manual_seed(int(seed))
  return torch.randn(shape, generator=generator, dtype=torch.float32).to(device=device,
                                                                         dtype=dtype)


def attention_evidence(model: torch.nn.Module, warmup_step: Callable[[int], object],
                       num_views: int, *, block: int = DEFAULT_BLOCK,
                       latent: str = DEFAULT_LATENT, patch_start: int = DINO_PATCH_START,
                       patch_end: int = DINO_PATCH_END, kappa: float = 8.0,
                       call_index: int = 0, batch_rows=None,
                       num_query_tokens: int | None = None, query_offset: int = 0,
                       query_chunk: int = 1024, keep_logits: bool = False) -> AttentionEvidence:
  """Per-view evidence from ``...backbone.blocks[block].cross_attn[latent]``.

  Hooks the module, runs ``warmup_step(v)`` for each view ``v`` in
  ``range(num_views)`` under ``torch.no_grad`` and captures the conditional
  call of each; the hook is removed afterwards, also on exceptions. For
  SAM3D, ``warmup_step(v)`` runs the SS flow model once at the warm-up
  timestep on fixed noise (:func:`fixed_noise`) with view ``v``'s condition
  (see ``bridges/README.md`` for the intended call; it was not run here).

  Args:
    model: a module containing the SS flow backbone.
    warmup_step: runs one view's warm-up step; its return value is ignored.
    num_views: V (>= 1).
    block: the block index (9).
    latent: the cross-attention key (``"shape"``).
    patch_start: first image-patch condition token.
    patch_end: end (exclusive) of the image-patch tokens.
    kappa: strength of the relative-mass term.
    call_index: which call of the module per view is the conditional one.
    batch_rows: optional batch rows of that call to keep.
    num_query_tokens: optional number of query tokens to keep.
    query_offset: first query token kept.
    query_chunk: query tokens per recomputation chunk.
    keep_logits: also return the recomputed logits.

  Returns:
    An :class:`AttentionEvidence` with [V, Q] evidence.

  Raises:
    ValueError: when the module is not found or a view's step never called it.
  """
  if isinstance(num_views, bool) or not isinstance(num_views, int) or num_views < 1:
    raise ValueError(f"num_views must be a positive Python int, got {num_views!r}")
  if not callable(warmup_step):
    raise ValueError("warmup_step must be callable")
  module = find_cross_attention(model, block=block, latent=latent)
  with CrossAttentionRecorder(module, patch_start=patch_start, patch_end=patch_end,
                              call_index=call_index, batch_rows=batch_rows,
                              num_query_tokens=num_query_tokens, query_offset=query_offset,
                              query_chunk=query_chunk, keep_logits=keep_logits) as recorder:
    for view in range(num_views):
      recorder.start_view(view)
      with torch.no_grad():
        warmup_step(view)
      if not recorder.captured(view):
        raise ValueError(f"warmup_step({view}) did not call backbone.blocks[{block}]."
                         f"cross_attn[{latent!r}] {call_index + 1} time(s)")
  return recorder.result(kappa=kappa)
