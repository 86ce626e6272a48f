"""``SAM3DGenerator``: SAM 3D Objects' sparse-structure stage as a ``SparseStructureGenerator``.

Built from Meta's own classes (:mod:`bridges.sam3d_code`): the SS generator
``ShortCut(ClassifierFreeGuidance(SparseStructureFlowTdfyWrapper))``, its
condition embedder (an ``EmbedderFuser`` of DINO groups) and the SS decoder,
instantiated from a checkpoint directory the way SAM 3D's inference pipeline
does it for the SS stage (:func:`load_checkpoint_dir`).

Per call on V views of one object:

* each view's condition tokens come from the condition embedder on the view
  (image with the background removed, its mask, the full image and mask,
  each padded to a square);
* each view's evidence is Stream3D's mass-relative evidence of
  ``reverse_fn.backbone.blocks[block].cross_attn["shape"]`` at one warm-up
  evaluation of the sampler's dynamics (its first time step by default) on
  fixed noise, the conditional pass (call 0) only, over the image-patch
  tokens of the condition layout (:func:`condition_layout`);
* the token features are that warm-up's shape velocity [Q, 8];
* the occupancy is the SS sampler and decoder run once on the condition
  tokens of all V views concatenated along the token axis (our choice for
  several views: SAM 3D itself takes one image).

What was run here: all of it, on Meta's classes at small sizes with random
weights on a CPU (``tests/bridges/test_sam3d_code.py``). Not run: the
released weights, CUDA, flash-attn, and the alignment of SAM 3D's
normalized object frame with the planner's canonical cube (SAM 3D predicts
the object's pose with its pose decoder, which is not wired here: the
tokens are taken in SAM 3D's own ``[i, j, k]`` order).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn.functional as F

from bridges import sam3d as adapter
from bridges import sam3d_code
from bridges.evidence import evidence_from_statistics
from bridges.protocol import GeneratorOutput
from bridges.protocol import ViewBatch

PIPELINE_FILE = "pipeline.yaml"
# What SAM 3D's InferencePipeline does when pipeline.yaml leaves a key out.
PIPELINE_DEFAULTS = dict(dtype="bfloat16", shape_model_dtype=None, ss_inference_steps=25,
                         ss_rescale_t=3, ss_cfg_strength=7, ss_cfg_interval=[0, 500],
                         compile_model=False)
_GENERATOR_PREFIX = "_base_models.generator."
_EMBEDDER_PREFIX = "_base_models.condition_embedder."
# The inputs this generator gives the condition embedder (the pointmap groups need depth
# from SAM 3D's depth model, which is not wired).
CONDITION_INPUTS = ("image", "mask", "rgb_image", "rgb_image_mask")
PATCH_TOKEN_OPTIONS = ("image", "stream3d")


class SAM3DUnavailable(RuntimeError):
  """What ``--generator sam3d`` needs is missing (code, checkpoint files or CUDA)."""


@dataclasses.dataclass(frozen=True)
class ConditionGroup:
  """One token group of the concatenated condition, as the embedder produced it.

  Attributes:
    name: the embedder input (kwarg) of the group, e.g. ``"image"``.
    position_group: the fuser's positional group (``None`` without one).
    start: first token of the group in the condition.
    end: end (exclusive) of the group.
    prefix_tokens: class and register tokens at the group's start (DINO: 1
      class token, plus the registers with ``prenorm_features``).
  """

  name: str
  position_group: str | None
  start: int
  end: int
  prefix_tokens: int

  @property
  def patch_range(self) -> tuple[int, int]:
    """``(start, end)`` of the group's image-patch tokens in the condition."""
    return self.start + self.prefix_tokens, self.end


@dataclasses.dataclass(frozen=True)
class ConditionLayout:
  """The condition-token layout: L tokens in groups, in the embedder's order.

  Attributes:
    groups: the groups (concatenated along the token axis, or sharing one
      range when the fuser compresses them along channels).
    num_tokens: L.
  """

  groups: tuple[ConditionGroup, ...]
  num_tokens: int

  def group(self, name: str) -> ConditionGroup:
    for group in self.groups:
      if group.name == name:
        return group
    raise ValueError(f"the condition has no group {name!r}; it has "
                     f"{[g.name for g in self.groups]}")

  def containing(self, start: int, end: int) -> tuple[str, ...]:
    """Names of the groups that tokens ``[start, end)`` overlap."""
    return tuple(g.name for g in self.groups if g.start < end and start < g.end)


