"""The SAM 3D adapter and ``SAM3DGenerator`` against Meta's own model code.

Meta's classes come from the PyPI package ``sam3d`` (the ``sam3d-code``
extra), loaded without the package ``__init__``s that need spconv
(``bridges.sam3d_code``), built at small sizes with random weights on the
CPU (``tests/_sam3d_fixtures.py``). The reference logits are tapped from the
inputs of the real ``scaled_dot_product_attention`` that Meta's
``MultiHeadAttention`` calls.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
# find_spec, not import: sam3d's own __init__ imports its service extras.
for _module in ("sam3d", "loguru", "omegaconf", "optree", "astor", "hydra"):
  if importlib.util.find_spec(_module) is None:
    pytest.skip(f"needs the sam3d-code extra ({_module})", allow_module_level=True)

# pylint: disable=wrong-import-position
from bridges import sam3d as adapter
from bridges import sam3d_code
from bridges import sam3d_generator
from bridges.evidence import mass_relative_evidence
from bridges.protocol import ViewBatch
from bridges.protocol import check_generator_output
from matisse_jax.app import cli
from tests import _sam3d_fixtures as fixtures

CODE = sam3d_code.import_all()


@pytest.fixture(scope="module")
def hub(tmp_path_factory):
  return fixtures.write_dino_hub(tmp_path_factory.mktemp("dinov2_hub"))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
  directory = tmp_path_factory.mktemp("sam3d_checkpoint")
  return directory, fixtures.write_checkpoint(directory)


def _views(num_views: int, size: int = 32, seed: int = 0) -> ViewBatch:
  generator = torch.Generator().manual_seed(seed)
  return ViewBatch(images=torch.rand(num_views, 3, size, size, generator=generator),
                   world_from_camera=torch.eye(4).expand(num_views, 4, 4),
                   intrinsics=torch.eye(3).expand(num_views, 3, 3),
                   masks=torch.rand(num_views, size, size, generator=generator) > 0.3)


def test_meta_code_loads_without_the_package_inits():
  assert Path(CODE.ShortCut.__module__ and sys.modules[CODE.ShortCut.__module__].__file__
              ).is_relative_to(sam3d_code.vendored_root())
  assert getattr(sys.modules["sam3d_objects"], "_matisse_vendored", False)
  assert "spconv" not in sys.modules
  assert CODE.MultiHeadAttention.__module__.endswith("tdfy_dit.modules.attention.modules")


class _AttentionTap:
  """Records the q and k that the hooked module passes to Meta's attention kernel."""

  def __init__(self, module, monkeypatch):
    self.calls, self._inside = [], False
    kernel = CODE.attention_modules.scaled_dot_product_attention

    def tapped(*args):
      if self._inside:
        if len(args) == 2:  # (q, kv): kv [B, L, 2, heads, d], keys first
          q, k = args[0], args[1][:, :, 0]
        else:
          q, k = args[0], args[1]
        self.calls.append((q.detach().clone(), k.detach().clone()))
      return kernel(*args)

    monkeypatch.setattr(CODE.attention_modules, "scaled_dot_product_attention", tapped)
    module.register_forward_pre_hook(lambda *a: setattr(self, "_inside", True))
    module.register_forward_hook(lambda *a: setattr(self, "_inside", False))

  @staticmethod
  def logits(q, k):
    """[B, heads, Q, L] float32 q k^T / sqrt(d) from [B, Q, heads, d] and [B, L, heads, d]."""
    return torch.einsum("bqhd,blhd->bhql", q.float(), k.float()) * q.shape[-1] ** -0.5


@pytest.mark.parametrize("qk_rms_norm_cross,use_fp16", [(False, False), (True, False),
                                                         (True, True)])
