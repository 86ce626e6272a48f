"""A trained generator whose cross-attention grounds shape tokens in the patches that see them.

:class:`GroundedGenerator` (shipped weights ``learned-grounded``) reads the same
depth crops as :class:`bridges.LearnedGenerator` and keeps SAM 3D's module
layout (``backbone.blocks[0].cross_attn["shape"]`` with ``to_q``/``to_kv``
and, since it normalizes them, ``q_rms_norm``/``k_rms_norm``), so the SAM 3D
hook (:mod:`bridges.sam3d`) reads its logits and Stream3D's formula turns
them into its evidence, as for every other generator. What differs, and why
(issue 26: the evidence of ``learned-small`` does not track what a view
showed):

* **keys say where each patch's surface is**: per 8 x 8 patch, the Fourier
  features of the canonical pointmap averaged over the patch's object pixels
  (the surface points the patch saw), the share of object pixels, and a
  learned "no surface" key weighted by the share of pixels without object;
  besides the patch convolution of the 8 pixel channels;
* **queries carry the token's 3D position only** (the same Fourier features
  of its centre, the same for every view), so a query-key score can peak
  only where a token lies near a patch's observed surface; the view-dependent
  terms (the positional term at the token's projection, its depth relative to
  the cube centre's) are added to the token state *after* the attention;
* **bounded logits**: q/k RMS norm per head with a learned gain inside the
  hooked module (:class:`HeadRMSNorm` as ``q_rms_norm``/``k_rms_norm``), so the
  hook's recomputed ``q k^T / sqrt(d)`` is the forward's;
* **views fused by their evidence** (Stream3D's Eq. 1): the fused token state
  is the evidence-weighted mean of the per-view states, so the occupancy loss
  rewards evidence on the views that inform a token;
* **the attention is the image's main path to the occupancy**: the 64^3
  refinement keeps only the visual-hull part of the ray features (carved by
  some view, share of views that do not know the cell); where the surface is
  and what lies behind it must come through the attention;
* **the whole view after the attention**: the mean of each view's patch tokens
  is added to every token's state after the attention, so that the attention
  is not needed as a global pooling of the view;
* **a self-supervised auxiliary head** (training only, from the input views
  alone): from each view's token state right after the attention (position
  and what it attended, nothing else), predict which of the token's 4^3
  sub-cells that view's depth observed (:data:`bridges.learned.RAY_SURFACE`);
* **a self-supervised grounding loss on the attention** (training only,
  ``--grounding-weight``; :func:`grounding_loss`): a token whose cube holds
  surface points that a view's depth put there attends to the patches that
  saw them, any other token to the class and register tokens with a flat
  share over the patches (:func:`token_patch_counts`, from the input views
  alone). Training without it left the attention a uniform pooling of the
  view (docs/generator.md). At inference nothing of it remains: the evidence
  is read from the attention by the SAM 3D hook and Stream3D's formula, no
  visibility enters it, and no geometric bias enters the logits.

Per-view work (:meth:`GroundedGenerator.encode_views`) and cross-view fusion
(:meth:`GroundedGenerator.decode_views`) are separate, so the batched loop
encodes each view once.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from bridges.evidence import (differentiable_evidence, evidence_from_statistics,
                              mass_relative_evidence, patch_attention_statistics)
from bridges.learned import (INPUT_CHANNELS, RAY_FREE, RAY_SURFACE, RAY_UNKNOWN, Decoder,
                             cell_ray_states, load_generator, pixel_channels)
from bridges.protocol import BatchOutput, GeneratorOutput, ViewBatch
from bridges.reference import CrossAttention, patch_grid_features, token_centers

ARCHITECTURE = "learned-grounded"
DEFAULT_WEIGHTS = "learned-grounded"
_DEPTH_FREQUENCIES = 4
_HULL_CHANNELS = 2  # per cell: carved by some view, share of views that do not know it
FUSIONS = ("evidence", "mean-max")


def fourier_features(values: torch.Tensor, frequencies: int) -> torch.Tensor:
  """[..., D * 2F] sines and cosines of ``pi 2^f values`` for values [..., D]."""
  scales = math.pi * 2.0 ** torch.arange(frequencies, dtype=values.dtype, device=values.device)
  angles = values[..., :, None] * scales
  return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)


class HeadRMSNorm(nn.Module):
  """RMS norm of per-head vectors [..., heads, head_dim] with a learned gain [heads, head_dim].

  With both q and k normalized, ``|q . k| / sqrt(d) <= sqrt(d) * gain^2``: the
  logits are bounded, and the gain (inside the hooked module) sets how sharp
  the attention may become.
  """

  def __init__(self, num_heads: int, head_dim: int, gain: float):
    super().__init__()
    self.gain = nn.Parameter(torch.full((num_heads, head_dim), float(gain)))

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return x * torch.rsqrt(x.pow(2).mean(dim=-1, keepdim=True) + 1e-6) * self.gain


class NormalizedCrossAttention(CrossAttention):
  """:class:`bridges.reference.CrossAttention` with SAM 3D's ``qk_rms_norm`` option on."""

  def __init__(self, channels: int, num_heads: int, gain: float):
    super().__init__(channels, num_heads)
    self.qk_rms_norm = True
    self.q_rms_norm = HeadRMSNorm(num_heads, self.head_dim, gain)
    self.k_rms_norm = HeadRMSNorm(num_heads, self.head_dim, gain)

  def _heads(self, x, context):
    q, k, v = super()._heads(x, context)
    return self.q_rms_norm(q), self.k_rms_norm(k), v


