"""The generator protocol for the sparse-structure stage (torch side).

A generator takes a batch of V posed views of one object and returns, per
view, evidence for each of its Q = T^3 shape tokens (or the raw cross-
attention logits that the evidence is computed from), per-view token
features, and the decoded occupancy logits of the reconstruction from all
V views. :func:`bridges.plan_with_generator` runs it in torch and plans in
JAX.

Frames: poses are given in the object's canonical frame, where the
canonical cube is ``[-0.5, 0.5]^3`` (edge 1, centred at the origin); the
planner maps world poses into it. Tokens and occupancy cells are indexed
``[x, y, z]`` over that cube and flattened in C order, like
``matisse_jax.sim.voxelize``. Cameras use OpenCV axes (x right, y down, z
forward), like :class:`matisse_jax.Camera`.

Images: pixel ``(u, v)`` (column, row) is the unit square centred at ``(u +
0.5, v + 0.5)`` in the image plane of the view's intrinsics (a point at
camera coordinates ``(x, y, z)`` falls in column ``floor(fx x / z + cx)``),
arrays are indexed ``[row, column]``, and depths are z-depths in the
canonical frame (cube edges). ``matisse_jax.sim.view_renderer`` renders such
views of a simulated scene.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import torch


@dataclasses.dataclass(frozen=True)
class ViewBatch:
  """V posed views of one object (torch tensors on one device).

  Attributes:
    images: [V, 3, H, W] float32 RGB in [0, 1].
    world_from_camera: [V, 4, 4] float32 camera-to-canonical rigid transforms.
    intrinsics: [V, 3, 3] float32 pinhole intrinsics in pixels.
    masks: optional [V, H, W] bool object masks.
    frames: [V] int64 frame (candidate) index of each view.
    depths: optional [V, H, W] float32 z-depth of the object in the
      canonical frame (cube edges), 0 off the object.
    known: optional [V, H, W] bool pixels whose ray content is known (the
      object, or empty space through the whole cube); see
      ``matisse_jax.sim.generator_views``.
  """

  images: torch.Tensor  # [V, 3, H, W]
  world_from_camera: torch.Tensor  # [V, 4, 4]
  intrinsics: torch.Tensor  # [V, 3, 3]
  masks: torch.Tensor | None = None  # [V, H, W]
  frames: torch.Tensor | None = None  # [V]
  depths: torch.Tensor | None = None  # [V, H, W]
  known: torch.Tensor | None = None  # [V, H, W]

  @property
  def num_views(self) -> int:
    return self.images.shape[0]

  @property
  def image_size(self) -> tuple[int, int]:
    """``(H, W)``."""
    return tuple(self.images.shape[-2:])


@dataclasses.dataclass(frozen=True)
class RenderedView:
  """One acquired view as ``render_view`` gives it to :func:`bridges.plan_with_generator`.

  Tensors, NumPy or JAX arrays; only ``image`` is required.

  Attributes:
    image: [3, H, W] float RGB in [0, 1].
    mask: optional [H, W] bool object mask.
    depth: optional [H, W] float canonical z-depth of the object (0 off it).
    known: optional [H, W] bool pixels whose ray content is known.
    intrinsics: optional [3, 3] intrinsics of this image (a crop), instead of
      the candidate camera's; the pose stays the candidate's.
  """

  image: object
  mask: object = None
  depth: object = None
  known: object = None
  intrinsics: object = None


_VIEW_FIELDS = ("image", "mask", "depth", "known", "intrinsics")


def as_rendered_view(value) -> RenderedView | None:
  """``value`` as a :class:`RenderedView` when it is one or has its fields (e.g. the
  simulator's ``GeneratorView``); None otherwise."""
  if isinstance(value, RenderedView):
    return value
  if all(hasattr(value, name) for name in _VIEW_FIELDS):
    return RenderedView(**{name: getattr(value, name) for name in _VIEW_FIELDS})
  return None


@dataclasses.dataclass(frozen=True)
class GeneratorOutput:
  """What a sparse-structure generator returns for V views.

  Give ``evidence`` or ``attention_logits`` (with the patch range); when both
  are given, ``evidence`` is used.

  Attributes:
    token_features: [V, Q, C] float per-view token features V_v[q] (C = 8 in
      SAM3D's shape latent).
    occupancy_logits: [G, G, G] float decoded occupancy logits of the
      reconstruction from all V views (occupied where > 0; G = 64).
    evidence: optional [V, Q] float evidence M_v[q] >= 0.
    attention_logits: optional [V, H, Q, L] or [V, B, H, Q, L] float
      pre-softmax cross-attention logits.
    patch_start: first image-patch condition token (with ``attention_logits``).
    patch_end: end (exclusive) of the image-patch tokens.
  """

  token_features: torch.Tensor  # [V, Q, C]
  occupancy_logits: torch.Tensor  # [G, G, G]
  evidence: torch.Tensor | None = None  # [V, Q]
  attention_logits: torch.Tensor | None = None  # [V, H, Q, L] or [V, B, H, Q, L]
  patch_start: int | None = None
  patch_end: int | None = None


@runtime_checkable
class SparseStructureGenerator(Protocol):
  """A torch generator of the sparse-structure stage.

  Attributes:
    token_grid: T, tokens per axis (16 in SAM3D; Q = T^3).
    grid_size: G, occupancy cells per axis (64 in SAM3D); a multiple of T.
  """

  token_grid: int
  grid_size: int

  def __call__(self, views: ViewBatch) -> GeneratorOutput:
    """Runs the generator on V views (see :class:`GeneratorOutput`)."""
    ...


@dataclasses.dataclass(frozen=True)
class BatchOutput:
  """What a generator returns for P independent view sets of V views each.

  The batched loop (:func:`bridges.play_episodes`) gives the generator, at
  every step, every active (episode, object) pair with the V views it has
  taken; episodes advance in lockstep, so V is the same for every pair of
  one call.

  Attributes:
    evidence: [P, V, Q] float evidence ``M_v[q] >= 0`` of each pair's views,
      formed over that pair's V views (mass-relative evidence is relative
      across them).
    occupancy_logits: [P, G, G, G] float decoded occupancy logits of each
      pair's reconstruction from its V views.
    token_features: optional [P, V, Q, C] per-view token features.
  """

  evidence: torch.Tensor  # [P, V, Q]
  occupancy_logits: torch.Tensor  # [P, G, G, G]
  token_features: torch.Tensor | None = None  # [P, V, Q, C]


@runtime_checkable
class CachingGenerator(SparseStructureGenerator, Protocol):
  """A generator whose per-view work can be done once and cached (optional methods).

  A multi-view generator re-reads every view at every step; what it computes
  of a view alone (the view's condition tokens, attention statistics, token
  states, what its rays say of the cells) does not change when later views
  arrive. :func:`bridges.play_episodes` encodes each (scene, object, view)
  once with :meth:`encode_views`, keeps the encodings, and at every step
  decodes all pairs at once with :meth:`decode_views`. A generator without
  these methods is called on each pair's views instead (one call per pair).

  Both must be deterministic (a sampling generator fixes its noise): the
  driver reuses the encoding of a view and the outputs of a view set it has
  computed before.
  """

  def encode_views(self, views: ViewBatch) -> dict[str, torch.Tensor]:
    """Per-view encodings of V independent views (any poses, any objects): a dict of
    tensors, each with the view axis first ([V, ...])."""
    ...

  def decode_views(self, encoded: dict[str, torch.Tensor]) -> BatchOutput:
    """The outputs of P view sets from their stacked encodings ([P, V, ...] each)."""
    ...


def check_generator_output(output: GeneratorOutput, *, num_views: int, token_grid: int,
                           grid_size: int) -> None:
  """Checks the shapes and dtypes of a :class:`GeneratorOutput`.

  Args:
    output: what the generator returned.
    num_views: V, the number of views given to it.
    token_grid: T (Q = T^3).
    grid_size: G.

  Raises:
    ValueError: naming the first field that does not match.
  """
  if not isinstance(output, GeneratorOutput):
    raise ValueError(f"the generator must return a GeneratorOutput, got "
                     f"{type(output).__name__}")
  num_tokens = token_grid ** 3

  def floating(name, value, shape):
    if not isinstance(value, torch.Tensor) or not value.dtype.is_floating_point:
      raise ValueError(f"output.{name} must be a floating-point torch.Tensor")
    if len(value.shape) != len(shape) or any(
        want is not None and want != got for want, got in zip(shape, value.shape)):
      spec = tuple("*" if s is None else s for s in shape)
      raise ValueError(f"output.{name} must have shape {spec}, got {tuple(value.shape)}")

  floating("token_features", output.token_features, (num_views, num_tokens, None))
  floating("occupancy_logits", output.occupancy_logits, (grid_size,) * 3)
  if output.evidence is not None:
    floating("evidence", output.evidence, (num_views, num_tokens))
  elif output.attention_logits is not None:
    logits = output.attention_logits
    rank = logits.dim() if isinstance(logits, torch.Tensor) else 0
    floating("attention_logits", logits,
             (num_views,) + (None,) * (rank - 3) + (num_tokens, None) if rank in (4, 5)
             else (num_views, None, num_tokens, None))
    if output.patch_start is None or output.patch_end is None:
      raise ValueError("output.patch_start and output.patch_end are required with "
                       "attention_logits")
  else:
    raise ValueError("output must carry evidence or attention_logits")
