"""A small trained sparse-structure generator: depth views in, occupancy and evidence out.

:class:`LearnedGenerator` is a direct occupancy predictor with the module
layout of SAM 3D's sparse-structure stage, small enough to train on a 2-core
CPU (``python -m matisse_jax.app.training``) and to run in the planning loop.

Why a direct predictor and not flow matching: a flow model needs tens of
network evaluations per reconstruction; the planner calls the generator after
every view, and a forward for 5 views must stay near 100 ms here. A direct
predictor is one evaluation, deterministic (the occupancy change that stops
an episode is not sampling noise), and trains in minutes. The cross-attention
from the shape tokens to the view tokens, which carries the evidence, is
the same as in a flow backbone.

Inputs (per view, :class:`~matisse_jax.sim.generator_views.GeneratorView`
rendered by the simulator): the canonical depth ``ViewBatch.depths``
[V, S, S], the object mask, the ``known`` mask (object, or provably empty
ray) and the crop camera (canonical pose, crop intrinsics). Per pixel the
network reads 8 channels: the pointmap (canonical xyz of the surface, 0 off
the object), the ray direction (canonical), the mask and the known mask.

The network:

* condition tokens: a class token, 4 register tokens, then 8 x 8-pixel
  patches of the 8 channels (64 for a 64 x 64 crop), laid out like DINO's
  (``patch_start = 5``), each with a positional term (Gaussian features of
  its centre over the patch grid);
* query tokens: the 16^3 shape tokens, Fourier features of their canonical
  centres, plus per view the same positional term at their projection
  (zero when outside the crop) and Fourier features of their depth relative
  to the cube centre's;
* ``backbone.blocks[0].cross_attn["shape"]``: multi-head cross-attention
  (``to_q``, ``to_kv`` with keys first, ``num_heads``), so
  :mod:`bridges.sam3d`'s hook reads it, then an MLP: per-view token features;
* fusion across views: mean and max over the views (order-free);
* decoder: a small 3D U-Net on the 16^3 token grid (16 -> 8 -> 4 -> 8 ->
  16), then 4^3 sub-cells per token (a 3D pixel shuffle): 64^3 logits;
* refinement at 64^3: what the views' rays say of each cell (carved, on the
  surface, behind it, unknown; :meth:`LearnedGenerator.cell_ray_features`)
  and the logits, through a per-cell MLP (5 -> 16 -> 1), added to the logits.

The evidence is Stream3D's mass-relative evidence of the attention logits
(:func:`bridges.mass_relative_evidence`).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from pathlib import Path

import torch
from torch import nn

from bridges.evidence import (evidence_from_statistics, mass_relative_evidence,
                              patch_attention_statistics)
from bridges.protocol import BatchOutput, GeneratorOutput, ViewBatch
from bridges.reference import CrossAttention, patch_grid_features, token_centers

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_WEIGHTS = "learned-small"
ARCHITECTURE = "learned-small"
"""The manifest's ``architecture`` of this module's network (the default of manifests
written before the field existed)."""
INPUT_CHANNELS = 8
_DEPTH_FREQUENCIES = 4
_POSITION_FREQUENCIES = 4
_RAY_CHANNELS = 4  # per cell: carved, on a surface, unknown, behind a surface
# What one view's ray says of a cell (LearnedGenerator.cell_ray_states).
RAY_FREE, RAY_SURFACE, RAY_UNKNOWN, RAY_BEHIND = 0, 1, 2, 3


def _view(views: ViewBatch, index: int) -> ViewBatch:
  """View ``index`` of a batch, as a batch of one."""
  return ViewBatch(**{name: None if value is None else value[index:index + 1]
                      for name, value in vars(views).items()})


def pixel_channels(views: ViewBatch, crop_size: int) -> torch.Tensor:
  """[V, 8, S, S] per-pixel inputs of S x S crops (S = ``crop_size``): pointmap (canonical
  xyz of the surface, 0 off the object, 3), ray direction (3), mask, known."""
  if views.depths is None or views.masks is None or views.known is None:
    raise ValueError("the trained generators need views.depths, views.masks and views.known "
                     "(matisse_jax.sim.generator_views)")
  num_views, height, width = views.depths.shape
  if (height, width) != (crop_size, crop_size):
    raise ValueError(f"views must be {crop_size} x {crop_size} crops, got "
                     f"{height} x {width}")
  k = views.intrinsics.to(torch.float32)
  pose = views.world_from_camera.to(torch.float32)
  grid = dict(dtype=torch.float32, device=views.depths.device)
  u = torch.arange(width, **grid) + 0.5
  v = torch.arange(height, **grid) + 0.5
  x = (u[None, None, :] - k[:, 0, 2, None, None]) / k[:, 0, 0, None, None]  # [V, 1, W]
  y = (v[None, :, None] - k[:, 1, 2, None, None]) / k[:, 1, 1, None, None]  # [V, H, 1]
  rays = torch.stack([x.expand(-1, height, -1), y.expand(-1, -1, width),
                      torch.ones(num_views, height, width, **grid)], dim=-1)  # z = 1
  directions = torch.einsum("vij,vhwj->vhwi", pose[:, :3, :3], rays)
  mask = views.masks.to(torch.float32)
  points = (pose[:, None, None, :3, 3] + views.depths.to(torch.float32)[..., None]
            * directions) * mask[..., None]
  unit = directions / directions.norm(dim=-1, keepdim=True)
  channels = torch.cat([points, unit, mask[..., None],
                        views.known.to(torch.float32)[..., None]], dim=-1)
  return channels.permute(0, 3, 1, 2)


def cell_ray_states(views: ViewBatch, cell_centers: torch.Tensor, crop_size: int,
                    grid_size: int) -> torch.Tensor:
  """[V, G^3] uint8 what each view's ray says of each cell centre ([G^3, 3] canonical),
  one view at a time: ``RAY_FREE`` (in front of the surface, or on a known-empty ray),
  ``RAY_SURFACE`` (within one cell of the depth), ``RAY_UNKNOWN`` (unknown pixel, or off
  the crop) or ``RAY_BEHIND``."""
  num_views = views.depths.shape[0]
  size = crop_size
  pose = views.world_from_camera.to(torch.float32)
  rotation_t = pose[:, :3, :3].transpose(1, 2)
  # Rows of the 3 x 4 projection K [R^T | -R^T t]: (u z, v z, z) = P [c, 1].
  projection = torch.cat([rotation_t, -(rotation_t @ pose[:, :3, 3:])], dim=2)
  projection = views.intrinsics.to(torch.float32) @ projection  # [V, 3, 4]
  weights = projection[:, :, :3].reshape(3 * num_views, 3).T  # [3, 3V]
  image = torch.addmm(projection[:, :, 3].reshape(1, -1), cell_centers, weights)
  image = image.reshape(-1, num_views, 3)  # [cells, V, 3]
  z = image[..., 2]
  inside = z > 1e-6
  col = torch.floor(image[..., 0] / torch.where(inside, z, torch.ones_like(z)))
  row = torch.floor(image[..., 1] / torch.where(inside, z, torch.ones_like(z)))
  inside &= (col >= 0) & (col < size) & (row >= 0) & (row < size)
  # One lookup per cell and view: depth on the object, +inf on a known-empty
  # ray, -inf where unknown (and at index size^2, the off-crop sentinel).
  depth = views.depths.to(torch.float32).flatten(1)
  table = torch.where(views.masks.flatten(1), depth,
                      torch.where(views.known.flatten(1), torch.inf, -torch.inf))
  table = torch.cat([table, torch.full((num_views, 1), -torch.inf)], dim=1)
  index = torch.where(inside, (row * size + col).long(), size * size)
  offsets = torch.arange(num_views, device=index.device) * (size * size + 1)
  seen = table.flatten()[index + offsets]  # [cells, V]
  margin = 1.0 / grid_size
  states = torch.full(seen.shape, RAY_BEHIND, dtype=torch.uint8, device=seen.device)
  states[(z - seen).abs() <= margin] = RAY_SURFACE
  states[seen == -torch.inf] = RAY_UNKNOWN
  states[z < seen - margin] = RAY_FREE
  return states.T.contiguous()


class _Block(nn.Module):
  def __init__(self, channels: int, num_heads: int):
    super().__init__()
    self.cross_attn = nn.ModuleDict({"shape": CrossAttention(channels, num_heads)})
    self.norm_q = nn.LayerNorm(channels)
    self.norm_mlp = nn.LayerNorm(channels)
    self.mlp = nn.Sequential(nn.Linear(channels, 2 * channels), nn.GELU(),
                             nn.Linear(2 * channels, channels))


class _Backbone(nn.Module):
  def __init__(self, channels: int, num_heads: int):
    super().__init__()
    self.blocks = nn.ModuleList([_Block(channels, num_heads)])


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
  return nn.Sequential(nn.Conv3d(cin, cout, 3, stride=stride, padding=1), nn.SiLU())


class Decoder(nn.Module):
  """[B, C, T, T, T] fused token features -> [B, (G/T)^3, T, T, T] sub-cell logits."""

  def __init__(self, channels: int, wide: int, subcells: int):
    super().__init__()
    self.top = _conv(channels, channels)
    self.down1 = nn.Sequential(_conv(channels, wide, 2), _conv(wide, wide))
    self.down2 = nn.Sequential(_conv(wide, wide, 2), _conv(wide, wide))
    self.up2 = nn.ConvTranspose3d(wide, wide, 2, stride=2)
    self.mid = _conv(wide, wide)
    self.up1 = nn.ConvTranspose3d(wide, channels, 2, stride=2)
    self.out = nn.Sequential(_conv(channels, channels), nn.Conv3d(channels, subcells, 1))

  def forward(self, x):
    x0 = self.top(x)
    x1 = self.down1(x0)
    x2 = self.down2(x1)
    x1 = self.mid(self.up2(x2) + x1)
    return self.out(self.up1(x1) + x0)


class LearnedGenerator(nn.Module):
  """The trained sparse-structure generator (see the module docstring).

  Satisfies :class:`bridges.SparseStructureGenerator`. Load the shipped
  weights with :func:`load_generator`.

  Args:
    token_grid: T (16; Q = T^3).
    grid_size: G (64), a multiple of T.
    channels: attention width (48).
    num_heads: attention heads (4).
    top_channels: width of the decoder's 16^3 level (32).
    decoder_channels: width of the decoder's 8^3 and 4^3 levels (48).
    latent_channels: C of the per-view token features (8).
    patch_size: pixels per patch side (8).
    crop_size: S, the views' crop size (64), a multiple of ``patch_size``.
    num_registers: register tokens after the class token (4).
    kappa: strength of the relative-mass term of the evidence (8).
    ray_features: refine the 64^3 logits with the views' per-cell ray
      features (True).
    return_logits: return the attention logits instead of the evidence.

  The attribute ``batch_invariant`` (True) makes :meth:`encode_views` encode
  one view at a time and :meth:`decode_views` run its 3D convolutions one
  view set at a time, so that a pair's outputs are the same bits whatever
  else is in the batch (the batched loop's ``--batch 1`` and default batch
  give the same views and metrics); set it to False to batch them (faster on
  a GPU).
  """

  architecture = ARCHITECTURE

  def __init__(self, *, token_grid: int = 16, grid_size: int = 64, channels: int = 48,
               num_heads: int = 4, top_channels: int = 32, decoder_channels: int = 48,
               latent_channels: int = 8,
               patch_size: int = 8, crop_size: int = 64, num_registers: int = 4,
               kappa: float = 8.0, ray_features: bool = True, return_logits: bool = False):
    super().__init__()
    if grid_size % token_grid:
      raise ValueError(f"grid_size ({grid_size}) must be a multiple of token_grid "
                       f"({token_grid})")
    if crop_size % patch_size:
      raise ValueError(f"crop_size ({crop_size}) must be a multiple of patch_size "
                       f"({patch_size})")
    self.config = dict(token_grid=token_grid, grid_size=grid_size, channels=channels,
                       num_heads=num_heads, top_channels=top_channels,
                       decoder_channels=decoder_channels,
                       latent_channels=latent_channels, patch_size=patch_size,
                       crop_size=crop_size, num_registers=num_registers, kappa=kappa,
                       ray_features=ray_features)
    self.token_grid = token_grid
    self.grid_size = grid_size
    self.channels = channels
    self.patch_size = patch_size
    self.crop_size = crop_size
    self.patch_start = 1 + num_registers
    self.kappa = float(kappa)
    self.return_logits = return_logits
    self.batch_invariant = True
    self.anchor_grid = crop_size // patch_size
    anchors = self.anchor_grid ** 2
    self.subcell = grid_size // token_grid

    self.patch_embed = nn.Conv2d(INPUT_CHANNELS, channels, patch_size, stride=patch_size)
    self.patch_mlp = nn.Sequential(nn.GELU(), nn.Linear(channels, channels))
    self.cls_token = nn.Parameter(torch.randn(1, channels) * 0.02)
    self.register_tokens = nn.Parameter(torch.randn(num_registers, channels) * 0.02)
    self.token_embed = nn.Linear(3 * 2 * _POSITION_FREQUENCIES, channels)
    self.position_embed = nn.Linear(anchors, channels, bias=False)
    self.depth_embed = nn.Linear(2 * _DEPTH_FREQUENCIES, channels)
    self.camera_embed = nn.Linear(3, channels)
    self.backbone = _Backbone(channels, num_heads)
    self.to_latent = nn.Linear(channels, latent_channels)
    self.top_channels = top_channels
    self.fuse = nn.Linear(2 * channels, top_channels)
    self.decoder = Decoder(top_channels, decoder_channels, self.subcell ** 3)
    self.register_buffer("centers", token_centers(token_grid), persistent=False)
    self.ray_features = ray_features
    if ray_features:
      self.register_buffer("cell_centers", token_centers(grid_size), persistent=False)
      self.refine = nn.Sequential(nn.Conv3d(1 + _RAY_CHANNELS, 16, 1), nn.SiLU(),
                                  nn.Conv3d(16, 1, 1))

  @property
  def cross_attention(self) -> CrossAttention:
    """``backbone.blocks[0].cross_attn["shape"]``."""
    return self.backbone.blocks[0].cross_attn["shape"]

  @property
  def num_tokens(self) -> int:
    return self.token_grid ** 3

  # --- inputs -------------------------------------------------------------------

  def _anchor_features(self, uv: torch.Tensor) -> torch.Tensor:
    """Gaussian features [..., A] of normalized crop points [..., 2] over the patch grid."""
    return patch_grid_features(uv, self.anchor_grid, self.anchor_grid)

  @staticmethod
  def _fourier(values: torch.Tensor, frequencies: int) -> torch.Tensor:
    scales = math.pi * 2.0 ** torch.arange(frequencies, dtype=values.dtype,
                                           device=values.device)
    angles = values[..., :, None] * scales
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)

  def pixel_channels(self, views: ViewBatch) -> torch.Tensor:
    """[V, 8, S, S] per-pixel inputs: pointmap (3), ray direction (3), mask, known."""
    return pixel_channels(views, self.crop_size)

  def condition_tokens(self, views: ViewBatch) -> torch.Tensor:
    """[V, L, C]: class, registers, then the patches with their positional term."""
    patches = self.patch_embed(self.pixel_channels(views))  # [V, C, h, w]
    num_views = patches.shape[0]
    patches = patches.flatten(2).transpose(1, 2)
    patches = patches + self.patch_mlp(patches)
    count = self.anchor_grid
    steps = (torch.arange(count, dtype=patches.dtype, device=patches.device) + 0.5) / count
    centres = torch.stack(torch.meshgrid(steps * 2 - 1, steps * 2 - 1, indexing="xy"),
                          dim=-1).reshape(-1, 2)
    camera = self.camera_embed(views.world_from_camera[:, :3, 3].to(patches.dtype))
    patches = patches + self.position_embed(self._anchor_features(centres))[None] + camera[:, None]
    prefix = torch.cat([self.cls_token, self.register_tokens])[None].expand(num_views, -1, -1)
    return torch.cat([prefix + camera[:, None], patches], dim=1)

  def query_tokens(self, views: ViewBatch) -> torch.Tensor:
    """[V, Q, C]: 3D embedding, positional term at the projection, relative depth."""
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
    centre_depth = torch.einsum("vj,vj->v", rotation[:, :, 2], -origin)  # cube centre's z
    relative = depth - centre_depth[:, None]
    content = self.token_embed(self._fourier(self.centers, _POSITION_FREQUENCIES))
    position = self.position_embed(self._anchor_features(uv) * inside[..., None])
    return (content[None] + position
            + self.depth_embed(self._fourier(relative[..., None], _DEPTH_FREQUENCIES)))

  # --- forward ------------------------------------------------------------------

  def features(self, views: ViewBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-view token states [V, Q, C] and attention logits [V, heads, Q, L]."""
    context = self.condition_tokens(views)
    queries = self.query_tokens(views)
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
    hidden = queries + attended
    hidden = hidden + block.mlp(block.norm_mlp(hidden))
    return hidden, logits

  def cell_ray_features(self, views: ViewBatch) -> torch.Tensor:
    """[4, G, G, G] what the views' rays say of each cell (the geometric channels).

    Each cell centre is projected into every crop and compared with the depth
    at its pixel (margin: one cell): ``carved`` (some view sees empty space
    there: its pixel is known and off the object, or the cell lies in front
    of the surface), and the share of views in which it lies on the
    surface, is unknown (its pixel is unknown, or it projects off the crop),
    or lies behind the surface. The same facts space carving uses; the
    network learns what to make of them.
    """
    return self.ray_channels(self.cell_ray_states(views)[None])[0]

  def cell_ray_states(self, views: ViewBatch) -> torch.Tensor:
    """[V, G^3] uint8 what each view's ray says of each cell, one view at a time:
    ``RAY_FREE``, ``RAY_SURFACE``, ``RAY_UNKNOWN`` or ``RAY_BEHIND`` (see
    :meth:`cell_ray_features`, which pools them over the views)."""
    return cell_ray_states(views, self.cell_centers, self.crop_size, self.grid_size)

  def ray_channels(self, states: torch.Tensor) -> torch.Tensor:
    """[P, 4, G, G, G] the ray channels of P view sets from their states [P, V, G^3]
    (:meth:`cell_ray_states`): carved by some view, and the shares of the views in
    which each cell is on the surface, unknown, or behind the surface."""
    pairs = states.shape[0]
    channels = torch.stack([(states == RAY_FREE).any(dim=1).float(),
                            (states == RAY_SURFACE).float().mean(dim=1),
                            (states == RAY_UNKNOWN).float().mean(dim=1),
                            (states == RAY_BEHIND).float().mean(dim=1)], dim=1)
    return channels.reshape((pairs, _RAY_CHANNELS) + (self.grid_size,) * 3)

  def decode(self, hidden: torch.Tensor, views: ViewBatch | None = None) -> torch.Tensor:
    """[G, G, G] occupancy logits from per-view token states [V, Q, C] (mean and max fused),
    refined with the views' ray features (:meth:`cell_ray_features`) when the model has them."""
    if self.ray_features and views is None:
      raise ValueError("this generator refines with the views' ray features: pass views")
    states = self.cell_ray_states(views)[None] if self.ray_features else None
    return self.decode_batch(hidden[None], states)[0]

  def decode_batch(self, hidden: torch.Tensor, ray_states: torch.Tensor | None) -> torch.Tensor:
    """[P, G, G, G] occupancy logits of P view sets from their token states [P, V, Q, C]
    and, for a model with ray features, their ray states [P, V, G^3]."""
    pairs = hidden.shape[0]
    fused = self.fuse(torch.cat([hidden.mean(dim=1), hidden.amax(dim=1)], dim=-1))
    t, s = self.token_grid, self.subcell
    grid = fused.transpose(1, 2).reshape(pairs, self.top_channels, t, t, t)
    cells = self._convolve(self.decoder, grid)  # [P, s^3, T, T, T], sub-cells (a, b, c)
    cells = cells.reshape(pairs, s, s, s, t, t, t).permute(0, 4, 1, 5, 2, 6, 3)
    logits = cells.reshape(pairs, self.grid_size, self.grid_size, self.grid_size)
    if not self.ray_features:
      return logits
    stacked = torch.cat([logits[:, None], self.ray_channels(ray_states)], dim=1)
    return logits + self._convolve(self.refine, stacked)[:, 0]

  def _convolve(self, module: nn.Module, inputs: torch.Tensor) -> torch.Tensor:
    """``module`` (3D convolutions) on [P, ...] inputs, one view set at a time when
    ``batch_invariant``: CPU convolutions pick their algorithm by batch size, so a
    batched call would round a pair's logits differently with other pairs beside it."""
    if not self.batch_invariant or inputs.shape[0] == 1:
      return module(inputs)
    return torch.cat([module(item[None]) for item in inputs])

  def occupancy_logits(self, views: ViewBatch) -> torch.Tensor:
    """[G, G, G] occupancy logits (training uses this; it keeps the graph)."""
    hidden, _ = self.features(views)
    return self.decode(hidden, views)

  def forward(self, views: ViewBatch) -> GeneratorOutput:
    """Runs the generator on V views (see :class:`bridges.GeneratorOutput`).

    With evidence (not ``return_logits``) this is :meth:`decode_views` of
    :meth:`encode_views`, so that the batched loop and a call on the views
    give the same bits.
    """
    if not self.return_logits:
      encoded = self.encode_views(views)
      output = self.decode_views({name: value[None] for name, value in encoded.items()})
      with torch.no_grad():
        features = self.to_latent(encoded["hidden"])
      return GeneratorOutput(token_features=features, occupancy_logits=output.occupancy_logits[0],
                             evidence=output.evidence[0])
    with torch.no_grad():
      hidden, logits = self.features(views)
      occupancy = self.decode(hidden, views)
      features = self.to_latent(hidden)
      patch_end = logits.shape[-1]
      if self.return_logits:
        return GeneratorOutput(token_features=features, occupancy_logits=occupancy,
                               attention_logits=logits, patch_start=self.patch_start,
                               patch_end=patch_end)
      evidence = mass_relative_evidence(logits, patch_start=self.patch_start,
                                        patch_end=patch_end, kappa=self.kappa)
    return GeneratorOutput(token_features=features, occupancy_logits=occupancy,
                           evidence=evidence)

  # --- per-view work, once (bridges.CachingGenerator) -----------------------------

  @torch.no_grad()
  def encode_views(self, views: ViewBatch) -> dict[str, torch.Tensor]:
    """What the generator computes of each view alone, for V independent views.

    Returns:
      ``hidden`` [V, Q, C] token states after the attention block, ``mass``
      and ``confidence`` [V, Q] the attention statistics of Stream3D's
      evidence (averaged over heads), and with ray features ``rays`` [V, G^3]
      uint8 (:meth:`cell_ray_states`).
    """
    if self.batch_invariant and views.num_views > 1:
      # One view at a time: the matmuls of a batch of views round by its size.
      parts = [self.encode_views(_view(views, v)) for v in range(views.num_views)]
      return {name: torch.cat([part[name] for part in parts]) for name in parts[0]}
    hidden, logits = self.features(views)
    mass, confidence = patch_attention_statistics(logits, patch_start=self.patch_start,
                                                  patch_end=logits.shape[-1])
    encoded = dict(hidden=hidden, mass=mass.to(torch.float32),
                   confidence=confidence.to(torch.float32))
    if self.ray_features:
      encoded["rays"] = self.cell_ray_states(views)
    return encoded

  @torch.no_grad()
  def decode_views(self, encoded: dict[str, torch.Tensor]) -> BatchOutput:
    """The outputs of P view sets from their stacked :meth:`encode_views` entries
    ([P, V, ...]): the same numbers as :meth:`forward` on each set's views, up to the
    float rounding of batched matmuls and convolutions."""
    occupancy = self.decode_batch(encoded["hidden"], encoded.get("rays"))
    evidence = evidence_from_statistics(encoded["mass"], encoded["confidence"],
                                        kappa=self.kappa)
    return BatchOutput(evidence=evidence, occupancy_logits=occupancy)


