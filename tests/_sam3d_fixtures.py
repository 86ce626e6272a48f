"""Meta's SAM 3D SS-stage classes at small sizes with random weights, and a checkpoint of them.

The models are Meta's own classes (``bridges.sam3d_code``). The one piece
that is not is DINOv2 itself: SAM 3D's ``Dino`` embedder loads it through
``torch.hub`` from facebookresearch/dinov2, which cannot be fetched here, so
:func:`write_dino_hub` writes a local hub repo whose ``dinov2_tiny`` has
DINOv2's ``forward_features`` contract (class token, 4 registers, 14 px
patches, ``x_prenorm``) at width 16. At SAM 3D's 518 px input it gives the
real token layout: 1 + 4 + 37 x 37 = 1374 tokens per group.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import torch

from bridges import sam3d_code

WIDTH = 64  # flow model channels (2 heads of 32)
CONDITION_WIDTH = 16
RESOLUTION = 4  # shape tokens per axis: Q = 64
NUM_BLOCKS = 10  # block 9 exists, as in SAM 3D
DECODER_CHANNELS = [16, 8]  # one upsampling: G = 8

_HUBCONF = '''
import torch


class TinyDinoV2(torch.nn.Module):
  """DINOv2's forward_features contract at a small width (random weights)."""

  def __init__(self, embed_dim=16, patch_size=14, num_register_tokens=4):
    super().__init__()
    self.embed_dim = embed_dim
    self.num_register_tokens = num_register_tokens
    self.patch_embed = torch.nn.Conv2d(3, embed_dim, patch_size, stride=patch_size)
    self.patch_embed.patch_size = (patch_size, patch_size)
    self.cls_token = torch.nn.Parameter(torch.randn(1, 1, embed_dim))
    self.register_tokens = torch.nn.Parameter(torch.randn(1, num_register_tokens, embed_dim))
    self.block = torch.nn.TransformerEncoderLayer(embed_dim, 2, 2 * embed_dim,
                                                  batch_first=True)
    self.norm = torch.nn.LayerNorm(embed_dim)

  def forward_features(self, x):
    patches = self.patch_embed(x).flatten(2).transpose(1, 2)
    batch = x.shape[0]
    tokens = torch.cat([self.cls_token.expand(batch, -1, -1),
                        self.register_tokens.expand(batch, -1, -1), patches], dim=1)
    tokens = self.block(tokens)
    normed = self.norm(tokens)
    r = self.num_register_tokens
    return {"x_norm_clstoken": normed[:, 0], "x_norm_regtokens": normed[:, 1:r + 1],
            "x_norm_patchtokens": normed[:, r + 1:], "x_prenorm": tokens, "masks": None}


def dinov2_tiny(**kwargs):
  return TinyDinoV2(**kwargs)
