"""A small, real torch sparse-structure generator that runs on a CPU.

:class:`ReferenceGenerator` follows the shape of SAM3D's sparse-structure
stage at toy scale, so that the bridge is exercised end to end on real torch
code:

* condition tokens: a class token, 4 register tokens and the image patch
  tokens of a conv patch embedding (patch 8: 64 patches for a 64 x 64 image),
  laid out like DINO's, so ``patch_start = 5``;
* query tokens: the T^3 = 16^3 shape tokens, embedded from Fourier features
  of their centres in the canonical cube ``[-0.5, 0.5]^3``;
* camera-aware cross-attention: each query's centre is projected into the
  view (pose and intrinsics), and a positional term computed from the
  projected point (Gaussian features over the patch-centre grid, zero when
  the point is behind the camera or outside the image) is added to the
  query; the same positional map of each patch centre is added to the patch
  tokens. The module has SAM3D's layout (``backbone.blocks[0].cross_attn
  ["shape"]`` with ``to_q``/``to_kv``), so :mod:`bridges.sam3d`'s hook works
  on it, and the logits are exactly ``q k^T / sqrt(head_dim)``;
* per-view token features (C = 8 latent channels) from the attention output,
  fused across views with the mass-relative evidence as weights (Stream3D's
  Eq. 1) and decoded by a small 3D conv decoder (16^3 -> 64^3); the
  occupancy logits are the decoder output standardized over the grid plus a
  fixed ball prior (radius 0.3), so that the occupancy is an object-like
  blob whose boundary moves with the views.

Weights: every parameter is drawn by torch's default initializers after
``torch.manual_seed(seed)`` (restoring the global RNG state afterwards), with
two deterministic choices: the query/key projection biases are zero and the
key half of ``to_kv`` starts equal to ``to_q``, so that a query's positional
term and a nearby patch's positional term raise their dot product; the
positional map is scaled by ``POSITION_SCALE``. The network is untrained:
its occupancy is not a reconstruction of anything, and its evidence only
reflects its random weights and the view geometry. Measured here (8 views
on a circle around the cube): for 80% of the in-view tokens the most
attended patch lies within one patch of the token's projection (chance:
14%), and tokens outside the view get about 30 times less evidence than
tokens inside it.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from bridges.evidence import mass_relative_evidence
from bridges.protocol import GeneratorOutput, ViewBatch


# Positional features have unit peaks; this scale makes them dominate the
# random content features in the attention logits.
POSITION_SCALE = 16.0
# The occupancy prior: a ball of this radius in the canonical cube, with logits
# BALL_SHARPNESS * (BALL_RADIUS - r), to which the standardized decoder output
# is added.
BALL_RADIUS = 0.3
BALL_SHARPNESS = 10.0


class CrossAttention(nn.Module):
  """Multi-head cross-attention with SAM3D's attribute layout.

  ``to_q`` maps C -> C, ``to_kv`` maps C_ctx -> 2 C (keys first, then values,
  each split into heads), ``to_out`` maps C -> C. ``forward(x, context)``
  returns the output and, like SAM3D's ``store_attn_map``, keeps the logits
  of the call in ``last_logits`` when ``store_logits`` is True.
  """

  def __init__(self, channels: int, num_heads: int, ctx_channels: int | None = None):
    super().__init__()
    if channels % num_heads:
      raise ValueError(f"channels ({channels}) must be a multiple of num_heads ({num_heads})")
    self.channels = channels
    self.num_heads = num_heads
    self.head_dim = channels // num_heads
    self.ctx_channels = channels if ctx_channels is None else ctx_channels
    self.qk_rms_norm = False
    self.to_q = nn.Linear(channels, channels)
    self.to_kv = nn.Linear(self.ctx_channels, 2 * channels)
    self.to_out = nn.Linear(channels, channels)
    self.store_logits = False
    self.last_logits: torch.Tensor | None = None

  def _heads(self, x, context):
    batch, num_queries, _ = x.shape
    num_condition = context.shape[1]
    q = self.to_q(x).reshape(batch, num_queries, self.num_heads, self.head_dim)
    kv = self.to_kv(context).reshape(batch, num_condition, 2, self.num_heads, self.head_dim)
    return q, kv[:, :, 0], kv[:, :, 1]

  def logits(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
    """[B, heads, Q, L] pre-softmax logits ``q k^T / sqrt(head_dim)``."""
    q, k, _ = self._heads(x, context)
    return torch.einsum("bqhd,blhd->bhql", q, k) * self.head_dim ** -0.5

  def attend(self, x: torch.Tensor, context: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """The output [B, Q, C] and the logits [B, heads, Q, L] of one call."""
    q, k, v = self._heads(x, context)
    logits = torch.einsum("bqhd,blhd->bhql", q, k) * self.head_dim ** -0.5
    h = torch.einsum("bhql,blhd->bqhd", torch.softmax(logits, dim=-1), v)
    return self.to_out(h.reshape(x.shape)), logits

  def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
    out, logits = self.attend(x, context)
    self.last_logits = logits if self.store_logits else None
    return out


class _Block(nn.Module):
  def __init__(self, channels: int, num_heads: int):
    super().__init__()
    self.cross_attn = nn.ModuleDict({"shape": CrossAttention(channels, num_heads)})


class _Backbone(nn.Module):
  def __init__(self, channels: int, num_heads: int):
    super().__init__()
    self.blocks = nn.ModuleList([_Block(channels, num_heads)])


def patch_grid_features(uv: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
  """Gaussian features [..., rows * cols] of normalized image points [..., 2] over a patch grid.

  Feature ``r * cols + c`` is ``exp(-|uv - centre(r, c)|^2 / (2 sigma^2))``
  for the patch centre in row ``r`` and column ``c`` (row-major, like the
  patch tokens; ``sigma = 2 / max(rows, cols)``, one patch), computed as the
  outer product of the two 1D Gaussians.
  """
  ys = (torch.arange(rows, dtype=uv.dtype, device=uv.device) + 0.5) / rows * 2.0 - 1.0
  xs = (torch.arange(cols, dtype=uv.dtype, device=uv.device) + 0.5) / cols * 2.0 - 1.0
  sigma = 2.0 / max(rows, cols)
  gx = torch.exp(-(uv[..., 0:1] - xs) ** 2 / (2.0 * sigma * sigma))  # [..., cols]
  gy = torch.exp(-(uv[..., 1:2] - ys) ** 2 / (2.0 * sigma * sigma))  # [..., rows]
  return (gy[..., :, None] * gx[..., None, :]).flatten(-2)


def token_centers(token_grid: int) -> torch.Tensor:
  """[T^3, 3] float32 token centres in the canonical cube, C order of [x, y, z]."""
  steps = (torch.arange(token_grid, dtype=torch.float32) + 0.5) / token_grid - 0.5
  grid = torch.stack(torch.meshgrid(steps, steps, steps, indexing="ij"), dim=-1)
  return grid.reshape(-1, 3)


class ReferenceGenerator(nn.Module):
  """A small deterministic torch sparse-structure generator (see the module docstring).

  Satisfies :class:`bridges.SparseStructureGenerator`. A forward for V = 8
  views at 64 x 64 takes a small fraction of a second on a 2-core CPU.

  Args:
    seed: seed of the weights.
    token_grid: T (16; Q = T^3).
    grid_size: G (64), ``4 * T``: the decoder upsamples twice by 2.
    channels: width of the attention (32).
    num_heads: attention heads (2).
    latent_channels: C of the token features (8, like SAM3D's shape latent).
    patch_size: pixels per patch side (8).
    image_size: ``(H, W)`` the positional grid is built for (64, 64); other
      sizes that are multiples of ``patch_size`` work too.
    num_registers: register tokens after the class token (4, like DINO).
    kappa: strength of the relative-mass term of the evidence (8).
    return_logits: return the raw attention logits [V, heads, Q, L] instead
      of the evidence (the bridge then computes the evidence).
  """

  def __init__(self, *, seed: int = 0, token_grid: int = 16, grid_size: int = 64,
               channels: int = 32, num_heads: int = 2, latent_channels: int = 8,
               patch_size: int = 8, image_size: tuple[int, int] = (64, 64),
               num_registers: int = 4, kappa: float = 8.0, return_logits: bool = False):
    super().__init__()
    if grid_size != 4 * token_grid:
      raise ValueError(f"grid_size must be 4 * token_grid = {4 * token_grid}, got {grid_size}")
    height, width = image_size
    if height % patch_size or width % patch_size:
      raise ValueError(f"image_size {image_size} must be a multiple of patch_size {patch_size}")
    self.token_grid = token_grid
    self.grid_size = grid_size
    self.channels = channels
    self.latent_channels = latent_channels
    self.patch_size = patch_size
    self.num_registers = num_registers
    self.kappa = float(kappa)
    self.return_logits = return_logits
    self.patch_start = 1 + num_registers
    self.anchor_shape = (height // patch_size, width // patch_size)

    state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
      self.patch_embed = nn.Conv2d(3, channels, kernel_size=patch_size, stride=patch_size)
      self.cls_token = nn.Parameter(torch.randn(1, channels) * 0.02)
      self.register_tokens = nn.Parameter(torch.randn(num_registers, channels) * 0.02)
      self.frequencies = 3  # Fourier octaves of the 3D token positions
      self.token_embed = nn.Linear(3 * 2 * self.frequencies, channels)
      self.position_embed = nn.Linear(self.anchor_shape[0] * self.anchor_shape[1], channels,
                                      bias=False)
      self.backbone = _Backbone(channels, num_heads)
      self.to_latent = nn.Linear(channels, latent_channels)
      self.decoder = nn.Sequential(
          nn.Conv3d(latent_channels, 16, kernel_size=3, padding=1), nn.SiLU(),
          nn.ConvTranspose3d(16, 16, kernel_size=2, stride=2), nn.SiLU(),
          nn.ConvTranspose3d(16, 8, kernel_size=2, stride=2), nn.SiLU(),
          nn.Conv3d(8, 1, kernel_size=3, padding=1))
      attention = self.cross_attention
      with torch.no_grad():
        attention.to_q.bias.zero_()
        attention.to_kv.bias[:channels].zero_()
        attention.to_kv.weight[:channels].copy_(attention.to_q.weight)
        # Positional features have unit peaks; scale them to dominate content.
        self.position_embed.weight.mul_(POSITION_SCALE)
    finally:
      torch.random.set_rng_state(state)
    self.register_buffer("centers", token_centers(token_grid), persistent=False)
    radius = token_centers(grid_size).norm(dim=-1).reshape((grid_size,) * 3)
    self.register_buffer("ball_prior", BALL_SHARPNESS * (BALL_RADIUS - radius),
                         persistent=False)

  @property
  def cross_attention(self) -> CrossAttention:
    """The camera-aware cross-attention, ``backbone.blocks[0].cross_attn["shape"]``."""
    return self.backbone.blocks[0].cross_attn["shape"]

  @property
  def num_tokens(self) -> int:
    return self.token_grid ** 3

  def _fourier(self, points: torch.Tensor) -> torch.Tensor:
    scales = math.pi * 2.0 ** torch.arange(self.frequencies, dtype=points.dtype,
                                           device=points.device)
    angles = points[..., :, None] * scales  # [..., 3, F]
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)

  def _anchor_features(self, uv: torch.Tensor) -> torch.Tensor:
    return patch_grid_features(uv, *self.anchor_shape)

  def project(self, views: ViewBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalized image coordinates [V, Q, 2] of the token centres and in-view flags [V, Q]."""
    pose = views.world_from_camera.to(torch.float32)
    rotation, center = pose[:, :3, :3], pose[:, :3, 3]
    local = torch.einsum("vji,vqj->vqi", rotation, self.centers[None] - center[:, None])
    depth = local[..., 2]
    safe = torch.where(depth > 1e-6, depth, torch.ones_like(depth))
    k = views.intrinsics.to(torch.float32)
    u = k[:, None, 0, 0] * local[..., 0] / safe + k[:, None, 0, 2]
    v = k[:, None, 1, 1] * local[..., 1] / safe + k[:, None, 1, 2]
    height, width = views.image_size
    uv = torch.stack([2.0 * u / width - 1.0, 2.0 * v / height - 1.0], dim=-1)
    inside = (depth > 1e-6) & (uv.abs() <= 1.0).all(dim=-1)
    return uv, inside

  def condition_tokens(self, views: ViewBatch) -> torch.Tensor:
    """[V, L, C] condition tokens: class, registers, then patches with positions."""
    images = views.images.to(torch.float32)
    if views.masks is not None:
      images = images * views.masks[:, None].to(images.dtype)
    patches = self.patch_embed(images * 2.0 - 1.0)  # [V, C, h, w]
    num_views, _, rows, cols = patches.shape
    patches = patches.flatten(2).transpose(1, 2)  # [V, h*w, C] in row-major order
    grid = dict(dtype=torch.float32, device=images.device)
    ys = (torch.arange(rows, **grid) + 0.5) / rows * 2.0 - 1.0
    xs = (torch.arange(cols, **grid) + 0.5) / cols * 2.0 - 1.0
    centers = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1).reshape(-1, 2)
    patches = patches + self.position_embed(self._anchor_features(centers))[None]
    prefix = torch.cat([self.cls_token, self.register_tokens])[None].expand(num_views, -1, -1)
    return torch.cat([prefix, patches], dim=1)

  def query_tokens(self, views: ViewBatch) -> torch.Tensor:
    """[V, Q, C] query tokens: 3D embedding plus the camera-aware positional term."""
    uv, inside = self.project(views)
    position = self._anchor_features(uv) * inside[..., None].to(uv.dtype)
    content = self.token_embed(self._fourier(self.centers))  # [Q, C]
    return content[None] + self.position_embed(position)

  @torch.no_grad()
  def forward(self, views: ViewBatch) -> GeneratorOutput:
    """Runs the generator on V views (see :class:`bridges.GeneratorOutput`).

    Returns:
      token features [V, Q, 8], occupancy logits [64, 64, 64], and the
      evidence [V, Q] (or, with ``return_logits``, the attention logits
      [V, heads, Q, L] and the patch range).
    """
    if views.images.shape[-2] // self.patch_size * (
        views.images.shape[-1] // self.patch_size) != self.anchor_shape[0] * self.anchor_shape[1]:
      raise ValueError(f"views.images must be {self.anchor_shape[0] * self.patch_size} x "
                       f"{self.anchor_shape[1] * self.patch_size}, got "
                       f"{tuple(views.images.shape[-2:])}")
    context = self.condition_tokens(views)
    queries = self.query_tokens(views)
    attention = self.cross_attention
    # Called as a module, so that forward hooks (bridges.sam3d) see the call.
    attention.store_logits = True
    try:
      attended = attention(queries, context)
      logits = attention.last_logits  # [V, heads, Q, L]
    finally:
      attention.store_logits = False
      attention.last_logits = None
    hidden = queries + attended
    features = self.to_latent(hidden)  # [V, Q, C_latent]
    patch_end = context.shape[1]
    evidence = mass_relative_evidence(logits, patch_start=self.patch_start,
                                      patch_end=patch_end, kappa=self.kappa)
    weights = evidence / evidence.sum(dim=0, keepdim=True).clamp_min(1e-12)
    fused = torch.einsum("vq,vqc->qc", weights, features)
    grid = fused.T.reshape(1, self.latent_channels, *(self.token_grid,) * 3)
    raw = self.decoder(grid)[0, 0]
    # The untrained decoder's output is nearly constant; standardized and
    # added to a fixed ball, it gives an object-like blob whose boundary moves
    # with the views' features (not a reconstruction of anything).
    raw = (raw - raw.mean()) / raw.std().clamp_min(1e-12)
    occupancy = raw + self.ball_prior
    if self.return_logits:
      return GeneratorOutput(token_features=features, occupancy_logits=occupancy,
                             attention_logits=logits, patch_start=self.patch_start,
                             patch_end=patch_end)
    return GeneratorOutput(token_features=features, occupancy_logits=occupancy,
                           evidence=evidence)