class _Block(nn.Module):
  def __init__(self, channels: int, num_heads: int, qk_norm: bool, gain: float):
    super().__init__()
    attention = (NormalizedCrossAttention(channels, num_heads, gain) if qk_norm
                 else CrossAttention(channels, num_heads))
    self.cross_attn = nn.ModuleDict({"shape": attention})
    self.norm_q = nn.LayerNorm(channels)
    self.norm_mlp = nn.LayerNorm(channels)
    self.mlp = nn.Sequential(nn.Linear(channels, 2 * channels), nn.GELU(),
                             nn.Linear(2 * channels, channels))


class _Backbone(nn.Module):
  def __init__(self, channels: int, num_heads: int, qk_norm: bool, gain: float):
    super().__init__()
    self.blocks = nn.ModuleList([_Block(channels, num_heads, qk_norm, gain)])


def _convolve(module: nn.Module, inputs: torch.Tensor, one_at_a_time: bool) -> torch.Tensor:
  """``module`` on [P, ...] inputs; one view set at a time when asked, because CPU
  convolutions pick their algorithm by batch size (see ``LearnedGenerator``)."""
  if not one_at_a_time or inputs.shape[0] == 1:
    return module(inputs)
  return torch.cat([module(item[None]) for item in inputs])


def token_subcell_targets(states: torch.Tensor, token_grid: int) -> torch.Tensor:
  """[V, Q, s^3] float: which sub-cells of each token each view's depth observed.

  ``states`` [V, G^3] uint8 ray states in C order of the G^3 grid; sub-cell
  ``(a, b, c)`` of token ``(i, j, k)`` is cell ``(s i + a, s j + b, s k + c)``.
  """
  views, cells = states.shape
  grid = round(cells ** (1 / 3))
  s, t = grid // token_grid, token_grid
  surface = (states == RAY_SURFACE).reshape(views, t, s, t, s, t, s)
  return surface.permute(0, 1, 3, 5, 2, 4, 6).reshape(views, t ** 3, s ** 3).float()


def token_patch_counts(pixels: torch.Tensor, token_grid: int, patch_size: int) -> torch.Tensor:
  """[V, Q, A] float: per view, how many of each patch's object pixels have their surface
  point (the canonical pointmap) inside each token's cube.

  ``pixels`` [V, 8, S, S] pixel channels (:func:`bridges.learned.pixel_channels`); tokens
  in C order of the T^3 grid over the canonical cube [-1/2, 1/2]^3, patches in row-major
  order of the (S / p)^2 patch grid. Surface points outside the cube count nowhere.
  """
  views, _, size, _ = pixels.shape
  side = size // patch_size
  points = pixels[:, :3].permute(0, 2, 3, 1).reshape(views, -1, 3)  # [V, S^2, 3]
  on_object = pixels[:, 6].reshape(views, -1) > 0.5
  cell = torch.floor((points + 0.5) * token_grid).long()
  inside = on_object & ((cell >= 0) & (cell < token_grid)).all(dim=-1)
  token = (cell[..., 0] * token_grid + cell[..., 1]) * token_grid + cell[..., 2]
  rows = torch.arange(size, device=pixels.device) // patch_size
  patch = (rows[:, None] * side + rows[None, :]).reshape(-1)  # [S^2]
  num_tokens, num_patches = token_grid ** 3, side * side
  flat = (torch.arange(views, device=pixels.device)[:, None] * num_tokens
          + token.clamp(0, num_tokens - 1)) * num_patches + patch[None]
  counts = torch.zeros(views * num_tokens * num_patches, dtype=torch.float32,
                       device=pixels.device)
  counts.index_add_(0, flat[inside], torch.ones_like(flat[inside], dtype=torch.float32))
  return counts.reshape(views, num_tokens, num_patches)