# --- weights ----------------------------------------------------------------------


def state_checksum(state: dict) -> str:
  """SHA-256 of a state dict's tensors (names, dtypes, shapes, bytes), in name order."""
  digest = hashlib.sha256()
  for name in sorted(state):
    tensor = state[name].detach().cpu().contiguous()
    digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
    digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
  return digest.hexdigest()


def save_weights(model: LearnedGenerator, path, manifest: dict) -> dict:
  """Writes fp16 weights to ``path`` (``.pt``) and the manifest beside it (``.json``).

  The manifest gets ``config`` (the constructor arguments) and ``checksum``
  (:func:`state_checksum` of the fp16 state). Both files are written whole
  or not at all (a temporary file, then a rename).

  Returns:
    The manifest written.
  """
  path = Path(path)
  state = {name: value.detach().to(torch.float16) for name, value in model.state_dict().items()}
  manifest = dict(manifest, architecture=model.architecture, config=model.config,
                  checksum=state_checksum(state),
                  dtype="float16", parameters=sum(v.numel() for v in state.values()))
  buffer = io.BytesIO()
  torch.save(state, buffer)
  path.parent.mkdir(parents=True, exist_ok=True)
  for target, data in ((path, buffer.getvalue()),
                       (path.with_suffix(".json"),
                        (json.dumps(manifest, indent=1) + "\n").encode())):
    temporary = target.with_name(target.name + ".partial")
    temporary.write_bytes(data)
    temporary.replace(target)
  return manifest


