"""Meta's SAM 3D Objects model code, imported without the package ``__init__``s that need CUDA.

The PyPI package ``sam3d`` (0.1.2, the ``sam3d-code`` extra) vendors Meta's
``sam3d_objects`` under ``sam3d/third_party/meta/``, without weights. Its
model modules need only torch, loguru, omegaconf, optree and astor, but two
package ``__init__``s on the way to them do not import here:

* ``sam3d_objects/__init__.py`` runs ``import sam3d_objects.init``, a module
  the vendored copy does not ship (unless ``LIDRA_SKIP_INIT`` is set);
* ``sam3d_objects/model/backbone/tdfy_dit/models/__init__.py`` imports the
  structured-latent models, whose sparse modules import ``spconv`` (a CUDA
  extension).

:func:`import_module` registers those two packages in ``sys.modules`` as
empty packages whose ``__path__`` is the vendored directory, so that
``import sam3d_objects.model.backbone.tdfy_dit.models.mot_sparse_structure_flow``
finds the real file while neither ``__init__`` runs; every other package and
module is Meta's file, imported normally. ``dino.py`` imports
``torchvision.transforms.Normalize`` and never uses it; when torchvision
cannot be imported (the PyPI torchvision wheels do not load with the CPU
torch build this project pins), that one module is imported with a
placeholder ``torchvision.transforms`` whose ``Normalize`` raises, and the
placeholder is removed from ``sys.modules`` afterwards.

A full SAM 3D install (``sam3d_objects`` importable on its own, with spconv
and the rest) is used as it is: nothing is registered then.

Meta's modules log through loguru at INFO level on import and on every
model build; :func:`import_module` disables loguru for ``sam3d_objects``
(``loguru.logger.enable("sam3d_objects")`` turns it back on).
"""

from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import sys
import types
from pathlib import Path

PACKAGE = "sam3d_objects"
# Packages whose __init__ cannot run without CUDA extensions (see the module docstring).
_SKIPPED_INITS = ("", "model.backbone.tdfy_dit.models")
_TORCHVISION_USERS = ("model.backbone.dit.embedder.dino",)


class SAM3DCodeMissing(ImportError):
  """Meta's model code (the ``sam3d`` package and the modules it imports) is not installed."""


def _installed_separately() -> bool:
  module = sys.modules.get(PACKAGE)
  if module is not None:
    return not getattr(module, "_matisse_vendored", False)
  return importlib.util.find_spec(PACKAGE) is not None


def vendored_root() -> Path:
  """The directory of the vendored ``sam3d_objects`` package inside ``sam3d``.

  Raises:
    SAM3DCodeMissing: when the ``sam3d`` package is not installed.
  """
  spec = importlib.util.find_spec("sam3d")  # finds the package without importing it
  if spec is None or not spec.submodule_search_locations:
    raise SAM3DCodeMissing("Meta's SAM 3D Objects code is not installed: pip install "
                           "'matisse_jax[sam3d-code]' (the PyPI package sam3d vendors it)")
  root = Path(list(spec.submodule_search_locations)[0]) / "third_party" / "meta" / PACKAGE
  if not (root / "model").is_dir():
    raise SAM3DCodeMissing(f"the sam3d package at {root.parent} does not vendor {PACKAGE}")
  return root


def _register_package(name: str, path: Path) -> None:
  spec = importlib.machinery.ModuleSpec(name, loader=None, is_package=True)
  spec.submodule_search_locations = [str(path)]
  module = importlib.util.module_from_spec(spec)
  module._matisse_vendored = True
  sys.modules[name] = module


def _register_vendored() -> None:
  if PACKAGE in sys.modules:
    return
  root = vendored_root()
  for relative in _SKIPPED_INITS:
    name = PACKAGE + ("." + relative if relative else "")
    _register_package(name, root.joinpath(*relative.split(".")) if relative else root)


def _torchvision_importable() -> bool:
  try:
    importlib.import_module("torchvision.transforms")
  except Exception:  # pylint: disable=broad-except  # a broken wheel raises RuntimeError
    for name in [n for n in sys.modules if n == "torchvision" or n.startswith("torchvision.")]:
      del sys.modules[name]
    return False
  return True