def test_adapter_on_meta_flow_model(monkeypatch, hub, qk_rms_norm_cross, use_fp16):
  torch.manual_seed(0)
  generator = fixtures.flow_model(qk_rms_norm_cross=qk_rms_norm_cross, use_fp16=use_fp16)
  embedder = fixtures.condition_embedder(hub, input_size=fixtures.SMALL_INPUT)
  module = adapter.find_cross_attention(generator)
  names = {id(m): name for name, m in generator.named_modules()}
  assert names[id(module)] == "reverse_fn.backbone.blocks.9.cross_attn.shape"
  assert isinstance(module, CODE.MultiHeadAttention)
  assert module.qk_rms_norm == qk_rms_norm_cross

  num_views = 2
  images = _views(num_views, seed=1)
  with torch.no_grad():
    conditions = [embedder(**sam3d_generator.condition_inputs(images.images[v], images.masks[v]))
                  for v in range(num_views)]
  noise = {name: adapter.fixed_noise((1, latent.pos_emb.shape[0], latent.input_layer.in_features))
           for name, latent in generator.reverse_fn.backbone.latent_mapping.items()}
  times, step = generator._prepare_t_and_d()  # pylint: disable=protected-access

  def warmup(view):
    return generator._generate_dynamics(noise, times[0], step,  # pylint: disable=protected-access
                                        conditions[view])

  with torch.no_grad():
    unhooked = [warmup(v) for v in range(num_views)]
  tap = _AttentionTap(module, monkeypatch)
  patch_start, patch_end = 5, 21
  hooked_outputs = []

  def hooked_warmup(view):
    hooked_outputs.append(warmup(view))

  result = adapter.attention_evidence(generator, hooked_warmup, num_views,
                                      patch_start=patch_start, patch_end=patch_end,
                                      keep_logits=True)
  # Classifier-free guidance runs the module twice per view: conditional first.
  assert len(tap.calls) == 2 * num_views
  conditional = [tap.logits(*tap.calls[2 * v]) for v in range(num_views)]
  unconditional = [tap.logits(*tap.calls[2 * v + 1]) for v in range(num_views)]
  tolerance = dict(rtol=2e-2, atol=2e-2) if use_fp16 else dict(rtol=1e-5, atol=1e-5)
  for view in range(num_views):
    torch.testing.assert_close(result.logits[view], conditional[view], **tolerance)
    assert float(conditional[view].std(dim=-1).min()) > 1e-3
    if not use_fp16:  # in fp16 the RMS norm of the all-zero keys is NaN (Meta's code)
      # force_zeros_cond: the unconditional context is all zeros, so its logits are flat in L.
      assert float(unconditional[view].std(dim=-1).max()) < 1e-3
  for before, after in zip(unhooked, hooked_outputs):
    for name in before:  # bit-identical (NaN where Meta's fp16 pass gives NaN)
      torch.testing.assert_close(after[name], before[name], rtol=0, atol=0, equal_nan=True)
  expected = mass_relative_evidence(torch.stack(result.logits), patch_start=patch_start,
                                    patch_end=patch_end)
  torch.testing.assert_close(result.evidence, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("prenorm_features", [True, False])
def test_condition_layout_of_sam3d_embedder(hub, prenorm_features):
  embedder = fixtures.condition_embedder(hub, prenorm_features=prenorm_features)
  inputs = sam3d_generator.condition_inputs(torch.rand(3, 40, 30), torch.ones(40, 30) > 0)
  layout = sam3d_generator.condition_layout(embedder, inputs)
  per_group = 1 + (4 if prenorm_features else 0) + 37 * 37
  assert [g.name for g in layout.groups] == ["image", "rgb_image", "mask", "rgb_image_mask"]
  assert [(g.start, g.end) for g in layout.groups] == [(i * per_group, (i + 1) * per_group)
                                                      for i in range(4)]
  assert layout.num_tokens == 4 * per_group
  image_range = sam3d_generator.patch_token_range(layout, "image")
  stream3d = sam3d_generator.patch_token_range(layout, "stream3d")
  assert stream3d == (5, 1374)
  if prenorm_features:  # Stream3D's range is exactly the object image's patches
    assert image_range == (5, 1374)
    assert layout.containing(*stream3d) == ("image",)
  else:  # CLS + 1369 patches: [5, 1374) drops 4 patches and takes 4 of the next group
    assert image_range == (1, 1370)
    assert layout.containing(*stream3d) == ("image", "rgb_image")
  with pytest.raises(ValueError, match="patch_tokens must be"):
    sam3d_generator.patch_token_range(layout, "patches")
  with pytest.raises(ValueError, match="do not lie in"):
    sam3d_generator.patch_token_range(layout, (0, layout.num_tokens + 1))


def test_generator_loads_a_checkpoint_directory_through_meta_classes(checkpoint):
  directory, states = checkpoint
  generator = sam3d_generator.SAM3DGenerator(directory, device="cpu", dtype="float32")
  models = generator.models
  assert isinstance(models.ss_generator, CODE.ShortCut)
  assert isinstance(models.ss_generator.reverse_fn, CODE.ClassifierFreeGuidance)
  assert isinstance(models.ss_generator.reverse_fn.backbone, CODE.SparseStructureFlowTdfyWrapper)
  assert isinstance(models.condition_embedder, CODE.EmbedderFuser)
  for name, module in (("generator", models.ss_generator),
                       ("condition_embedder", models.condition_embedder),
                       ("decoder", models.ss_decoder)):
    loaded = module.state_dict()
    assert loaded.keys() == states[name].keys()
    assert all(torch.equal(loaded[k], states[name][k]) for k in loaded)
  assert models.ss_generator.reverse_fn.unconditional_handling == "add_flag"
  assert (generator.token_grid, generator.grid_size) == (fixtures.RESOLUTION, 8)

  views = _views(2)
  output = generator(views)
  check_generator_output(output, num_views=2, token_grid=4, grid_size=8)
  assert generator.patch_range == generator.layout.group("image").patch_range == (5, 21)
  assert bool(torch.isfinite(output.evidence).all()) and bool((output.evidence > 0).all())
  # The evidence is the adapter's on the same warm-up, recomputed by hand.
  times, step = models.ss_generator._prepare_t_and_d()  # pylint: disable=protected-access
  noise = generator._noise(0)  # pylint: disable=protected-access

  def warmup(view):
    inputs = sam3d_generator.condition_inputs(views.images[view], views.masks[view])
    models.ss_generator._generate_dynamics(  # pylint: disable=protected-access
        noise, times[0], step, models.condition_embedder(**inputs))

  expected = adapter.attention_evidence(models.ss_generator, warmup, 2, patch_start=5,
                                        patch_end=21)
  torch.testing.assert_close(output.evidence, expected.evidence)


def test_generator_refuses_a_model_compiled_before_the_hook(checkpoint):
  models = sam3d_generator.load_checkpoint_dir(checkpoint[0])
  reverse_fn = models.ss_generator.reverse_fn
  reverse_fn.inner_forward = torch.compile(reverse_fn.inner_forward, fullgraph=True)
  with pytest.raises(ValueError, match="already torch.compile'd.*compile=True"):
    sam3d_generator.SAM3DGenerator.from_models(models)


@pytest.mark.slow  # dynamo tracing of the 10 blocks takes about 80 s on this 2-core machine
def test_generator_compiled_after_the_hook_gives_the_eager_evidence(checkpoint):
  eager = sam3d_generator.SAM3DGenerator(checkpoint[0], device="cpu", dtype="float32")
  compiled = sam3d_generator.SAM3DGenerator(checkpoint[0], device="cpu", dtype="float32",
                                            compile=True, compile_backend="eager")
  views = _views(2)
  assert torch.equal(compiled(views).evidence, eager(views).evidence)


def test_checkpoint_errors_name_what_is_missing(tmp_path, checkpoint):
  with pytest.raises(sam3d_generator.SAM3DUnavailable, match="no pipeline.yaml"):
    sam3d_generator.checkpoint_files(tmp_path)
  (tmp_path / "pipeline.yaml").write_text(
      (checkpoint[0] / "pipeline.yaml").read_text())
  with pytest.raises(sam3d_generator.SAM3DUnavailable, match="ss_generator.yaml.*does not exist"):
    sam3d_generator.checkpoint_files(tmp_path)
  assert sam3d_generator.sam3d_requirements(checkpoint[0], device="cpu") == []
  missing = sam3d_generator.sam3d_requirements(tmp_path, device="cpu")
  assert len(missing) == 1 and "the weights" in missing[0]


def test_demo_without_checkpoint_or_gpu_exits_2_naming_what_is_missing(tmp_path, capsys):
  assert cli.main(["demo", "--generator", "sam3d", "--checkpoint", str(tmp_path)]) == 2
  lines = capsys.readouterr().err.strip().splitlines()
  assert len(lines) == 1 and "pipeline.yaml" in lines[0]
  if not torch.cuda.is_available():
    assert "CUDA" in lines[0]


def test_demo_runs_the_real_loop_on_the_small_checkpoint(checkpoint, capsys):
  assert cli.main(["demo", "--generator", "sam3d", "--checkpoint", str(checkpoint[0]),
                   "--device", "cpu", "--budget", "2"]) == 0
  out = capsys.readouterr().out
  assert "SAM 3D Objects" in out and "selected" in out
