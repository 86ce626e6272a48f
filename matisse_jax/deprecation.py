"""Deprecated names and argument forms: one helper for all of them.

A deprecated form keeps working for one release with a ``DeprecationWarning``
that says what replaces it. :func:`warn` issues it; :func:`moved_names` gives
a module the ``__getattr__`` of names that moved elsewhere (loaded from
their new home on first use, so the old import stays light), in the style of
optax's ``deprecation_getattr``. The library and its extensions (``bridges``)
use these and nothing else for deprecations (``tests/core/test_api.py``).
"""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable, Mapping

REMOVAL = "removed in the next release"


def warn(old: str, instead: str, *, stacklevel: int = 2) -> None:
  """Issues ``"{old} is deprecated: {instead} ({REMOVAL})"`` as a DeprecationWarning.

  Args:
    old: the deprecated name or form, e.g. ``"planner_config(grid_size=...)"``.
    instead: what to do instead, e.g. ``"use matisse_jax.look_at"``.
    stacklevel: as ``warnings.warn``'s, counted from the function that calls
      ``warn`` (2: that function's caller).
  """
  warnings.warn(f"{old} is deprecated: {instead} ({REMOVAL})", DeprecationWarning,
                stacklevel=stacklevel + 1)


def moved_names(module: str, moved: Mapping[str, str]) -> Callable[[str], object]:
  """A module ``__getattr__`` for names that moved: ``name -> new module``.

  ``module.__getattr__ = moved_names("matisse_jax", {"fit_plateau":
  "matisse_jax.sim.keyframes"})`` makes ``matisse_jax.fit_plateau`` warn and
  return ``matisse_jax.sim.keyframes.fit_plateau``; any other missing name
  raises AttributeError as usual.
  """

  def __getattr__(name: str):
    if name in moved:
      warn(f"{module}.{name}", f"import it from {moved[name]}")
      return getattr(importlib.import_module(moved[name]), name)
    raise AttributeError(f"module {module!r} has no attribute {name!r}")

  return __getattr__
