"""Evidential uncertainty and information gain (paper Def. 2 and Theorem 3).

All functions are elementwise or reduce only the last (token) axis, so they
broadcast over any leading batch axes (objects, candidates, configurations).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
import numpy as np

from matisse_jax import _checks


def _as_array(x):
  """Lists and tuples become NumPy arrays; arrays, scalars and tracers pass through."""
  return np.asarray(x) if isinstance(x, (list, tuple)) else x


def _check_broadcast(**arrays) -> None:
  try:
    jnp.broadcast_shapes(*(jnp.shape(v) for v in arrays.values()))
  except ValueError:
    shapes = ", ".join(f"{k} {jnp.shape(v)}" for k, v in arrays.items())
    raise ValueError(f"shapes do not broadcast: {shapes}") from None


def _check_alpha_evidence(accumulated, alpha) -> None:
  _checks.check_floating("accumulated", accumulated)
  _checks.check_finite("accumulated", accumulated)
  _checks.check_nonnegative("accumulated", accumulated)
  _checks.check_finite("alpha", alpha)
  _checks.check_positive("alpha", alpha)


def evidential_uncertainty(accumulated: ArrayLike, alpha: ArrayLike) -> jax.Array:
  """Token uncertainty ``U = alpha / (alpha + E)``, in (0, 1].

  Args:
    accumulated: [...] float accumulated evidence E[q] >= 0.
    alpha: [...] prior pseudo-evidence (> 0), broadcast against ``accumulated``.

  Returns:
    [...] float uncertainty (the broadcast shape), 1 where E = 0.
  """
  accumulated, alpha = _as_array(accumulated), _as_array(alpha)
  _check_alpha_evidence(accumulated, alpha)
  _check_broadcast(accumulated=accumulated, alpha=alpha)
  return _uncertainty(accumulated, alpha)


@jax.jit
def _uncertainty(accumulated, alpha):
  return alpha / (alpha + jnp.asarray(accumulated))


def token_information_gain(accumulated: ArrayLike, candidate_evidence: ArrayLike, alpha: ArrayLike,
                           dim: ArrayLike) -> jax.Array:
  """Exact per-token information gain of a candidate view (Theorem 3).

  ``IG = dim / 2 * log(1 + M_c / (alpha + E))``, computed with ``log1p``.

  Args:
    accumulated: [...] float accumulated evidence E[q] >= 0.
    candidate_evidence: [...] float candidate evidence M_c[q] >= 0.
    alpha: [...] prior pseudo-evidence (> 0).
    dim: feature dimension d: a positive Python int, or a positive array
      broadcast against the other arguments.

  Returns:
    [...] float information gain (the broadcast shape), >= 0.
  """
  accumulated, alpha = _as_array(accumulated), _as_array(alpha)
  candidate_evidence, dim = _as_array(candidate_evidence), _as_array(dim)
  _check_alpha_evidence(accumulated, alpha)
  _checks.check_floating("candidate_evidence", candidate_evidence)
  _checks.check_finite("candidate_evidence", candidate_evidence)
  _checks.check_nonnegative("candidate_evidence", candidate_evidence)
  if isinstance(dim, (int, np.integer)):
    dim = _checks.check_static_int("dim", dim, minimum=1)
  else:
    _checks.check_finite("dim", dim)
    _checks.check_positive("dim", dim)
  _check_broadcast(accumulated=accumulated, candidate_evidence=candidate_evidence,
                   alpha=alpha, dim=dim)
  accumulated = jnp.asarray(accumulated)
  candidate_evidence = jnp.asarray(candidate_evidence)
  return 0.5 * dim * jnp.log1p(candidate_evidence / (alpha + accumulated))


def view_information_gain(uncertainty: ArrayLike, visible: ArrayLike,
                          occupied: ArrayLike) -> jax.Array:
  """First-order view gain ``IG_hat = sum over occupied, visible tokens of U``.

  The binary-visibility approximation of Theorem 3 (docs/math.md); the
  last axis is the token axis and is reduced, the others broadcast.

  Args:
    uncertainty: [..., Q] float token uncertainty U[q].
    visible: [..., Q] bool, True for the tokens visible from the candidate.
    occupied: [..., Q] bool, True for the occupied tokens.

  Returns:
    [...] float gain (the broadcast batch shape).
  """
  uncertainty, visible, occupied = map(_as_array, (uncertainty, visible, occupied))
  _checks.check_floating("uncertainty", uncertainty)
  _checks.check_bool("visible", visible)
  _checks.check_bool("occupied", occupied)
  for name, value in (("uncertainty", uncertainty), ("visible", visible),
                      ("occupied", occupied)):
    if jnp.ndim(value) < 1:
      raise ValueError(f"{name} must have shape [..., Q], got {jnp.shape(value)}")
  _check_broadcast(uncertainty=uncertainty, visible=visible, occupied=occupied)
  uncertainty = jnp.asarray(uncertainty)
  mask = jnp.logical_and(visible, occupied)
  return jnp.sum(jnp.where(mask, uncertainty, 0), axis=-1)