def architectures() -> dict:
  """The trained networks by the manifest's ``architecture`` name."""
  from bridges.grounded import GroundedGenerator  # pylint: disable=import-outside-toplevel

  return {LearnedGenerator.architecture: LearnedGenerator,
          GroundedGenerator.architecture: GroundedGenerator}


def load_generator(name_or_path=DEFAULT_WEIGHTS, *, return_logits: bool = False,
                   verify: bool = True, architecture: str | None = None) -> nn.Module:
  """The trained generator from shipped weights (by name) or a ``.pt`` path.

  Args:
    name_or_path: a name under ``bridges/weights/`` (default
      ``"learned-small"``) or the path of a ``.pt`` written by
      :func:`save_weights` (its ``.json`` manifest beside it).
    return_logits: the generator returns attention logits, not evidence.
    verify: check the weights against the manifest's checksum.
    architecture: the network the caller expects (``"learned-small"``,
      ``"learned-grounded"``); None takes the manifest's. A manifest without
      the field is ``"learned-small"``.

  Returns:
    The network of the manifest's architecture (:class:`LearnedGenerator`,
    :class:`bridges.grounded.GroundedGenerator`) in eval mode, float32 on
    the CPU, with the manifest as ``.manifest``.

  Raises:
    ValueError: for a missing, truncated or unreadable file, a checksum
      mismatch, an unknown architecture, an architecture other than the one
      asked for, or weights that do not fit the architecture's network,
      naming the file and what differs.
  """
  path = Path(name_or_path)
  if path.suffix != ".pt":
    path = WEIGHTS_DIR / f"{name_or_path}.pt"
  manifest_path = path.with_suffix(".json")
  if not path.is_file() or not manifest_path.is_file():
    raise ValueError(f"no generator weights {str(path)!r} with a manifest beside them")
  restore = (f"restore it from the repository (git checkout -- {path.name} "
             f"{manifest_path.name}) or retrain it (python -m matisse_jax.app.training)")
  try:
    manifest = json.loads(manifest_path.read_text())
  except (OSError, ValueError) as error:
    raise ValueError(f"{manifest_path}: the manifest cannot be read ({error}); "
                     f"{restore}") from None
  try:
    state = torch.load(path, map_location="cpu", weights_only=True)
  except Exception as error:  # torch raises RuntimeError, EOFError, UnpicklingError, ...
    reason = str(error).splitlines()[0] if str(error) else type(error).__name__
    raise ValueError(f"{path}: the weights file is truncated or unreadable ({reason}); "
                     f"{restore}") from None
  if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
    raise ValueError(f"{path}: not a state dict of tensors; {restore}")
  if verify and state_checksum(state) != manifest.get("checksum"):
    raise ValueError(f"{path}: the weights do not match the manifest's checksum; {restore}")
  recorded = manifest.get("architecture", ARCHITECTURE)
  networks = architectures()
  if recorded not in networks:
    raise ValueError(f"{manifest_path}: unknown architecture {recorded!r} (known: "
                     f"{', '.join(sorted(networks))})")
  if architecture is not None and architecture != recorded:
    raise ValueError(f"{path}: these are {recorded!r} weights, not {architecture!r}")
  network = networks[recorded]
  try:
    model = network(**manifest["config"], return_logits=return_logits)
  except (KeyError, TypeError) as error:
    raise ValueError(f"{manifest_path}: its config does not fit the {recorded!r} network "
                     f"({error})") from None
  expected = set(model.state_dict())
  if set(state) != expected:
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    raise ValueError(f"{path}: the weights do not fit the {recorded!r} network (missing "
                     f"{missing[:4]}, unexpected {unexpected[:4]}); are they another "
                     f"architecture's?")
  try:
    model.load_state_dict({name: value.to(torch.float32) for name, value in state.items()})
  except RuntimeError as error:
    reason = str(error).splitlines()[-1].strip()
    raise ValueError(f"{path}: the weights do not fit the {recorded!r} network "
                     f"({reason})") from None
  model.manifest = manifest
  return model.eval()
