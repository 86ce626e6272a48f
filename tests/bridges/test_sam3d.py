"""The SAM3D adapter on miniature networks with SAM3D's sparse-structure module layout.

The real SAM 3D Objects package and weights are not available here. The
miniature below copies the attribute layout the adapter relies on
(``...backbone.blocks[i].cross_attn["shape"]`` with ``to_q``/``to_kv``,
``num_heads``, optional per-head QK RMS norm, called as ``module(x,
context)``), computes its attention with a fused kernel like SAM3D does, and
runs a conditional then an unconditional pass per step like classifier-free
guidance.
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from torch import nn  # noqa: E402
from torch.nn import functional as F  # noqa: E402

import bridges  # noqa: E402
from bridges import sam3d  # noqa: E402


pytestmark = pytest.mark.usefixtures("one_torch_thread")


class MultiHeadRMSNorm(nn.Module):

  def __init__(self, dim, heads):
    super().__init__()
    self.scale = dim ** 0.5
    self.gamma = nn.Parameter(torch.rand(heads, dim) + 0.5)

  def forward(self, x):
    return F.normalize(x, dim=-1) * self.gamma * self.scale


class MiniCrossAttention(nn.Module):
  """Records the q and k of every call (the direct recomputation's inputs)."""

  def __init__(self, channels, num_heads, ctx_channels, qk_rms_norm=False):
    super().__init__()
    self.num_heads = num_heads
    self.head_dim = channels // num_heads
    self.qk_rms_norm = qk_rms_norm
    self.to_q = nn.Linear(channels, channels)
    self.to_kv = nn.Linear(ctx_channels, 2 * channels)
    self.to_out = nn.Linear(channels, channels)
    if qk_rms_norm:
      self.q_rms_norm = MultiHeadRMSNorm(self.head_dim, num_heads)
      self.k_rms_norm = MultiHeadRMSNorm(self.head_dim, num_heads)
    self.calls = []

  def forward(self, x, context):
    batch, length, channels = x.shape
    q = self.to_q(x).reshape(batch, length, self.num_heads, -1)
    kv = self.to_kv(context).reshape(batch, context.shape[1], 2, self.num_heads, -1)
    k, v = kv.unbind(dim=2)
    if self.qk_rms_norm:
      q = self.q_rms_norm(q)
      k = self.k_rms_norm(k)
    self.calls.append((q.detach().clone(), k.detach().clone()))
    h = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
    return self.to_out(h.transpose(1, 2).reshape(batch, length, channels))


class MiniBlock(nn.Module):

  def __init__(self, channels, ctx_channels, num_heads, qk_rms_norm):
    super().__init__()
    self.self_attn = nn.Linear(channels, channels)
    self.cross_attn = nn.ModuleDict({
        name: MiniCrossAttention(channels, num_heads, ctx_channels, qk_rms_norm)
        for name in ("shape", "6drotation_normalized")})

  def forward(self, h, context):
    return {name: x + self.cross_attn[name](self.self_attn(x), context)
            for name, x in h.items()}


class MiniBackbone(nn.Module):

  def __init__(self, num_blocks=10, channels=16, ctx_channels=12, num_heads=4,
               qk_rms_norm=False):
    super().__init__()
    self.blocks = nn.ModuleList(
        [MiniBlock(channels, ctx_channels, num_heads, qk_rms_norm) for _ in range(num_blocks)])

  def forward(self, h, context):
    for block in self.blocks:
      h = block(h, context)
    return h


class MiniSSGenerator(nn.Module):
  """``generator.reverse_fn.backbone`` like SAM3D's SS generator; CFG in two calls."""

  def __init__(self, **kwargs):
    super().__init__()
    self.reverse_fn = nn.Module()
    self.reverse_fn.backbone = MiniBackbone(**kwargs)

  def warmup(self, noise, condition):
    latents = {"shape": noise, "6drotation_normalized": noise[:, :1]}
    conditional = self.reverse_fn.backbone(latents, condition)
    unconditional = self.reverse_fn.backbone(latents, torch.zeros_like(condition))
    return conditional, unconditional


NUM_TOKENS, NUM_CONDITION, PATCH_START = 27, 11, 3


def make(seed=0, **kwargs):
  torch.manual_seed(seed)
  model = MiniSSGenerator(**kwargs)
  conditions = torch.randn(3, 1, NUM_CONDITION, 12)
  noise = bridges.fixed_noise((1, NUM_TOKENS, 16), seed=1)
  return model, conditions, noise


def direct_logits(module, call):
  q, k = module.calls[call]
  return torch.einsum("bqhd,blhd->bhql", q, k) / module.head_dim ** 0.5


def test_finds_the_shape_cross_attention_under_a_backbone():
  model, _, _ = make()
  module = bridges.find_cross_attention(model)
  assert module is model.reverse_fn.backbone.blocks[9].cross_attn["shape"]
  assert bridges.find_cross_attention(model.reverse_fn.backbone, block=2, latent=(
      "6drotation_normalized")) is model.reverse_fn.backbone.blocks[2].cross_attn[
          "6drotation_normalized"]


@pytest.mark.parametrize("kwargs, message", [
    (dict(block=10), "block"), (dict(latent="pose"), "latent"), (dict(block="9"), "block")])
def test_missing_modules_are_named(kwargs, message):
  model, _, _ = make()
  with pytest.raises(ValueError, match=message):
    bridges.find_cross_attention(model, **kwargs)
  with pytest.raises(ValueError, match="backbone"):
    bridges.find_cross_attention(nn.Linear(2, 2))


@pytest.mark.parametrize("qk_rms_norm", [False, True])
@pytest.mark.parametrize("call_index", [0, 1])
def test_hook_logits_equal_a_direct_recomputation(qk_rms_norm, call_index):
  model, conditions, noise = make(qk_rms_norm=qk_rms_norm)
  module = bridges.find_cross_attention(model)
  per_view = []

  def warmup(view):
    module.calls.clear()
    model.warmup(noise, conditions[view])
    per_view.append(direct_logits(module, call_index))

  result = bridges.attention_evidence(model, warmup, 3, patch_start=PATCH_START,
                                      patch_end=NUM_CONDITION, call_index=call_index,
                                      keep_logits=True, query_chunk=10)
  assert len(result.logits) == 3
  for captured, direct in zip(result.logits, per_view):
    assert captured.shape == (1, 4, NUM_TOKENS, NUM_CONDITION)
    torch.testing.assert_close(captured, direct, rtol=1e-5, atol=1e-5)
  stacked = torch.stack(per_view)  # [V, B, H, Q, L]
  expected = bridges.mass_relative_evidence(stacked, patch_start=PATCH_START,
                                            patch_end=NUM_CONDITION)
  torch.testing.assert_close(result.evidence, expected, rtol=1e-5, atol=1e-6)
  assert result.evidence.shape == result.mass.shape == (3, NUM_TOKENS)
  assert not module._forward_hooks


def test_the_hook_changes_nothing_and_is_removed():
  model, conditions, noise = make()
  module = bridges.find_cross_attention(model)
  before = model.warmup(noise, conditions[0])
  with bridges.CrossAttentionRecorder(module, patch_start=PATCH_START,
                                      patch_end=NUM_CONDITION) as recorder:
    assert len(module._forward_hooks) == 1
    recorder.start_view(0)
    during = model.warmup(noise, conditions[0])
    assert recorder.captured(0)
  assert not module._forward_hooks and not recorder.attached
  for a, b in zip(before, during):
    torch.testing.assert_close(a["shape"], b["shape"], rtol=0, atol=0)


def test_hook_is_removed_when_the_step_raises():
  model, conditions, noise = make()
  module = bridges.find_cross_attention(model)

  def failing(view):
    model.warmup(noise, conditions[view])
    raise RuntimeError("sampler failed")

  with pytest.raises(RuntimeError, match="sampler failed"):
    bridges.attention_evidence(model, failing, 2, patch_start=PATCH_START,
                               patch_end=NUM_CONDITION)
  assert not module._forward_hooks


def test_a_step_that_never_reaches_the_block_is_an_error():
  model, _, _ = make()
  with pytest.raises(ValueError, match="did not call"):
    bridges.attention_evidence(model, lambda view: None, 2, patch_start=PATCH_START,
                               patch_end=NUM_CONDITION)
  assert not bridges.find_cross_attention(model)._forward_hooks


def test_only_the_requested_query_tokens_are_kept():
  model, conditions, noise = make()
  module = bridges.find_cross_attention(model)
  run = lambda view: model.warmup(noise, conditions[view])  # noqa: E731
  full = bridges.attention_evidence(model, run, 2, patch_start=PATCH_START,
                                    patch_end=NUM_CONDITION)
  head = bridges.attention_evidence(model, run, 2, patch_start=PATCH_START,
                                    patch_end=NUM_CONDITION, num_query_tokens=8)
  torch.testing.assert_close(head.mass, full.mass[:, :8])
  torch.testing.assert_close(head.confidence, full.confidence[:, :8])
  # A shape latent merged behind 4 other tokens in one stream.
  middle = bridges.attention_evidence(model, run, 2, patch_start=PATCH_START,
                                      patch_end=NUM_CONDITION, num_query_tokens=8,
                                      query_offset=4, query_chunk=3)
  torch.testing.assert_close(middle.mass, full.mass[:, 4:12])
  with pytest.raises(ValueError, match="exceed"):
    bridges.attention_evidence(model, run, 1, patch_start=PATCH_START, patch_end=NUM_CONDITION,
                               num_query_tokens=8, query_offset=full.mass.shape[1] - 4)
  assert not module._forward_hooks


def test_the_hook_reads_the_reference_generators_own_attention():
  from bridges.scenes import views_on_a_circle
  generator = bridges.ReferenceGenerator(return_logits=True)
  module = bridges.find_cross_attention(generator, block=0)
  with bridges.CrossAttentionRecorder(module, patch_start=generator.patch_start,
                                      patch_end=69, keep_logits=True) as recorder:
    recorder.start_view(0)
    output = generator(views_on_a_circle(3))  # the three views in one batched call
  (recorded,) = recorder.result().logits
  torch.testing.assert_close(recorded, output.attention_logits, rtol=1e-5, atol=1e-5)


def test_fixed_noise_is_deterministic_and_leaves_the_global_rng_alone():
  state = torch.random.get_rng_state()
  a = bridges.fixed_noise((2, 5), seed=3)
  b = bridges.fixed_noise((2, 5), seed=3)
  assert torch.equal(a, b) and not torch.equal(a, bridges.fixed_noise((2, 5), seed=4))
  assert torch.equal(state, torch.random.get_rng_state())


def test_dino_layout_constants():
  assert (sam3d.DINO_PATCH_START, sam3d.DINO_PATCH_END) == (5, 1374)
  assert (sam3d.DEFAULT_BLOCK, sam3d.DEFAULT_LATENT) == (9, "shape")


def test_recorder_arguments_are_checked():
  model, _, _ = make()
  module = bridges.find_cross_attention(model)
  with pytest.raises(ValueError, match="call_index"):
    bridges.CrossAttentionRecorder(module, call_index=-1)
  with pytest.raises(ValueError, match="patch_end"):
    bridges.CrossAttentionRecorder(module, patch_start=5, patch_end=5)
  with pytest.raises(ValueError, match="num_views"):
    bridges.attention_evidence(model, lambda v: None, 0)


def test_logits_recomputation_matches_softmax_attention_output():
  # The recomputed logits reproduce the module's fused attention output.
  model, conditions, noise = make()
  module = bridges.find_cross_attention(model)
  x = torch.randn(1, NUM_TOKENS, 16)
  context = conditions[0]
  logits = bridges.cross_attention_logits(module, x, context)
  kv = module.to_kv(context).reshape(1, NUM_CONDITION, 2, 4, 4)
  v = kv[:, :, 1].transpose(1, 2)
  h = torch.softmax(logits, dim=-1) @ v
  expected = module.to_out(h.transpose(1, 2).reshape(1, NUM_TOKENS, 16))
  with torch.no_grad():
    np.testing.assert_allclose(module(x, context).numpy(), expected.detach().numpy(),
                               rtol=1e-5, atol=1e-5)
