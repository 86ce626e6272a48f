"""Argument checks at the public API boundary.

Shape and dtype checks always run (shapes are static, also under ``jit``).
Value checks (finiteness, signs) only run on concrete inputs and are skipped
while tracing, so that every public function can be wrapped in ``jax.jit`` or
``jax.vmap``; inside a trace, degenerate inputs give defined results instead.
"""

from __future__ import annotations

from collections.abc import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np


def check_type(name: str, value, types) -> None:
  """Raises ValueError unless ``value`` is an instance of ``types`` (a type or a tuple)."""
  if not isinstance(value, types):
    expected = " or ".join(t.__name__ for t in (types if isinstance(types, tuple) else (types,)))
    raise ValueError(f"{name} must be a {expected}, got {type(value).__name__}")


def check_choice(name: str, value, choices) -> None:
  """Raises ValueError unless ``value`` is one of ``choices``."""
  if value not in choices:
    raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")


def is_concrete(*values) -> bool:
  """True when no leaf of ``values`` is a tracer (its value can be read)."""
  leaves = jax.tree_util.tree_leaves(values)
  return not any(isinstance(leaf, jax.core.Tracer) for leaf in leaves)


def check_rank(name: str, x, rank: int) -> None:
  if jnp.ndim(x) != rank:
    raise ValueError(f"{name} must have rank {rank}, got shape {jnp.shape(x)}")


def check_shape(name: str, x, shape: Sequence[int | str | None]) -> None:
  """Checks ``x.shape`` against ``shape``; ``None`` and named (str) entries match any size.

  Named entries only label the axis in the message: ``("O", "Q", 3)`` reads
  ``[O, Q, 3]``. A ``chex.assert_shape`` that raises ValueError.
  """
  x = x if hasattr(x, "shape") else np.asarray(x)  # chex reads a list as several inputs
  expected = tuple(want if isinstance(want, int) else None for want in shape)
  spec = ", ".join("*" if s is None else str(s) for s in shape)
  chex.assert_shape(x, expected, exception_type=ValueError,
                    custom_message=f"{name} must have shape [{spec}], got {tuple(x.shape)}")


def check_floating(name: str, x) -> None:
  if not jnp.issubdtype(jnp.result_type(x), jnp.floating):
    raise ValueError(f"{name} must be a floating-point array, got dtype {jnp.result_type(x)}")


def check_integer(name: str, x) -> None:
  if not jnp.issubdtype(jnp.result_type(x), jnp.integer):
    raise ValueError(f"{name} must be an integer array, got dtype {jnp.result_type(x)}")


def check_bool(name: str, x) -> None:
  if jnp.result_type(x) != jnp.bool_:
    raise ValueError(f"{name} must be a boolean array, got dtype {jnp.result_type(x)}")


def check_finite(name: str, x) -> None:
  if is_concrete(x) and not np.all(np.isfinite(np.asarray(x))):
    raise ValueError(f"{name} must be finite (no NaN or inf)")


def check_positive(name: str, x) -> None:
  if is_concrete(x) and not np.all(np.asarray(x) > 0):
    raise ValueError(f"{name} must be > 0, got {np.asarray(x)}")


def check_nonnegative(name: str, x) -> None:
  if is_concrete(x):
    values = np.asarray(x)
    if np.any(np.isnan(values)) or np.any(values < 0):
      raise ValueError(f"{name} must be >= 0 (and not NaN)")


def check_lam(x) -> None:
  """The exploration strength: ``lam`` in [0, 1] (checked when concrete)."""
  check_in_range("lam", x, 0.0, 1.0, include_low=True)


def check_gamma(x) -> None:
  """The search discount: ``gamma`` in (0, 1] (checked when concrete)."""
  check_in_range("gamma", x, 0.0, 1.0, include_low=False)


def check_in_range(name: str, x, low: float, high: float, *, include_low: bool) -> None:
  """Raises ValueError unless every value of ``x`` lies in ``[low, high]`` (or ``(low, high]``)."""
  if not is_concrete(x):
    return
  values = np.asarray(x)
  above = values >= low if include_low else values > low
  if not np.all(above & (values <= high)):
    bracket = "[" if include_low else "("
    shown = float(values) if values.ndim == 0 else values
    raise ValueError(f"{name} must lie in {bracket}{low:g}, {high:g}], got {shown}")


def check_static_int(name: str, value, *, minimum: int) -> int:
  """Checks a static (Python) integer option such as a depth or a count."""
  if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
    raise ValueError(f"{name} must be a Python int, got {type(value).__name__}")
  if value < minimum:
    raise ValueError(f"{name} must be >= {minimum}, got {value}")
  return int(value)


def check_real_scalar(name: str, value):
  """A rank-0 real (float or int, not bool) finite value, e.g. a sweepable float."""
  value = jnp.asarray(value)
  if jnp.ndim(value) != 0:
    raise ValueError(f"{name} must be a scalar (vmap over batches), got shape "
                     f"{jnp.shape(value)}")
  if value.dtype == jnp.bool_ or not (jnp.issubdtype(value.dtype, jnp.floating)
                                      or jnp.issubdtype(value.dtype, jnp.integer)):
    raise ValueError(f"{name} must be a real number, got dtype {value.dtype}")
  check_finite(name, value)
  return value