def _prefix_tokens(embedder: torch.nn.Module, dino_class) -> int:
  if isinstance(embedder, dino_class):
    registers = int(getattr(embedder.backbone, "num_register_tokens", 0))
    return 1 + (registers if embedder.prenorm_features else 0)
  return 0


def condition_layout(embedder: torch.nn.Module, inputs: Mapping[str, torch.Tensor]
                     ) -> ConditionLayout:
  """The token groups of an ``EmbedderFuser`` condition, measured on ``inputs``.

  Every sub-embedder's output is recorded by a forward hook while the fuser
  runs once, so the group sizes are the real ones (DINO with
  ``prenorm_features``: class + registers + patches; without: class +
  patches; other embedders: every token counts as a patch token).

  Args:
    embedder: the condition embedder (an ``EmbedderFuser``, or a single
      ``Dino``, whose output is one group named ``"image"``).
    inputs: its keyword inputs for one view, each [1, ...].

  Returns:
    The :class:`ConditionLayout`.
  """
  code = sam3d_code.import_all()
  if not isinstance(embedder, code.EmbedderFuser):
    with torch.no_grad():
      tokens = embedder(inputs["image"])
    count = tokens.shape[1]
    return ConditionLayout((ConditionGroup("image", None, 0, count,
                                           _prefix_tokens(embedder, code.Dino)),), count)
  counts: list[int] = []
  handles = [module.register_forward_hook(lambda m, a, out: counts.append(out.shape[1]))
             for module in embedder.module_list]
  try:
    with torch.no_grad():
      tokens = embedder(**inputs)
  finally:
    for handle in handles:
      handle.remove()
  groups, start = [], 0
  calls = iter(counts)
  compressed = embedder.compression_projection_multiplier > 0
  for module, kwargs_info in embedder.embedder_list:
    for name, position_group in kwargs_info:
      count = next(calls)
      offset = 0 if compressed else start
      groups.append(ConditionGroup(name, position_group, offset, offset + count,
                                   _prefix_tokens(module, code.Dino)))
      start += count
  return ConditionLayout(tuple(groups), int(tokens.shape[1]))


def patch_token_range(layout: ConditionLayout, patch_tokens="image") -> tuple[int, int]:
  """The condition tokens the evidence reads.

  Args:
    layout: the condition layout.
    patch_tokens: ``"image"`` (the default: the patch tokens of the group fed
      by the object image; with SAM 3D's DINO at 518 px and
      ``prenorm_features`` this is Stream3D's ``[5, 1374)``), ``"stream3d"``
      (Stream3D's fixed ``[5, 1374)``, whatever the layout), or an explicit
      ``(start, end)``.

  Returns:
    ``(patch_start, patch_end)``.
  """
  if patch_tokens == "image":
    start, end = layout.group("image").patch_range
  elif patch_tokens == "stream3d":
    start, end = adapter.DINO_PATCH_START, adapter.DINO_PATCH_END
  elif (isinstance(patch_tokens, tuple) and len(patch_tokens) == 2
        and all(isinstance(i, int) and not isinstance(i, bool) for i in patch_tokens)):
    start, end = patch_tokens
  else:
    raise ValueError(f"patch_tokens must be one of {PATCH_TOKEN_OPTIONS} or (start, end), "
                     f"got {patch_tokens!r}")
  if not 0 <= start < end <= layout.num_tokens:
    raise ValueError(f"patch tokens [{start}, {end}) do not lie in the {layout.num_tokens} "
                     "condition tokens")
  return start, end


def is_compiled(function) -> bool:
  """Whether ``function`` (or what it wraps) is a ``torch.compile`` result."""
  seen = 0
  while function is not None and seen < 16:
    if hasattr(function, "_torchdynamo_orig_callable") or hasattr(function, "_orig_mod"):
      return True
    function = getattr(function, "__wrapped__", None)
    seen += 1
  return False