def grounding_loss(logits: torch.Tensor, counts: torch.Tensor, patch_start: int, *,
                   flat_share: float = 0.2) -> torch.Tensor:
  """Cross-entropy of the attention against self-supervised grounding targets (a scalar).

  A token whose cube holds surface points a view saw should attend to the patches that
  saw them (target: their pixel counts, normalized); any other token to the class and
  register tokens, with ``flat_share`` of its mass spread evenly over the patches, so that
  its renormalized patch attention is flat (entropy confidence 0). The two groups are
  averaged apart (seen tokens are few), then over views and heads.

  Args:
    logits: [V, H, Q, L] attention logits.
    counts: [V, Q, A] :func:`token_patch_counts`, A = L - ``patch_start``.
    patch_start: the number of prefix (class and register) tokens.
  """
  log_p = torch.log_softmax(logits, dim=-1).mean(dim=1)  # [V, Q, L], head-averaged log p
  total = counts.sum(dim=-1)
  seen = total > 0
  patch_target = counts / total.clamp_min(1.0)[..., None]
  seen_ce = -(patch_target * log_p[..., patch_start:]).sum(dim=-1)
  unseen_ce = -((1.0 - flat_share) * log_p[..., :patch_start].mean(dim=-1)
                + flat_share * log_p[..., patch_start:].mean(dim=-1))
  seen_f = seen.float()
  per_view = ((seen_ce * seen_f).sum(dim=-1) / seen_f.sum(dim=-1).clamp_min(1.0)
              + (unseen_ce * (1 - seen_f)).sum(dim=-1) / (1 - seen_f).sum(dim=-1).clamp_min(1.0))
  return per_view.mean()


