"""The grounded generator (issue 26): layout, hook, caching, weights, training, metrics."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import bridges  # noqa: E402
from hypothesis import given, settings, strategies as st  # noqa: E402

from bridges.grounded import (GroundedGenerator, grounding_loss, load_grounded,  # noqa: E402
                              token_patch_counts, token_subcell_targets)
from bridges.learned import RAY_SURFACE, save_weights  # noqa: E402
from bridges.scenes import ball_depth_views  # noqa: E402
from benchmarks._evidence_metrics import auc, surface_tokens  # noqa: E402
from matisse_jax.app import training  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = dict(training.TINY_MODEL, token_grid=8, grid_size=32, position_frequencies=3)


@pytest.fixture(scope="module")
def tiny():
  torch.manual_seed(0)
  return GroundedGenerator(**TINY).eval()


def test_it_returns_the_protocol_shapes_and_keeps_sam3d_layout(tiny):
  views = ball_depth_views(3)
  output = tiny(views)
  bridges.check_generator_output(output, num_views=3, token_grid=8, grid_size=32)
  assert output.occupancy_logits.shape == (32, 32, 32)
  assert output.evidence.shape == (3, 512) and bool((output.evidence >= 0).all())
  module = bridges.find_cross_attention(tiny, block=0)
  assert module is tiny.backbone.blocks[0].cross_attn["shape"]
  assert module.qk_rms_norm and hasattr(module, "q_rms_norm") and hasattr(module, "k_rms_norm")


def test_the_hook_reproduces_the_logits_and_the_evidence(tiny):
  views = ball_depth_views(2)
  module = bridges.find_cross_attention(tiny, block=0)
  with torch.no_grad():  # a non-unit gain, so the test sees it
    module.q_rms_norm.gain.mul_(1.7)
  try:
    with bridges.CrossAttentionRecorder(module, patch_start=tiny.patch_start,
                                        patch_end=tiny.patch_start + 64,
                                        keep_logits=True) as recorder:
      recorder.start_view(0)
      output = tiny(views)
    raw = GroundedGenerator(**TINY, return_logits=True)
    raw.load_state_dict(tiny.state_dict())
    logits = raw.eval()(views).attention_logits  # [V, heads, Q, L]
    torch.testing.assert_close(recorder.result().logits[0], logits, rtol=1e-5, atol=1e-5)
    expected = bridges.mass_relative_evidence(logits, patch_start=5, patch_end=69)
    torch.testing.assert_close(output.evidence, expected)
    # Bounded: |logit| <= sqrt(d) * max gain_q * max gain_k.
    bound = module.head_dim ** 0.5 * module.q_rms_norm.gain.abs().max() * (
        module.k_rms_norm.gain.abs().max())
    assert float(logits.abs().max()) <= float(bound.detach()) + 1e-4
  finally:
    with torch.no_grad():
      module.q_rms_norm.gain.div_(1.7)


@pytest.mark.parametrize("fusion", ["evidence", "mean-max"])
def test_decoding_stacked_encodings_equals_the_forward_of_each_set(fusion):
  torch.manual_seed(1)
  model = GroundedGenerator(**TINY, fusion=fusion).eval()
  views = ball_depth_views(4)
  encoded = model.encode_views(views)
  sets = [[0, 1, 2], [3, 1, 0]]
  stacked = {name: torch.stack([value[s] for s in sets]) for name, value in encoded.items()}
  batch = model.decode_views(stacked)
  assert batch.evidence.shape == (2, 3, 512) and batch.occupancy_logits.shape == (2, 32, 32, 32)
  for row, chosen in enumerate(sets):
    alone = model(ball_depth_views(4).__class__(**{
        name: (value[chosen] if isinstance(value, torch.Tensor) else value)
        for name, value in vars(views).items()}))
    torch.testing.assert_close(batch.evidence[row], alone.evidence, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(batch.occupancy_logits[row], alone.occupancy_logits,
                               rtol=1e-4, atol=1e-4)


def test_the_queries_do_not_depend_on_the_view(tiny):
  # Only the keys see the views: permuting the views permutes the logits.
  with torch.no_grad():
    _, _, logits = tiny.attend(ball_depth_views(2))
    _, _, again = tiny.attend(ball_depth_views(2).__class__(**{
        name: (value.flip(0) if isinstance(value, torch.Tensor) else value)
        for name, value in vars(ball_depth_views(2)).items()}))
  torch.testing.assert_close(logits.flip(0), again)


def test_weights_load_by_architecture_and_refuse_the_wrong_one(tmp_path, tiny):
  path = tmp_path / "g.pt"
  manifest = save_weights(tiny, path, {"name": "g"})
  assert manifest["architecture"] == "learned-grounded"
  loaded = bridges.load_generator(path)
  assert isinstance(loaded, GroundedGenerator)
  for name, value in tiny.state_dict().items():  # fp16 on disk
    torch.testing.assert_close(loaded.state_dict()[name], value.half().float(), rtol=0, atol=0)
  assert isinstance(load_grounded(path), GroundedGenerator)
  with pytest.raises(ValueError, match=r"g\.pt.*'learned-grounded' weights, not 'learned-small'"):
    bridges.load_generator(path, architecture="learned-small")
  with pytest.raises(ValueError, match="'learned-small' weights, not 'learned-grounded'"):
    load_grounded("learned-small")
  # A manifest that claims the other architecture: the weights do not fit, and it says so.
  data = json.loads(path.with_suffix(".json").read_text())
  data["architecture"] = "learned-small"
  data["config"] = training.TINY_MODEL
  path.with_suffix(".json").write_text(json.dumps(data))
  with pytest.raises(ValueError, match=r"g\.pt: the weights do not fit the 'learned-small'"):
    bridges.load_generator(path)
  data["architecture"] = "no-such-network"
  path.with_suffix(".json").write_text(json.dumps(data))
  with pytest.raises(ValueError, match="unknown architecture 'no-such-network'"):
    bridges.load_generator(path)


def test_the_auxiliary_targets_are_the_sub_cells_each_view_observed():
  states = torch.zeros(2, 8 ** 3, dtype=torch.uint8)
  grid = states.reshape(2, 8, 8, 8)
  grid[0, 5, 2, 7] = RAY_SURFACE  # token (2, 1, 3), sub-cell (1, 0, 1) at 4 tokens a side
  target = token_subcell_targets(states, token_grid=4)
  assert target.shape == (2, 64, 8)
  assert target.sum() == 1 and target[0, (2 * 4 + 1) * 4 + 3, (1 * 2 + 0) * 2 + 1] == 1


def _brute_force_patch_counts(pixels, token_grid, patch_size):
  views, _, size, _ = pixels.shape
  side = size // patch_size
  counts = np.zeros((views, token_grid ** 3, side * side))
  for v in range(views):
    for row in range(size):
      for col in range(size):
        if pixels[v, 6, row, col] <= 0.5:
          continue
        cell = [int(np.floor((pixels[v, axis, row, col] + 0.5) * token_grid))
                for axis in range(3)]
        if all(0 <= c < token_grid for c in cell):
          token = (cell[0] * token_grid + cell[1]) * token_grid + cell[2]
          counts[v, token, (row // patch_size) * side + col // patch_size] += 1
  return counts


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2 ** 16))
def test_the_grounding_targets_count_each_patchs_surface_points_per_token(seed):
  rng = np.random.default_rng(seed)
  pixels = np.zeros((2, 8, 8, 8), np.float32)
  pixels[:, :3] = rng.uniform(-0.7, 0.7, size=(2, 3, 8, 8))
  pixels[:, 6] = rng.random((2, 8, 8)) < 0.6
  counts = token_patch_counts(torch.from_numpy(pixels), token_grid=3, patch_size=4)
  np.testing.assert_array_equal(counts.numpy(), _brute_force_patch_counts(pixels, 3, 4))


def _reference_grounding_loss(logits, counts, start, flat_share):
  p = np.exp(logits - logits.max(-1, keepdims=True))
  log_p = np.log(p / p.sum(-1, keepdims=True)).mean(axis=1)  # [V, Q, L]
  per_view = []
  for v in range(logits.shape[0]):
    seen, unseen = [], []
    for q in range(logits.shape[2]):
      total = counts[v, q].sum()
      if total > 0:
        seen.append(-(counts[v, q] / total * log_p[v, q, start:]).sum())
      else:
        unseen.append(-((1 - flat_share) * log_p[v, q, :start].mean()
                        + flat_share * log_p[v, q, start:].mean()))
    per_view.append((np.mean(seen) if seen else 0.0) + (np.mean(unseen) if unseen else 0.0))
  return np.mean(per_view)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2 ** 16))
def test_the_grounding_loss_matches_a_reference_and_is_least_at_its_target(seed):
  rng = np.random.default_rng(seed)
  views, heads, tokens, start, patches = 2, 3, 5, 2, 4
  logits = rng.normal(size=(views, heads, tokens, start + patches)) * 2
  counts = rng.integers(0, 3, size=(views, tokens, patches)) * (rng.random((views, tokens, 1)) < 0.5)
  loss = grounding_loss(torch.from_numpy(logits), torch.from_numpy(counts).double(), start)
  np.testing.assert_allclose(float(loss), _reference_grounding_loss(logits, counts, start, 0.2),
                             rtol=1e-10)
  # Gibbs: logits whose softmax is the target give a smaller cross-entropy.
  total = counts.sum(-1, keepdims=True)
  unseen = np.concatenate([np.full((views, tokens, start), 0.8 / start),
                           np.full((views, tokens, patches), 0.2 / patches)], axis=-1)
  seen = np.concatenate([np.full((views, tokens, start), 1e-9),
                         counts / np.maximum(total, 1) + 1e-9], axis=-1)
  target = np.where(total > 0, seen, unseen)
  best = np.repeat(np.log(target)[:, None], heads, axis=1)
  assert float(grounding_loss(torch.from_numpy(best), torch.from_numpy(counts).double(),
                              start)) <= float(loss) + 1e-9


def test_the_training_command_trains_it_and_records_the_architecture(tmp_path):
  out = tmp_path / "tiny-grounded.pt"
  assert training.main(["--architecture", "learned-grounded", "--tiny", "--shapes", "2",
                        "--ycb-poses", "0", "--views", "2", "--steps", "2", "--batch", "1",
                        "--validation", "0", "--cache", "", "--workers", "1",
                        "--attention-lr-scale", "0.1", "--grounding-weight", "1",
                        "--work", str(tmp_path / "work"), "--out", str(out),
                        "--no-progress"]) == 0
  manifest = json.loads(out.with_suffix(".json").read_text())
  assert manifest["architecture"] == "learned-grounded"
  assert manifest["training"]["attention_lr_scale"] == 0.1
  assert manifest["training"]["architecture"] == "learned-grounded"
  assert manifest["auxiliary_loss"]["weight"] == 0.5
  assert manifest["grounding_loss"]["weight"] == 1.0
  assert manifest["training"]["grounding_weight"] == 1.0
  assert isinstance(bridges.load_generator(out), GroundedGenerator)
  # Resuming its checkpoint as the other architecture is refused.
  with pytest.raises(ValueError, match="a checkpoint of 'learned-grounded'"):
    training.main(["--tiny", "--shapes", "2", "--ycb-poses", "0", "--views", "2", "--steps",
                   "3", "--batch", "1", "--validation", "0", "--cache", "", "--workers", "1",
                   "--work", str(tmp_path / "work"), "--out", str(tmp_path / "s.pt"),
                   "--no-progress"])


def test_surface_tokens_and_auc():
  grid = np.zeros((5, 5, 5), bool)
  grid[1:4, 1:4, 1:4] = True
  surface = surface_tokens(grid).reshape(5, 5, 5)
  assert surface.sum() == 26 and not surface[2, 2, 2]
  assert auc(np.array([0.1, 0.9, 0.5]), np.array([False, True, False])) == 1.0
  assert auc(np.array([1.0, 1.0]), np.array([True, False])) == 0.5


def test_the_training_statistics_equal_the_evidence_modules(tiny):
  with torch.no_grad():
    _, _, logits = tiny.attend(ball_depth_views(3))
  mass, confidence = tiny.attention_statistics(logits)
  expected = bridges.patch_attention_statistics(logits, patch_start=5, patch_end=69)
  torch.testing.assert_close(mass, expected[0], rtol=1e-5, atol=1e-6)
  torch.testing.assert_close(confidence, expected[1], rtol=1e-5, atol=1e-5)


def test_the_aligned_initialization_starts_queries_and_keys_alike():
  torch.manual_seed(2)
  model = GroundedGenerator(**TINY)
  attention = model.cross_attention
  channels = model.channels
  torch.testing.assert_close(attention.to_kv.weight[:channels], attention.to_q.weight)
  fourier = model.token_embed.weight.shape[1]
  torch.testing.assert_close(model.surface_embed.weight[:, :fourier], model.token_embed.weight)
  unaligned = GroundedGenerator(**TINY, aligned_init=False)
  assert not torch.equal(unaligned.cross_attention.to_kv.weight[:channels],
                         unaligned.cross_attention.to_q.weight)