def check_not_compiled(ss_generator: torch.nn.Module) -> None:
  """Raises when the SS generator's ``reverse_fn`` was compiled before the hook.

  A forward hook attached after ``torch.compile`` traced the step is skipped
  by dynamo without a word; attached before, it runs in the compiled step.
  """
  reverse_fn = getattr(ss_generator, "reverse_fn", None)
  candidates = [ss_generator, reverse_fn, getattr(reverse_fn, "inner_forward", None),
                getattr(reverse_fn, "forward", None)]
  if any(is_compiled(candidate) for candidate in candidates if candidate is not None):
    raise ValueError(
        "the SS generator is already torch.compile'd, so the evidence hook would be skipped: "
        "build SAM 3D with compile_model=False and pass compile=True to SAM3DGenerator, "
        "which attaches the hook first and compiles afterwards")


@dataclasses.dataclass
class SAM3DModels:
  """The three SS-stage modules of SAM 3D, as its pipeline holds them.

  Attributes:
    ss_generator: ``ShortCut`` (or ``FlowMatching``) around
      ``ClassifierFreeGuidance`` around the MOT flow model.
    condition_embedder: the SS condition embedder (``EmbedderFuser``), or
      ``None`` when the flow model embeds inside its own forward.
    ss_decoder: the sparse-structure decoder (8 x T^3 latent -> G^3 logits).
    settings: the pipeline settings used (``PIPELINE_DEFAULTS`` keys).
  """

  ss_generator: torch.nn.Module
  condition_embedder: torch.nn.Module | None
  ss_decoder: torch.nn.Module
  settings: dict


def _state_dict(path: Path, *, prefix: str | None, key: str | None, weights_only: bool) -> dict:
  if path.suffix == ".safetensors":
    from safetensors.torch import load_file  # pylint: disable=import-outside-toplevel
    state = load_file(str(path))
  else:
    state = torch.load(path, map_location="cpu", weights_only=weights_only)
    if key is not None:
      if not isinstance(state, Mapping) or key not in state:
        raise ValueError(f"{path} has no {key!r} entry")
      state = state[key]
  if prefix is not None:
    state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    if not state:
      raise ValueError(f"{path} has no weights under {prefix!r}")
  return state


def _instantiate_and_load(config, path: Path, *, prefix=None, key="state_dict",
                          weights_only=True) -> torch.nn.Module:
  from hydra.utils import instantiate  # pylint: disable=import-outside-toplevel
  model = instantiate(config)
  model.load_state_dict(_state_dict(path, prefix=prefix, key=key, weights_only=weights_only),
                        strict=True)
  return model.eval().requires_grad_(False)


def checkpoint_files(checkpoint_dir) -> dict[str, Path]:
  """The files of the SS stage named by ``pipeline.yaml`` (relative to its directory).

  Raises:
    SAM3DUnavailable: naming the first missing file.
  """
  directory = Path(checkpoint_dir)
  pipeline_file = directory / PIPELINE_FILE
  if not pipeline_file.is_file():
    raise SAM3DUnavailable(f"no {PIPELINE_FILE} in {directory} (the SAM 3D checkpoint "
                           "directory holds pipeline.yaml and the weights)")
  from omegaconf import OmegaConf  # pylint: disable=import-outside-toplevel
  pipeline = OmegaConf.load(pipeline_file)
  files = {"pipeline": pipeline_file}
  for name in ("ss_generator_config_path", "ss_generator_ckpt_path", "ss_decoder_config_path",
               "ss_decoder_ckpt_path"):
    if name not in pipeline or pipeline[name] is None:
      raise SAM3DUnavailable(f"{pipeline_file} has no {name}")
    path = Path(str(pipeline[name]))
    path = path if path.is_absolute() else directory / path
    if not path.exists():
      raise SAM3DUnavailable(f"{pipeline_file} names {name}: {path}, which does not exist")
    files[name] = path
  return files