'''


def write_dino_hub(directory: Path) -> Path:
  """Writes the local torch.hub repo of ``dinov2_tiny``; returns its directory."""
  directory.mkdir(parents=True, exist_ok=True)
  (directory / "hubconf.py").write_text(_HUBCONF)
  return directory


def condition_embedder(hub: Path, *, prenorm_features: bool = True,
                       input_size: int = 518) -> torch.nn.Module:
  """SAM 3D's ``EmbedderFuser`` over two ``Dino`` embedders: image groups and mask groups.

  At SAM 3D's ``input_size`` of 518 every group has 1 + 4 + 37 x 37 tokens
  with ``prenorm_features`` (1 + 37 x 37 without); the flow-model tests use
  56 px (4 x 4 patches) to keep the cross-attention small.
  """
  code = sam3d_code.import_all()

  def dino():
    return code.Dino(input_size=input_size, repo_or_dir=str(hub), dino_model="dinov2_tiny",
                     source="local", prenorm_features=prenorm_features)

  return code.EmbedderFuser(
      embedder_list=[(dino(), [("image", "cropped"), ("rgb_image", "full")]),
                     (dino(), [("mask", "cropped"), ("rgb_image_mask", "full")])],
      use_pos_embedding="learned", projection_net_hidden_dim_multiplier=2.0).eval()


def flow_model(*, qk_rms_norm_cross: bool, use_fp16: bool = False,
               force_zeros_cond: bool = True) -> torch.nn.Module:
  """``ShortCut(ClassifierFreeGuidance(SparseStructureFlowTdfyWrapper))`` with 10 blocks."""
  code = sam3d_code.import_all()
  latent_module = code.Latent
  rotation = sam3d_code.import_module("model.backbone.tdfy_dit.models.mm_latent")
  backbone = code.SparseStructureFlowTdfyWrapper(
      latent_mapping={
          "shape": latent_module(8, WIDTH, code.ShapePositionEmbedder(WIDTH, RESOLUTION, 1)),
          "6drotation_normalized": latent_module(
              6, WIDTH, rotation.LearntPositionEmbedder(WIDTH, 1)),
      },
      in_channels=8, model_channels=WIDTH, cond_channels=CONDITION_WIDTH, out_channels=8,
      num_blocks=NUM_BLOCKS, num_head_channels=32, qk_rms_norm=True,
      qk_rms_norm_cross=qk_rms_norm_cross, is_shortcut_model=True, use_fp16=use_fp16,
      force_zeros_cond=force_zeros_cond)
  guidance = code.ClassifierFreeGuidance(backbone, strength=7.0, interval=[0, 500],
                                         unconditional_handling="add_flag")
  return code.ShortCut(reverse_fn=guidance, inference_steps=2, rescale_t=3,
                       no_shortcut=True).eval()


def decoder() -> torch.nn.Module:
  code = sam3d_code.import_all()
  return code.SparseStructureDecoderTdfyWrapper(
      out_channels=1, latent_channels=8, num_res_blocks=1, channels=DECODER_CHANNELS,
      num_res_blocks_middle=1).eval()


_VENDOR = "sam3d_objects.model.backbone"


SMALL_INPUT = 56  # DINO input of the flow-model tests: 4 x 4 patches, 21 tokens per group


def _generator_config(hub: Path) -> str:
  return textwrap.dedent(f"""\
      module:
        generator:
          backbone:
            _target_: {_VENDOR}.generator.shortcut.model.ShortCut
            inference_steps: 2
            rescale_t: 3
            no_shortcut: true
            reverse_fn:
              _target_: {_VENDOR}.generator.classifier_free_guidance.ClassifierFreeGuidance
              strength: 7.0
              interval: [0, 500]
              backbone:
                _target_: {_VENDOR}.tdfy_dit.models.mot_sparse_structure_flow.SparseStructureFlowTdfyWrapper
                in_channels: 8
                model_channels: {WIDTH}
                cond_channels: {CONDITION_WIDTH}
                out_channels: 8
                num_blocks: {NUM_BLOCKS}
                num_head_channels: 32
                qk_rms_norm: true
                qk_rms_norm_cross: true
                is_shortcut_model: true
                force_zeros_cond: true
                latent_mapping:
                  shape:
                    _target_: {_VENDOR}.tdfy_dit.models.mm_latent.Latent
                    in_channels: 8
                    model_channels: {WIDTH}
                    pos_embedder:
                      _target_: {_VENDOR}.tdfy_dit.models.mm_latent.ShapePositionEmbedder
                      model_channels: {WIDTH}
                      resolution: {RESOLUTION}
                      patch_size: 1
                  6drotation_normalized:
                    _target_: {_VENDOR}.tdfy_dit.models.mm_latent.Latent
                    in_channels: 6
                    model_channels: {WIDTH}
                    pos_embedder:
                      _target_: {_VENDOR}.tdfy_dit.models.mm_latent.LearntPositionEmbedder
                      model_channels: {WIDTH}
                      token_len: 1
        condition_embedder:
          backbone:
            _target_: {_VENDOR}.dit.embedder.embedder_fuser.EmbedderFuser
            use_pos_embedding: learned
            projection_net_hidden_dim_multiplier: 2.0
            embedder_list:
              - - _target_: {_VENDOR}.dit.embedder.dino.Dino
                  input_size: {SMALL_INPUT}
                  repo_or_dir: {hub}
                  dino_model: dinov2_tiny
                  source: local
                  prenorm_features: true
                - [[image, cropped], [rgb_image, full]]
              - - _target_: {_VENDOR}.dit.embedder.dino.Dino
                  input_size: {SMALL_INPUT}
                  repo_or_dir: {hub}
                  dino_model: dinov2_tiny
                  source: local
                  prenorm_features: true
                - [[mask, cropped], [rgb_image_mask, full]]
      """)


def _decoder_config() -> str:
  return textwrap.dedent(f"""\
      _target_: {_VENDOR}.tdfy_dit.models.sparse_structure_vae.SparseStructureDecoderTdfyWrapper
      out_channels: 1
      latent_channels: 8
      num_res_blocks: 1
      channels: {DECODER_CHANNELS}
      num_res_blocks_middle: 1
      pretrained_ckpt_path: unused.ckpt
      """)


def write_checkpoint(directory: Path, *, seed: int = 0) -> dict[str, dict]:
  """A SAM 3D-layout checkpoint directory of random weights (``pipeline.yaml`` + files).

  The weights are saved the way SAM 3D's release stores them: the generator
  and its condition embedder in one Lightning-style ``state_dict`` under
  ``_base_models.generator.`` and ``_base_models.condition_embedder.``, the
  decoder as a plain state dict.

  Returns:
    The saved state dicts, ``{"generator", "condition_embedder", "decoder"}``.
  """
  directory.mkdir(parents=True, exist_ok=True)
  hub = write_dino_hub(directory / "dinov2_hub")
  (directory / "ss_generator.yaml").write_text(_generator_config(hub))
  (directory / "ss_decoder.yaml").write_text(_decoder_config())
  (directory / "pipeline.yaml").write_text(textwrap.dedent("""\
      _target_: sam3d_objects.pipeline.inference_pipeline_pointmap.InferencePipelinePointMap
      ss_generator_config_path: ss_generator.yaml
      ss_generator_ckpt_path: ss_generator.ckpt
      ss_decoder_config_path: ss_decoder.yaml
      ss_decoder_ckpt_path: ss_decoder.ckpt
      dtype: float32
      ss_inference_steps: 2
      ss_rescale_t: 3
      ss_cfg_strength: 7
      ss_cfg_interval: [0, 500]
      """))
  with torch.random.fork_rng():
    torch.manual_seed(seed)
    generator = flow_model(qk_rms_norm_cross=True)
    embedder = condition_embedder(hub, input_size=SMALL_INPUT)
    ss_decoder = decoder()
  states = {"generator": generator.state_dict(), "condition_embedder": embedder.state_dict(),
            "decoder": ss_decoder.state_dict()}
  combined = {f"_base_models.generator.{k}": v for k, v in states["generator"].items()}
  combined.update({f"_base_models.condition_embedder.{k}": v
                   for k, v in states["condition_embedder"].items()})
  torch.save({"state_dict": combined}, directory / "ss_generator.ckpt")
  torch.save(states["decoder"], directory / "ss_decoder.ckpt")
  return states