class GroundedGenerator(nn.Module):
  """The grounded sparse-structure generator (see the module docstring).

  Satisfies :class:`bridges.SparseStructureGenerator` and
  :class:`bridges.CachingGenerator`. Load the shipped weights with
  ``bridges.load_generator("learned-grounded")``.

  Args:
    token_grid: T (16; Q = T^3).
    grid_size: G (64), a multiple of T.
    channels: attention width (48).
    num_heads: attention heads (4).
    top_channels: width of the decoder's 16^3 level (32).
    decoder_channels: width of the decoder's coarser levels (48).
    latent_channels: C of the per-view token features returned (8).
    patch_size: pixels per patch side (8).
    crop_size: S, the views' crop size (64), a multiple of ``patch_size``.
    num_registers: register tokens after the class token (4).
    kappa: strength of the relative-mass term of the evidence (8).
    position_frequencies: Fourier octaves of token centres and surface
      points (5: the finest period is one token).
    surface_keys: give the keys the pooled pointmap features and the
      "no surface" key (True; False: the patch convolution only).
    qk_norm: q/k RMS norm (True).
    qk_gain: initial gain of the RMS norms (1.5).
    fusion: ``"evidence"`` (Stream3D's Eq. 1 weights) or ``"mean-max"``.
    aligned_init: start the query and key projections of positions from the
      same weights (True; see :meth:`align_position_paths`); False: torch's
      default initialization throughout.
    return_logits: return the attention logits instead of the evidence.
  """

  architecture = ARCHITECTURE

  def __init__(self, *, token_grid: int = 16, grid_size: int = 64, channels: int = 48,
               num_heads: int = 4, top_channels: int = 32, decoder_channels: int = 48,
               latent_channels: int = 8, patch_size: int = 8, crop_size: int = 64,
               num_registers: int = 4, kappa: float = 8.0, position_frequencies: int = 5,
               surface_keys: bool = True, qk_norm: bool = True, qk_gain: float = 1.5,
               fusion: str = "evidence", aligned_init: bool = True,
               return_logits: bool = False):
    super().__init__()
    if grid_size % token_grid:
      raise ValueError(f"grid_size ({grid_size}) must be a multiple of token_grid "
                       f"({token_grid})")
    if crop_size % patch_size:
      raise ValueError(f"crop_size ({crop_size}) must be a multiple of patch_size "
                       f"({patch_size})")
    if fusion not in FUSIONS:
      raise ValueError(f"fusion must be one of {FUSIONS}, got {fusion!r}")
    self.config = dict(token_grid=token_grid, grid_size=grid_size, channels=channels,
                       num_heads=num_heads, top_channels=top_channels,
                       decoder_channels=decoder_channels, latent_channels=latent_channels,
                       patch_size=patch_size, crop_size=crop_size,
                       num_registers=num_registers, kappa=kappa,
                       position_frequencies=position_frequencies, surface_keys=surface_keys,
                       qk_norm=qk_norm, qk_gain=qk_gain, fusion=fusion,
                       aligned_init=aligned_init)
    self.token_grid = token_grid
    self.grid_size = grid_size
    self.channels = channels
    self.patch_size = patch_size
    self.crop_size = crop_size
    self.patch_start = 1 + num_registers
    self.kappa = float(kappa)
    self.frequencies = position_frequencies
    self.surface_keys = surface_keys
    self.fusion = fusion
    self.return_logits = return_logits
    self.batch_invariant = True
    self.anchor_grid = crop_size // patch_size
    self.subcell = grid_size // token_grid
    fourier = 3 * 2 * position_frequencies

    self.patch_embed = nn.Conv2d(INPUT_CHANNELS, channels, patch_size, stride=patch_size)
    if surface_keys:
      self.surface_embed = nn.Linear(fourier + 1, channels)
      self.no_surface = nn.Parameter(torch.randn(channels) * 0.02)
    self.key_mlp = nn.Sequential(nn.GELU(), nn.Linear(channels, channels))
    self.cls_token = nn.Parameter(torch.randn(1, channels) * 0.02)
    self.register_tokens = nn.Parameter(torch.randn(num_registers, channels) * 0.02)
    self.token_embed = nn.Linear(fourier, channels)
    self.backbone = _Backbone(channels, num_heads, qk_norm, qk_gain)
    self.observed_head = nn.Linear(channels, self.subcell ** 3)
    self.position_embed = nn.Linear(self.anchor_grid ** 2, channels, bias=False)
    self.depth_embed = nn.Linear(2 * _DEPTH_FREQUENCIES, channels)
    self.view_embed = nn.Linear(channels, channels)
    self.to_latent = nn.Linear(channels, latent_channels)
    self.top_channels = top_channels
    self.fuse = nn.Linear(channels * (2 if fusion == "mean-max" else 1), top_channels)
    self.decoder = Decoder(top_channels, decoder_channels, self.subcell ** 3)
    self.refine = nn.Sequential(nn.Conv3d(1 + _HULL_CHANNELS, 16, 1), nn.SiLU(),
                                nn.Conv3d(16, 1, 1))
    self.register_buffer("centers", token_centers(token_grid), persistent=False)
    self.register_buffer("cell_centers", token_centers(grid_size), persistent=False)
    if aligned_init and surface_keys:
      self.align_position_paths()

  def logit_parameter_names(self) -> list[str]:
    """The parameters that form the attention logits: the query and key paths (training
    may give them a smaller learning rate, so that the aligned start is not scrambled by
    the first steps of Adam)."""
    prefixes = ("token_embed.", "surface_embed.", "no_surface", "key_mlp.", "patch_embed.",
                "backbone.blocks.0.norm_q.", "backbone.blocks.0.cross_attn.shape.to_q.",
                "backbone.blocks.0.cross_attn.shape.to_kv.",
                "backbone.blocks.0.cross_attn.shape.q_rms_norm.",
                "backbone.blocks.0.cross_attn.shape.k_rms_norm.")
    return [name for name, _ in self.named_parameters() if name.startswith(prefixes)]

  @torch.no_grad()
  def align_position_paths(self) -> None:
    """Initial weights under which a query and a key start alike when the token's centre
    and the patch's surface points coincide (all of them are trained afterwards).

    The surface features of the keys start with the token embedding's weights, the key
    MLP's residual starts at zero, the patch convolution small, and the attention's key
    projection equal to its query projection (biases zero): the logits then start as a
    (normalized) similarity of the Fourier features of the token centre and of the patch's
    surface points, so the attention can find the patch that sees a token from the first
    step instead of having to discover the match. This is an initialization, not a term of
    the logits: nothing geometric is added to them, and training may undo it.
    """
    fourier = self.token_embed.weight.shape[1]
    self.surface_embed.weight[:, :fourier].copy_(self.token_embed.weight)
    self.surface_embed.weight[:, fourier:].zero_()
    self.surface_embed.bias.copy_(self.token_embed.bias)
    self.key_mlp[-1].weight.zero_()
    self.key_mlp[-1].bias.zero_()
    self.patch_embed.weight.mul_(0.1)
    self.patch_embed.bias.mul_(0.1)
    attention = self.cross_attention
    channels = self.channels
    attention.to_q.bias.zero_()
    attention.to_kv.weight[:channels].copy_(attention.to_q.weight)
    attention.to_kv.bias[:channels].zero_()

  @property
  def cross_attention(self) -> CrossAttention:
    """``backbone.blocks[0].cross_attn["shape"]``."""
    return self.backbone.blocks[0].cross_attn["shape"]

  @property
  def num_tokens(self) -> int:
    return self.token_grid ** 3

  # --- inputs -------------------------------------------------------------------

  def surface_statistics(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per patch, the mean Fourier features [V, A, 6F] of its surface points and the
    share [V, A] of its pixels on the object, from pixel channels [V, 8, S, S]."""
    points, mask = pixels[:, :3], pixels[:, 6:7]
    features = fourier_features(points.permute(0, 2, 3, 1), self.frequencies)
    features = features.permute(0, 3, 1, 2) * mask  # [V, 6F, S, S]
    pool = nn.functional.avg_pool2d
    share = pool(mask, self.patch_size)  # [V, 1, h, w]
    mean = pool(features, self.patch_size) / share.clamp_min(1.0 / self.patch_size ** 2)
    return mean.flatten(2).transpose(1, 2), share.flatten(1)

  def condition_tokens(self, views: ViewBatch) -> torch.Tensor:
    """[V, L, C]: class, registers, then the patches (what and where their surface is)."""
    pixels = pixel_channels(views, self.crop_size)
    patches = self.patch_embed(pixels).flatten(2).transpose(1, 2)  # [V, A, C]
    if self.surface_keys:
      surface, share = self.surface_statistics(pixels)
      patches = (patches + self.surface_embed(torch.cat([surface, share[..., None]], dim=-1))
                 + (1.0 - share[..., None]) * self.no_surface)
    patches = patches + self.key_mlp(patches)
    prefix = torch.cat([self.cls_token, self.register_tokens])
    return torch.cat([prefix[None].expand(patches.shape[0], -1, -1), patches], dim=1)

  def query_tokens(self) -> torch.Tensor:
    """[Q, C] the tokens' queries: their canonical centres only, the same for every view."""
    return self.token_embed(fourier_features(self.centers, self.frequencies))

  def view_terms(self, views: ViewBatch) -> torch.Tensor:
    """[V, Q, C] what each view adds to a token after the attention: the positional term
    at its projection (zero off the crop) and its depth relative to the cube centre's."""
    pose = views.world_from_camera.to(torch.float32)
    rotation, origin = pose[:, :3, :3], pose[:, :3, 3]
    local = torch.einsum("vji,vqj->vqi", rotation, self.centers[None] - origin[:, None])
    depth = local[..., 2]
    safe = torch.where(depth > 1e-6, depth, torch.ones_like(depth))
    k = views.intrinsics.to(torch.float32)
    u = k[:, None, 0, 0] * local[..., 0] / safe + k[:, None, 0, 2]
    v = k[:, None, 1, 1] * local[..., 1] / safe + k[:, None, 1, 2]
    uv = torch.stack([2.0 * u / self.crop_size - 1.0, 2.0 * v / self.crop_size - 1.0], dim=-1)
    inside = ((depth > 1e-6) & (uv.abs() <= 1.0).all(dim=-1)).to(uv.dtype)
    centre_depth = torch.einsum("vj,vj->v", rotation[:, :, 2], -origin)
    relative = (depth - centre_depth[:, None])[..., None]
    grid = patch_grid_features(uv, self.anchor_grid, self.anchor_grid) * inside[..., None]
    return (self.position_embed(grid)
            + self.depth_embed(fourier_features(relative, _DEPTH_FREQUENCIES)))

  # --- per view -------------------------------------------------------------------

  def attend(self, views: ViewBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(grounded [V, Q, C], hidden [V, Q, C], logits [V, heads, Q, L])``: the token
    states right after the attention (position and what was attended), the states
    with the view terms and the MLP, and the attention logits."""
    context = self.condition_tokens(views)
    queries = self.query_tokens()[None].expand(context.shape[0], -1, -1)
    block = self.backbone.blocks[0]
    attention = block.cross_attn["shape"]
    # Called as a module, so that forward hooks (bridges.sam3d) see the call.
    attention.store_logits = True
    try:
      attended = attention(block.norm_q(queries), context)
      logits = attention.last_logits
    finally:
      attention.store_logits = False
      attention.last_logits = None
    grounded = queries + attended
    # What the whole view shows (its patches' mean), offered to every token after the
    # attention: without it, a uniform attention over the patches is the cheapest way to
    # a global shape descriptor, and training flattened the attention into one (the
    # entropy confidence fell to about 0.005 for every token).
    whole_view = self.view_embed(context[:, self.patch_start:].mean(dim=1))
    hidden = grounded + self.view_terms(views) + whole_view[:, None]
    hidden = hidden + block.mlp(block.norm_mlp(hidden))
    return grounded, hidden, logits

  def attention_statistics(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Patch mass and entropy confidence [V, Q] of logits [V, heads, Q, L], head-averaged,
    with gradients (the training path; the same numbers as
    :func:`bridges.patch_attention_statistics`, whose entropy has no safe gradient at 0)."""
    start = self.patch_start
    # One log-softmax over all L: the patch attention renormalized is p_l / mass, so
    # its entropy is log(mass) - sum_l (p_l / mass) log p_l.
    log_p = torch.log_softmax(logits, dim=-1)[..., start:]
    p = log_p.exp()
    mass = p.sum(dim=-1)
    entropy = mass.log() - (p * log_p).sum(dim=-1) / mass
    confidence = (1.0 - entropy / math.log(logits.shape[-1] - start)).clamp(0.0, 1.0)
    return mass.mean(dim=1), confidence.mean(dim=1)

  # --- across views ---------------------------------------------------------------

  def fuse_views(self, hidden: torch.Tensor, evidence: torch.Tensor) -> torch.Tensor:
    """[P, Q, top] fused token states of P view sets from [P, V, Q, C] states and their
    [P, V, Q] evidence: the evidence-weighted mean (Stream3D's Eq. 1), or mean and max."""
    if self.fusion == "mean-max":
      return self.fuse(torch.cat([hidden.mean(dim=1), hidden.amax(dim=1)], dim=-1))
    weights = evidence / evidence.sum(dim=1, keepdim=True).clamp_min(1e-6)
    return self.fuse(torch.einsum("pvq,pvqc->pqc", weights, hidden))

  def hull_channels(self, states: torch.Tensor) -> torch.Tensor:
    """[P, 2, G, G, G] the visual hull of P view sets from ray states [P, V, G^3]: carved
    by some view, and the share of the views that do not know the cell."""
    channels = torch.stack([(states == RAY_FREE).any(dim=1).float(),
                            (states == RAY_UNKNOWN).float().mean(dim=1)], dim=1)
    return channels.reshape((states.shape[0], _HULL_CHANNELS) + (self.grid_size,) * 3)

  def decode_batch(self, hidden: torch.Tensor, evidence: torch.Tensor,
                   ray_states: torch.Tensor) -> torch.Tensor:
    """[P, G, G, G] occupancy logits of P view sets from their token states [P, V, Q, C],
    evidence [P, V, Q] and ray states [P, V, G^3]."""
    pairs = hidden.shape[0]
    fused = self.fuse_views(hidden, evidence)
    t, s = self.token_grid, self.subcell
    grid = fused.transpose(1, 2).reshape(pairs, self.top_channels, t, t, t)
    cells = _convolve(self.decoder, grid, self.batch_invariant)  # [P, s^3, T, T, T]
    cells = cells.reshape(pairs, s, s, s, t, t, t).permute(0, 4, 1, 5, 2, 6, 3)
    logits = cells.reshape(pairs, self.grid_size, self.grid_size, self.grid_size)
    stacked = torch.cat([logits[:, None], self.hull_channels(ray_states)], dim=1)
    return logits + _convolve(self.refine, stacked, self.batch_invariant)[:, 0]

  def ray_states(self, views: ViewBatch) -> torch.Tensor:
    """[V, G^3] uint8 ray states of the views (:func:`bridges.learned.cell_ray_states`)."""
    return cell_ray_states(views, self.cell_centers, self.crop_size, self.grid_size)

  # --- training -------------------------------------------------------------------

  def training_outputs(self, views: ViewBatch
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(occupancy logits [G, G, G], auxiliary loss, grounding loss)`` with gradients.

    Both losses are self-supervised from the input views alone. The auxiliary
    loss is the binary cross-entropy of :attr:`observed_head` on each view's
    post-attention token state against the sub-cells that view's depth observed
    (:func:`token_subcell_targets`); the grounding loss
    (:func:`grounding_loss`) asks the attention of a token to go to the patches
    whose depth put surface points in its cube (:func:`token_patch_counts`).
    """
    grounded, hidden, logits = self.attend(views)
    mass, confidence = self.attention_statistics(logits)
    evidence = differentiable_evidence(mass, confidence, kappa=self.kappa)
    states = self.ray_states(views)
    occupancy = self.decode_batch(hidden[None], evidence[None], states[None])[0]
    target = token_subcell_targets(states, self.token_grid)
    auxiliary = nn.functional.binary_cross_entropy_with_logits(
        self.observed_head(grounded), target)
    counts = token_patch_counts(pixel_channels(views, self.crop_size), self.token_grid,
                                self.patch_size)
    return occupancy, auxiliary, grounding_loss(logits, counts, self.patch_start)

  def occupancy_logits(self, views: ViewBatch) -> torch.Tensor:
    """[G, G, G] occupancy logits with gradients."""
    return self.training_outputs(views)[0]

  # --- inference --------------------------------------------------------------------

  def forward(self, views: ViewBatch) -> GeneratorOutput:
    """Runs the generator on V views (see :class:`bridges.GeneratorOutput`); the same
    numbers as :meth:`decode_views` of :meth:`encode_views`."""
    with torch.no_grad():
      encoded, logits = self._encode(views)
      output = self.decode_views({name: value[None] for name, value in encoded.items()})
      features = self.to_latent(encoded["hidden"])
      if self.return_logits:
        return GeneratorOutput(token_features=features,
                               occupancy_logits=output.occupancy_logits[0],
                               attention_logits=logits, patch_start=self.patch_start,
                               patch_end=logits.shape[-1])
    return GeneratorOutput(token_features=features, occupancy_logits=output.occupancy_logits[0],
                           evidence=output.evidence[0])

  def _encode(self, views: ViewBatch) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    _, hidden, logits = self.attend(views)
    mass, confidence = patch_attention_statistics(logits, patch_start=self.patch_start,
                                                  patch_end=logits.shape[-1])
    return dict(hidden=hidden, mass=mass.to(torch.float32),
                confidence=confidence.to(torch.float32), rays=self.ray_states(views)), logits

  @torch.no_grad()
  def encode_views(self, views: ViewBatch) -> dict[str, torch.Tensor]:
    """What the generator computes of each view alone, for V independent views.

    Returns:
      ``hidden`` [V, Q, C] token states, ``mass`` and ``confidence`` [V, Q]
      the attention statistics of Stream3D's evidence (head-averaged), ``rays``
      [V, G^3] uint8 ray states.
    """
    return self._encode(views)[0]

  @torch.no_grad()
  def decode_views(self, encoded: dict[str, torch.Tensor]) -> BatchOutput:
    """The outputs of P view sets from their stacked :meth:`encode_views` entries
    ([P, V, ...]): the evidence of each set's views (relative to that set), and the
    occupancy decoded from the evidence-fused token states."""
    evidence = evidence_from_statistics(encoded["mass"], encoded["confidence"],
                                        kappa=self.kappa)
    occupancy = self.decode_batch(encoded["hidden"], evidence, encoded["rays"])
    return BatchOutput(evidence=evidence, occupancy_logits=occupancy)

  def evidence_of(self, views: ViewBatch) -> torch.Tensor:
    """[V, Q] the mass-relative evidence of the attention logits (for checks)."""
    with torch.no_grad():
      _, _, logits = self.attend(views)
      return mass_relative_evidence(logits, patch_start=self.patch_start,
                                    patch_end=logits.shape[-1], kappa=self.kappa)


def load_grounded(name_or_path=DEFAULT_WEIGHTS, **options) -> GroundedGenerator:
  """:func:`bridges.load_generator` of ``learned-grounded`` weights; ValueError for others."""
  return load_generator(name_or_path, architecture=ARCHITECTURE, **options)
