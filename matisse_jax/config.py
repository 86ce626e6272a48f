"""Planner configuration: sweepable floats as array leaves, sizes static."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from matisse_jax import _checks
from matisse_jax import deprecation


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class PlannerConfig:
  """Hyperparameters of the planner.

  The float fields are array leaves, so a batch of configurations (leading
  axes on every float field) can be ``vmap``-ed over in one compiled call. The
  size fields are static: changing one compiles a new program.

  Attributes:
    alpha: [...] prior strength of the Gaussian token model (> 0).
    lam: [...] exploration strength lambda in [0, 1]; ``w = 1 - lam * exp(...)``.
    ell: [...] exploration length scale (metres, or radians for ``angular``).
    gamma: [...] discount of the receding-horizon search, in (0, 1].
    tau_occ: [...] occupancy-stability threshold for termination.
    memory_depth: static D, evidence slots kept per token.
    num_selected: static K, views returned by the memory vote.
    horizon: static L, depth of the receding-horizon search.
    budget: static number of views per episode (the first one included).

  The scene's sizes (grid and token edges) and its pose metric are the
  scene's own (:class:`~matisse_jax.PlanningScene`), not configuration.
  """

  alpha: jax.Array  # []
  lam: jax.Array  # []
  ell: jax.Array  # []
  gamma: jax.Array  # []
  tau_occ: jax.Array  # []
  memory_depth: int = dataclasses.field(default=5, metadata=dict(static=True))
  num_selected: int = dataclasses.field(default=8, metadata=dict(static=True))
  horizon: int = dataclasses.field(default=4, metadata=dict(static=True))
  budget: int = dataclasses.field(default=5, metadata=dict(static=True))

  @property
  def batch_shape(self) -> tuple[int, ...]:
    return jnp.shape(self.alpha)


DEFAULT_LAM = 0.75
"""The exploration strength lambda (not given in the paper), chosen by
``matisse sweep --grid lam=0,0.25,0.5,0.75,1`` with Matisse-G on the 30
single-object and the 12 tabletop development scenes (3 seeds, geometric
stand-in): 0.75 has the lowest Chamfer distance relative to each setting's
best, averaged over both settings (1.6% above the best on single objects,
the best on tabletops; lam = 0 is 16% worse on tabletops)."""


DEFAULT_TAU_OCC = 0.1
"""The paper's occupancy-stability threshold (0 turns termination off)."""


def planner_config(
    *,
    alpha: ArrayLike = 1.0,
    lam: ArrayLike = DEFAULT_LAM,
    ell: ArrayLike = 0.5,
    gamma: ArrayLike = 0.9,
    tau_occ: ArrayLike = DEFAULT_TAU_OCC,
    memory_depth: int = 5,
    num_selected: int = 8,
    horizon: int = 4,
    budget: int = 5,
    **deprecated,
) -> PlannerConfig:
  """Builds a checked :class:`PlannerConfig` (paper defaults, Table 6).

  ``lam`` is not given in the paper; :data:`DEFAULT_LAM` was chosen by a
  sweep on the development sets (see the constant). Float arguments may be
  arrays of one common shape (a batch of configurations for ``vmap``).

  Returns:
    A :class:`PlannerConfig` whose float leaves are float32 arrays.
  """
  floats = dict(alpha=alpha, lam=lam, ell=ell, gamma=gamma, tau_occ=tau_occ)
  floats = {k: jnp.asarray(v, jnp.float32) for k, v in floats.items()}
  shapes = {jnp.shape(v) for v in floats.values()}
  if len(shapes) != 1:
    raise ValueError(f"alpha, lam, ell, gamma, tau_occ must share one shape, got "
                     f"{ {k: jnp.shape(v) for k, v in floats.items()} }")
  for name, value in floats.items():
    _checks.check_finite(name, value)
  _checks.check_positive("alpha", floats["alpha"])
  _checks.check_positive("ell", floats["ell"])
  _checks.check_nonnegative("tau_occ", floats["tau_occ"])
  _checks.check_lam(floats["lam"])
  _checks.check_gamma(floats["gamma"])
  _checks.check_static_int("memory_depth", memory_depth, minimum=1)
  _checks.check_static_int("num_selected", num_selected, minimum=1)
  _checks.check_static_int("horizon", horizon, minimum=1)
  _checks.check_static_int("budget", budget, minimum=1)
  _warn_scene_options(deprecated)
  return PlannerConfig(**floats, memory_depth=memory_depth, num_selected=num_selected,
                       horizon=horizon, budget=budget)


_SCENE_OPTIONS = ("grid_size", "token_grid", "metric")


def _warn_scene_options(options: dict) -> None:
  unknown = sorted(set(options) - set(_SCENE_OPTIONS))
  if unknown:
    raise TypeError(f"planner_config() got unexpected keyword arguments {unknown}")
  if options:
    deprecation.warn(f"planner_config({', '.join(sorted(options))}=...)",
                     "ignored, the grid sizes and the pose metric are the scene's", stacklevel=3)


def check_scalar_config(config) -> None:
  """Raises ValueError unless ``config`` is one unbatched :class:`PlannerConfig`."""
  _checks.check_type("config", config, PlannerConfig)
  if config.batch_shape != ():
    raise ValueError(f"config must be one configuration (vmap over batched ones), got float "
                     f"leaves of shape {config.batch_shape}")