def load_checkpoint_dir(checkpoint_dir, *, device="cpu", weights_only=True) -> SAM3DModels:
  """Builds SAM 3D's SS stage from a release checkpoint directory.

  The layout is SAM 3D's: ``pipeline.yaml`` (the inference pipeline's
  settings) names ``ss_generator_config_path`` / ``ss_generator_ckpt_path``
  and ``ss_decoder_config_path`` / ``ss_decoder_ckpt_path``, relative to the
  directory. As the pipeline does: the generator is ``instantiate``-d from
  ``module.generator.backbone`` of its config and loaded from the weights
  under ``_base_models.generator.`` of the checkpoint's ``state_dict``; the
  condition embedder from ``module.condition_embedder.backbone`` and
  ``_base_models.condition_embedder.`` when the config has one; the decoder
  from its config (without ``pretrained_ckpt_path``) and its own state dict;
  then the CFG strength, interval, steps, ``rescale_t`` and
  ``unconditional_handling = "add_flag"`` are set from ``pipeline.yaml``.
  Loading is strict (every weight must match).

  Args:
    checkpoint_dir: the directory.
    device: torch device of the modules.
    weights_only: ``torch.load``'s flag (SAM 3D's own loader trusts the file
      and passes False; pass False for checkpoints that pickle objects).

  Returns:
    The :class:`SAM3DModels`.
  """
  files = checkpoint_files(checkpoint_dir)
  sam3d_code.import_all()  # registers the vendored packages before hydra imports by name
  from omegaconf import OmegaConf  # pylint: disable=import-outside-toplevel
  pipeline = OmegaConf.load(files["pipeline"])
  settings = {name: pipeline.get(name, default) for name, default in PIPELINE_DEFAULTS.items()}
  generator_config = OmegaConf.load(files["ss_generator_config_path"])
  ss_generator = _instantiate_and_load(
      generator_config["module"]["generator"]["backbone"], files["ss_generator_ckpt_path"],
      prefix=_GENERATOR_PREFIX, weights_only=weights_only)
  condition_embedder = None
  if "condition_embedder" in generator_config["module"]:
    condition_embedder = _instantiate_and_load(
        generator_config["module"]["condition_embedder"]["backbone"],
        files["ss_generator_ckpt_path"], prefix=_EMBEDDER_PREFIX, weights_only=weights_only)
  decoder_config = OmegaConf.load(files["ss_decoder_config_path"])
  if "pretrained_ckpt_path" in decoder_config:
    del decoder_config["pretrained_ckpt_path"]
  ss_decoder = _instantiate_and_load(decoder_config, files["ss_decoder_ckpt_path"], key=None,
                                     weights_only=weights_only)
  ss_generator.inference_steps = int(settings["ss_inference_steps"])
  ss_generator.rescale_t = settings["ss_rescale_t"]
  ss_generator.reverse_fn.strength = settings["ss_cfg_strength"]
  ss_generator.reverse_fn.interval = list(settings["ss_cfg_interval"])
  ss_generator.reverse_fn.unconditional_handling = "add_flag"
  ss_generator.reverse_fn._make_unconditional_args = (  # pylint: disable=protected-access
      type(ss_generator.reverse_fn).UNCONDITIONAL_HANDLING_TYPES["add_flag"])
  for module in (condition_embedder, ss_generator.reverse_fn.backbone.condition_embedder):
    for sub in (module.modules() if isinstance(module, torch.nn.Module) else ()):
      if hasattr(sub, "normalize_images"):
        sub.normalize_images = True
  models = SAM3DModels(ss_generator.to(device), condition_embedder and
                       condition_embedder.to(device), ss_decoder.to(device), dict(settings))
  return models


def _dtype(name) -> torch.dtype:
  dtypes = {"bfloat16": torch.bfloat16, "float16": torch.float16, "float32": torch.float32}
  if isinstance(name, torch.dtype):
    return name
  if name not in dtypes:
    raise ValueError(f"dtype must be one of {sorted(dtypes)}, got {name!r}")
  return dtypes[name]


def _square(image: torch.Tensor) -> torch.Tensor:
  """Zero-pads [C, H, W] to a centred square, as SAM 3D's ``pad_to_square_centered``."""
  height, width = image.shape[-2:]
  before = abs(height - width) // 2
  after = abs(height - width) - before
  padding = (before, after, 0, 0) if height > width else (0, 0, before, after)
  return F.pad(image, padding) if height != width else image


