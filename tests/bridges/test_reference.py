"""The reference torch generator: deterministic, protocol-conformant, camera-aware."""

import pytest

torch = pytest.importorskip("torch")

import bridges  # noqa: E402
from bridges.scenes import views_on_a_circle  # noqa: E402


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def generator():
  return bridges.ReferenceGenerator()


@pytest.fixture(scope="module")
def output(generator):
  return generator(views_on_a_circle(8))


def test_it_satisfies_the_protocol_and_its_shapes(generator, output):
  assert isinstance(generator, bridges.SparseStructureGenerator)
  bridges.check_generator_output(output, num_views=8, token_grid=16, grid_size=64)
  assert output.token_features.shape == (8, 4096, 8)
  assert output.occupancy_logits.shape == (64, 64, 64)
  assert output.evidence.shape == (8, 4096)
  assert torch.all(output.evidence >= 0)
  assert not output.evidence.requires_grad


def test_weights_are_seeded_and_the_global_rng_is_untouched(output):
  state = torch.random.get_rng_state()
  again = bridges.ReferenceGenerator(seed=0)
  assert torch.equal(state, torch.random.get_rng_state())
  other = bridges.ReferenceGenerator(seed=1)
  views = views_on_a_circle(8)
  torch.testing.assert_close(again(views).evidence, output.evidence, rtol=0, atol=0)
  assert not torch.allclose(other(views).evidence, output.evidence)


def test_evidence_comes_from_its_own_cross_attention(generator):
  views = views_on_a_circle(4)
  raw = bridges.ReferenceGenerator(return_logits=True)(views)
  assert raw.evidence is None and raw.attention_logits.shape == (4, 2, 4096, 69)
  assert (raw.patch_start, raw.patch_end) == (5, 69)
  expected = bridges.mass_relative_evidence(raw.attention_logits, patch_start=5, patch_end=69)
  torch.testing.assert_close(generator(views).evidence, expected)


def test_attention_follows_the_camera(generator):
  views = views_on_a_circle(8)
  raw = bridges.ReferenceGenerator(return_logits=True)(views)
  uv, inside = generator.project(views)
  attention = torch.softmax(raw.attention_logits, dim=-1)[..., 5:].mean(dim=1)  # [V, Q, 64]
  peak = attention.argmax(dim=-1)
  row = ((uv[..., 1] + 1) / 2 * 8).clamp(0, 7.999).floor().long()
  col = ((uv[..., 0] + 1) / 2 * 8).clamp(0, 7.999).floor().long()
  near = ((peak // 8 - row).abs() <= 1) & ((peak % 8 - col).abs() <= 1)
  assert near[inside].float().mean() > 0.5  # chance: at most 9 / 64
  evidence = generator(views).evidence
  assert evidence[inside].mean() > 5 * evidence[~inside].mean()


def test_masks_and_other_image_sizes():
  views = views_on_a_circle(2, masks=True)
  generator = bridges.ReferenceGenerator()
  torch.testing.assert_close(generator(views).evidence,
                             generator(views_on_a_circle(2)).evidence)
  small = bridges.ReferenceGenerator(image_size=(32, 32))
  out = small(views_on_a_circle(2, size=32))
  assert out.evidence.shape == (2, 4096)
  with pytest.raises(ValueError, match="images"):
    small(views_on_a_circle(2, size=64))


def test_occupancy_is_a_blob_that_depends_on_the_views(generator, output):
  occupied = output.occupancy_logits > 0
  assert 0.02 < occupied.float().mean() < 0.5
  assert bool(occupied[32, 32, 32]) and not bool(occupied[0, 0, 0])
  fewer = generator(views_on_a_circle(8, seed=5)).occupancy_logits > 0
  assert not torch.equal(fewer, occupied)


def test_invalid_configuration_is_named():
  with pytest.raises(ValueError, match="grid_size"):
    bridges.ReferenceGenerator(grid_size=32)
  with pytest.raises(ValueError, match="image_size"):
    bridges.ReferenceGenerator(image_size=(60, 64))