def _import_with_placeholder_torchvision(name: str) -> types.ModuleType:
  def unavailable(*args, **kwargs):
    raise SAM3DCodeMissing("torchvision is not importable here; this placeholder only lets "
                           "dino.py import (it never calls Normalize)")

  torchvision = types.ModuleType("torchvision")
  transforms = types.ModuleType("torchvision.transforms")
  transforms.Normalize = unavailable
  torchvision.transforms = transforms
  sys.modules.update({"torchvision": torchvision, "torchvision.transforms": transforms})
  try:
    return importlib.import_module(name)
  finally:
    del sys.modules["torchvision"], sys.modules["torchvision.transforms"]


def import_module(relative: str) -> types.ModuleType:
  """Imports ``sam3d_objects.<relative>`` from the vendored copy (or a full install).

  Args:
    relative: the module path below ``sam3d_objects``, e.g.
      ``"model.backbone.generator.shortcut.model"``.

  Returns:
    Meta's module.

  Raises:
    SAM3DCodeMissing: when ``sam3d`` or a module the vendored code imports
      (loguru, omegaconf, optree, astor) is missing, naming it.
  """
  name = f"{PACKAGE}.{relative}"
  if name in sys.modules:
    return sys.modules[name]
  try:
    from loguru import logger  # pylint: disable=import-outside-toplevel
  except ModuleNotFoundError as error:
    raise SAM3DCodeMissing("Meta's SAM 3D code needs loguru: pip install "
                           "'matisse_jax[sam3d-code]'") from error
  logger.disable(PACKAGE)
  if not _installed_separately():
    _register_vendored()
  try:
    if relative in _TORCHVISION_USERS and not _torchvision_importable():
      return _import_with_placeholder_torchvision(name)
    return importlib.import_module(name)
  except ModuleNotFoundError as error:
    raise SAM3DCodeMissing(f"{name} needs the module {error.name!r}: pip install "
                           "'matisse_jax[sam3d-code]'") from error


def import_all() -> types.SimpleNamespace:
  """The classes of Meta's code that the SS stage uses, in one namespace.

  Returns:
    A namespace with ``ShortCut``, ``FlowMatching``, ``ClassifierFreeGuidance``,
    ``SparseStructureFlowTdfyWrapper`` (the MOT flow model),
    ``MOTModulatedTransformerCrossBlock``, ``MultiHeadAttention``, the module
    ``attention_modules`` (whose ``scaled_dot_product_attention`` the
    attention calls), ``Latent``, ``ShapePositionEmbedder``,
    ``EmbedderFuser``, ``Dino``, ``SparseStructureDecoder`` and
    ``SparseStructureDecoderTdfyWrapper``.
  """
  flow = import_module("model.backbone.tdfy_dit.models.mot_sparse_structure_flow")
  latent = import_module("model.backbone.tdfy_dit.models.mm_latent")
  modulated = import_module("model.backbone.tdfy_dit.modules.transformer.modulated")
  attention = import_module("model.backbone.tdfy_dit.modules.attention.modules")
  guidance = import_module("model.backbone.generator.classifier_free_guidance")
  shortcut = import_module("model.backbone.generator.shortcut.model")
  flow_matching = import_module("model.backbone.generator.flow_matching.model")
  fuser = import_module("model.backbone.dit.embedder.embedder_fuser")
  dino = import_module("model.backbone.dit.embedder.dino")
  vae = import_module("model.backbone.tdfy_dit.models.sparse_structure_vae")
  return types.SimpleNamespace(
      ShortCut=shortcut.ShortCut, FlowMatching=flow_matching.FlowMatching,
      ClassifierFreeGuidance=guidance.ClassifierFreeGuidance,
      SparseStructureFlowTdfyWrapper=flow.SparseStructureFlowTdfyWrapper,
      MOTModulatedTransformerCrossBlock=modulated.MOTModulatedTransformerCrossBlock,
      MultiHeadAttention=attention.MultiHeadAttention, attention_modules=attention,
      Latent=latent.Latent, ShapePositionEmbedder=latent.ShapePositionEmbedder,
      EmbedderFuser=fuser.EmbedderFuser, Dino=dino.Dino,
      SparseStructureDecoder=vae.SparseStructureDecoder,
      SparseStructureDecoderTdfyWrapper=vae.SparseStructureDecoderTdfyWrapper)