def condition_inputs(image: torch.Tensor, mask: torch.Tensor | None) -> dict[str, torch.Tensor]:
  """The condition embedder's inputs for one view, as SAM 3D's preprocessing names them.

  Args:
    image: [3, H, W] RGB in [0, 1].
    mask: optional [H, W] object mask (all ones without).

  Returns:
    ``image`` (background removed) [1, 3, S, S], ``mask`` [1, 1, S, S],
    ``rgb_image`` [1, 3, S, S], ``rgb_image_mask`` [1, 1, S, S] (S = max(H, W)).
  """
  mask = torch.ones(image.shape[-2:], device=image.device) if mask is None else mask
  mask = mask.to(image.dtype)[None]
  return {"image": _square(image * mask)[None], "mask": _square(mask)[None],
          "rgb_image": _square(image)[None], "rgb_image_mask": _square(mask)[None]}


class SAM3DGenerator:
  """SAM 3D Objects' SS stage behind the generator protocol (see the module docstring).

  Args:
    checkpoint_dir: SAM 3D's checkpoint directory (:func:`load_checkpoint_dir`).
    device: torch device (SAM 3D needs a large GPU for its real sizes).
    dtype: autocast dtype of the flow model (default: ``pipeline.yaml``'s
      ``shape_model_dtype`` or ``dtype``); float32 runs without autocast.
    patch_tokens: which condition tokens the evidence reads
      (:func:`patch_token_range`; default ``"image"``).
    block: the flow block whose cross-attention is read (Stream3D: 9).
    kappa: the relative-mass strength of the evidence.
    warmup_step: which step of the sampler's schedule the warm-up
      evaluates (0: its first, from pure noise).
    seed: the seed of the fixed warm-up noise and of the sampler's noise.
    compile: compile ``reverse_fn.inner_forward`` after the hook is
      attached (``torch.compile``; ``compile_backend`` picks the backend).
    weights_only: passed to ``torch.load``.
  """

  def __init__(self, checkpoint_dir, *, device="cuda", dtype=None, patch_tokens="image",
               block: int = adapter.DEFAULT_BLOCK, kappa: float = 8.0, warmup_step: int = 0,
               seed: int = 0, compile: bool = False, compile_backend: str = "inductor",
               weights_only: bool = True):
    models = load_checkpoint_dir(checkpoint_dir, device=device, weights_only=weights_only)
    settings = models.settings
    if dtype is None:
      dtype = settings["shape_model_dtype"] or settings["dtype"]
    self._setup(models, device=device, dtype=dtype, patch_tokens=patch_tokens, block=block,
                kappa=kappa, warmup_step=warmup_step, seed=seed, compile=compile,
                compile_backend=compile_backend)

  @classmethod
  def from_models(cls, models: SAM3DModels, *, device="cpu", dtype="float32",
                  patch_tokens="image", block: int = adapter.DEFAULT_BLOCK, kappa: float = 8.0,
                  warmup_step: int = 0, seed: int = 0, compile: bool = False,
                  compile_backend: str = "inductor") -> "SAM3DGenerator":
    """A generator around modules already built (e.g. a SAM 3D pipeline's ``models``)."""
    generator = cls.__new__(cls)
    generator._setup(models, device=device, dtype=dtype, patch_tokens=patch_tokens,
                     block=block, kappa=kappa, warmup_step=warmup_step, seed=seed,
                     compile=compile, compile_backend=compile_backend)
    return generator

  def _setup(self, models: SAM3DModels, *, device, dtype, patch_tokens, block, kappa,
             warmup_step, seed, compile, compile_backend) -> None:
    check_not_compiled(models.ss_generator)
    if isinstance(kappa, bool) or not isinstance(kappa, (int, float)) or kappa < 0:
      raise ValueError(f"kappa must be a number >= 0, got {kappa!r}")
    steps = len(self._schedule(models.ss_generator)[0])
    if isinstance(warmup_step, bool) or not isinstance(warmup_step, int) or not (
        0 <= warmup_step < steps):
      raise ValueError(f"warmup_step must be an int in [0, {steps}), got {warmup_step!r}")
    self.models = models
    self.device = torch.device(device)
    self.dtype = _dtype(dtype)
    self.kappa, self.warmup_step, self.seed = float(kappa), warmup_step, int(seed)
    self.patch_tokens = patch_tokens
    backbone = models.ss_generator.reverse_fn.backbone
    self._embedder = models.condition_embedder or backbone.condition_embedder
    needed = self._embedder_inputs()
    unsupported = sorted(set(needed) - set(CONDITION_INPUTS))
    if unsupported:
      raise ValueError(f"the condition embedder needs {unsupported}, which this generator "
                       f"does not provide (it gives {list(CONDITION_INPUTS)})")
    self._stream, self._query_offset, num_shape_tokens = self._shape_stream(backbone)
    self.token_grid = round(num_shape_tokens ** (1 / 3))
    if self.token_grid ** 3 != num_shape_tokens:
      raise ValueError(f"the shape latent has {num_shape_tokens} tokens, not a cube")
    self.grid_size = self.token_grid * 2 ** (len(models.ss_decoder.channels) - 1)
    self._module = adapter.find_cross_attention(models.ss_generator, block=block,
                                                latent=self._stream)
    self._compile = compile_backend if compile else None
    self._recorder: adapter.CrossAttentionRecorder | None = None
    self.layout: ConditionLayout | None = None
    self.patch_range: tuple[int, int] | None = None

  def _prepare(self, inputs: dict[str, torch.Tensor]) -> None:
    """On the first call: the condition layout, the recorder and, if asked, compilation."""
    self.layout = condition_layout(self._embedder, inputs)
    self.patch_range = patch_token_range(self.layout, self.patch_tokens)
    self._recorder = adapter.CrossAttentionRecorder(
        self._module, patch_start=self.patch_range[0], patch_end=self.patch_range[1],
        num_query_tokens=self.token_grid ** 3, query_offset=self._query_offset)
    if self._compile is not None:
      # The hook goes on first, so that dynamo traces it into the compiled step.
      self._recorder.__enter__()
      reverse_fn = self.models.ss_generator.reverse_fn
      reverse_fn.inner_forward = torch.compile(reverse_fn.inner_forward, fullgraph=True,
                                               backend=self._compile)

  def _embedder_inputs(self) -> list[str]:
    code = sam3d_code.import_all()
    if isinstance(self._embedder, code.EmbedderFuser):
      return [name for _, info in self._embedder.embedder_list for name, _ in info]
    return ["image"]

  @staticmethod
  def _shape_stream(backbone) -> tuple[str, int, int]:
    """(cross_attn key, offset of the shape tokens in that stream, number of shape tokens)."""
    lengths = {name: latent.pos_emb.shape[0] for name, latent in backbone.latent_mapping.items()}
    if adapter.DEFAULT_LATENT not in lengths:
      raise ValueError(f"the flow model has no {adapter.DEFAULT_LATENT!r} latent: "
                       f"{sorted(lengths)}")
    for merged, names in (backbone.latent_share_transformer or {}).items():
      names = list(names)
      if adapter.DEFAULT_LATENT in names:
        offset = sum(lengths[n] for n in names[:names.index(adapter.DEFAULT_LATENT)])
        return merged, offset, lengths[adapter.DEFAULT_LATENT]
    return adapter.DEFAULT_LATENT, 0, lengths[adapter.DEFAULT_LATENT]

  @staticmethod
  def _schedule(ss_generator):
    """(times, shortcut step or None): the sampler's own schedule."""
    if hasattr(ss_generator, "_prepare_t_and_d"):
      times, step = ss_generator._prepare_t_and_d()  # pylint: disable=protected-access
      return list(times), step
    return list(ss_generator._prepare_t().tolist()), None  # pylint: disable=protected-access

  def _dynamics(self, latents, time, step, condition):
    generator = self.models.ss_generator
    arguments = (latents, time) + (() if step is None else (step,)) + (condition,)
    return generator._generate_dynamics(*arguments)  # pylint: disable=protected-access

  def _autocast(self):
    return torch.autocast(self.device.type, dtype=self.dtype,
                          enabled=self.dtype != torch.float32)

  def _noise(self, seed: int) -> dict[str, torch.Tensor]:
    backbone = self.models.ss_generator.reverse_fn.backbone
    return {name: adapter.fixed_noise((1, latent.pos_emb.shape[0], latent.input_layer.in_features),
                                      seed=seed, device=self.device)
            for name, latent in backbone.latent_mapping.items()}

  def _condition(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
    code = sam3d_code.import_all()
    if isinstance(self._embedder, code.EmbedderFuser):
      return self._embedder(**inputs)
    return self._embedder(inputs["image"])

  @torch.no_grad()
  def __call__(self, views: ViewBatch) -> GeneratorOutput:
    """Evidence [V, Q], token features [V, Q, 8] and occupancy [G, G, G] for V views."""
    times, step = self._schedule(self.models.ss_generator)
    conditions, masses, confidences, features = [], [], [], []
    with self._autocast():
      for view in range(views.num_views):
        mask = None if views.masks is None else views.masks[view]
        inputs = {name: tensor.to(self.device) for name, tensor in condition_inputs(
            views.images[view].to(self.device), None if mask is None else mask.to(self.device)
        ).items()}
        if self._recorder is None:
          self._prepare(inputs)
        condition = self._condition(inputs)
        conditions.append(condition)
        attached = self._recorder.attached
        if not attached:
          self._recorder.__enter__()
        try:
          self._recorder.reset()
          self._recorder.start_view(0)
          velocity = self._dynamics(self._noise(self.seed), times[self.warmup_step], step,
                                    condition)
          if not self._recorder.captured(0):
            raise ValueError("the warm-up step did not call the hooked cross-attention "
                             "(was the model compiled before the hook was attached?)")
          masses.append(self._recorder.recorded_mass(0))
          confidences.append(self._recorder.recorded_confidence(0))
        finally:
          if not attached:
            self._recorder.remove()
        features.append(velocity[adapter.DEFAULT_LATENT][0].float())
      occupancy = self._occupancy(torch.cat(conditions, dim=1))
    evidence = evidence_from_statistics(torch.stack(masses), torch.stack(confidences),
                                        kappa=self.kappa)
    return GeneratorOutput(token_features=torch.stack(features), occupancy_logits=occupancy,
                           evidence=evidence)

  def _occupancy(self, condition: torch.Tensor) -> torch.Tensor:
    """The SS sampler and decoder on one condition: [G, G, G] float32 logits."""
    generator, decoder = self.models.ss_generator, self.models.ss_decoder
    backbone = generator.reverse_fn.backbone
    shapes = {name: (1, latent.pos_emb.shape[0], latent.input_layer.in_features)
              for name, latent in backbone.latent_mapping.items()}
    with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
      torch.manual_seed(self.seed)
      latents = generator(shapes, self.device, condition)
    shape = latents[adapter.DEFAULT_LATENT]
    cube = shape.permute(0, 2, 1).contiguous().view(1, shape.shape[-1], *(self.token_grid,) * 3)
    return decoder(cube.to(next(decoder.parameters()).dtype))[0, 0].float()


def sam3d_requirements(checkpoint_dir, device="cuda") -> list[str]:
  """What ``matisse demo --generator sam3d`` needs and does not have here (empty: all there).

  Args:
    checkpoint_dir: the checkpoint directory, or None.
    device: the torch device it would run on (a GPU is needed for ``cuda``).
  """
  missing = []
  try:
    sam3d_code.import_all()
    import hydra  # pylint: disable=import-outside-toplevel,unused-import
  except ImportError as error:
    missing.append(f"Meta's model code ({error})")
  if checkpoint_dir is None:
    missing.append("a checkpoint directory (--checkpoint DIR with pipeline.yaml and weights)")
  else:
    try:
      checkpoint_files(checkpoint_dir)
    except (SAM3DUnavailable, ImportError, OSError) as error:
      missing.append(f"the weights ({error})")
  if torch.device(device).type == "cuda" and not torch.cuda.is_available():
    missing.append("a CUDA GPU (torch.cuda.is_available() is False)")
  return missing
