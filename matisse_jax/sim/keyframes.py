"""Keyframe selection from a posed frame sequence, against Stream3D's sequential memory.

Both methods run on the :class:`~matisse_jax.sim.SceneArrays` of a frame
sequence (the candidates are the frames, see
:func:`matisse_jax.sim.trajectory.trajectory_scene`):

* :func:`greedy_keyframes` (Matisse-G): the unselected frames are the
  candidate set; frames are selected without replacement by
  ``IG_scene(c) * w(c; S)`` (one :func:`~matisse_jax.run_episode` with
  ``planner="matisse-g"``) and the reconstruction after ``n`` keyframes
  carves those ``n`` frames. The occupancy-stability rule gives the stop.
* :func:`sequential_keyframes` (Stream3D): the frames are processed in
  order by the evidence memory (depth D); after ``t`` frames the memory
  votes ``K`` frames and the reconstruction carves those ``K``.

Both report the reconstruction metrics against the number of views (frames
selected, or frames processed), and :func:`fit_plateau` fits the
exponential plateau ``c(n) = c_inf + (c_0 - c_inf) exp(-(n - n_0) / tau)``
to a curve with optax and reads off the views to the plateau.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from matisse_jax import _checks
from matisse_jax.config import PlannerConfig
from matisse_jax.episode import run_episode
from matisse_jax.memory import EvidenceMemory
from matisse_jax.memory import memory_init
from matisse_jax.memory import memory_update
from matisse_jax.memory import memory_vote
from matisse_jax.scene_arrays import SceneArrays
from matisse_jax.sim.metrics import frames_metrics
from matisse_jax.sim.metrics import metrics_per_view

PLATEAU_TOLERANCE = 0.05
"""A curve is on its plateau once less than this share of its total drop is left."""


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class KeyframeCurve:
  """Reconstruction quality against the number of views (a pytree).

  F = number of steps of the curve (frames of the sequence for the
  sequential baseline, the view budget for greedy selection).

  Attributes:
    views: [F] int32 the frame added at each step (greedy: the selected
      keyframes in order; sequential: the frame processed), -1 after the end.
    num_views: [] int32 steps with a view.
    stop: [] int32 views at which occupancy stability (``tau_occ``) stops
      the selection (greedy), or ``num_views`` (sequential).
    selected: [F, K] int32 frames the reconstruction at each step carves
      (sequential: the memory's vote, -1 padded; greedy: K = F, the
      keyframes so far).
    chamfer_mm: [F] float32 mean Chamfer distance over the objects, NaN
      after the end.
    iou: [F] float32 mean IoU, NaN after the end.
    coverage: [F] float32 mean coverage, NaN after the end.
  """

  views: jax.Array
  num_views: jax.Array
  stop: jax.Array
  selected: jax.Array
  chamfer_mm: jax.Array
  iou: jax.Array
  coverage: jax.Array


@functools.partial(jax.jit, static_argnames=("memory_depth", "num_keyframes", "max_points"))
def _sequential(arrays: SceneArrays, memory_depth: int, num_keyframes: int, max_points: int):
  num_frames, num_objects = arrays.num_candidates, arrays.num_objects
  # One memory over the tokens of every object: one vote for the whole scene.
  tokens = num_objects * arrays.num_tokens
  evidence = arrays.evidence.reshape(num_frames, 1, tokens)
  evidence = jnp.where(arrays.valid[:, None, None], evidence, 0.0)

  def step(memory: EvidenceMemory, frame):
    memory = memory_update(memory, evidence[frame], frame[None])
    selected = memory_vote(memory, num_keyframes, num_frames=num_frames)
    return memory, (selected, frames_metrics(arrays, selected, max_points=max_points))

  frames = jnp.arange(num_frames, dtype=jnp.int32)
  _, (selected, (chamfer, iou, coverage)) = jax.lax.scan(
      step, memory_init(tokens, memory_depth), frames)
  return selected, chamfer, iou, coverage


def sequential_keyframes(arrays: SceneArrays, *, memory_depth: int = 5, num_keyframes: int = 8,
                         max_points: int = 4096) -> KeyframeCurve:
  """Stream3D's sequential baseline: every frame in order through the memory.

  After frame ``t`` has been inserted (``memory_update``, depth D), the memory
  votes ``K`` frames (``memory_vote``) and the reconstruction carves exactly
  those frames; invalid frames add no evidence.

  Args:
    arrays: the :class:`~matisse_jax.sim.SceneArrays` of a frame sequence.
    memory_depth: D (Stream3D: 5).
    num_keyframes: K (Stream3D: 8).
    max_points: static bound on reconstruction points per object (metrics).

  Returns:
    A :class:`KeyframeCurve` with ``F`` steps: step ``t`` is after ``t + 1``
    frames processed.
  """
  _check_arrays(arrays)
  memory_depth = _checks.check_static_int("memory_depth", memory_depth, minimum=1)
  num_keyframes = _checks.check_static_int("num_keyframes", num_keyframes, minimum=1)
  max_points = _checks.check_static_int("max_points", max_points, minimum=1)
  selected, chamfer, iou, coverage = _sequential(arrays, memory_depth, num_keyframes,
                                                 max_points)
  num_frames = jnp.int32(arrays.num_candidates)
  return KeyframeCurve(views=jnp.arange(arrays.num_candidates, dtype=jnp.int32),
                       num_views=num_frames, stop=num_frames, selected=selected,
                       chamfer_mm=chamfer, iou=iou, coverage=coverage)


def greedy_keyframes(arrays: SceneArrays, config: PlannerConfig, *, initial_frame: int = 0,
                     max_points: int = 4096) -> KeyframeCurve:
  """Matisse-G keyframe selection: frames chosen without replacement by score.

  The selection always runs the whole ``config.budget`` (so the curve covers
  every budget); ``stop`` is where the occupancy-stability rule with
  ``config.tau_occ`` would have ended it (the first step whose change
  ``Delta`` falls below ``tau_occ`` for every object, after a previous
  reconstruction exists).

  Args:
    arrays: the :class:`~matisse_jax.sim.SceneArrays` of a frame sequence.
    config: a :class:`~matisse_jax.PlannerConfig` with scalar leaves;
      ``budget`` is the most keyframes to select (<= F).
    initial_frame: index of the first keyframe (a valid frame).
    max_points: static bound on reconstruction points per object (metrics).

  Returns:
    A :class:`KeyframeCurve` with ``config.budget`` steps.
  """
  _check_arrays(arrays)
  _checks.check_type("config", config, PlannerConfig)
  if config.budget > arrays.num_candidates:
    raise ValueError(f"config.budget ({config.budget}) must be <= the number of frames "
                     f"({arrays.num_candidates})")
  max_points = _checks.check_static_int("max_points", max_points, minimum=1)
  unstoppable = dataclasses.replace(config, tau_occ=jnp.zeros_like(config.tau_occ))
  result = run_episode(arrays, unstoppable, initial_view=initial_frame, planner="matisse-g")
  per_view = metrics_per_view(arrays, result.views, updated=result.updated,
                              max_points=max_points, masks=False)
  steps = jnp.arange(config.budget)
  selected = jnp.where(steps[None, :] <= steps[:, None], result.views[None, :], -1)
  stable = (steps >= 1) & (steps < result.num_views) & jnp.all(
      result.deltas < config.tau_occ, axis=1)
  stop = jnp.where(jnp.any(stable), jnp.argmax(stable) + 1, result.num_views)
  return KeyframeCurve(views=result.views, num_views=result.num_views,
                       stop=stop.astype(jnp.int32), selected=selected, **per_view)


def _check_arrays(arrays):
  _checks.check_type("arrays", arrays, SceneArrays)


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class PlateauFit:
  """An exponential plateau ``c(n) = plateau + (initial - plateau) exp(-(n - n_0) / scale)``.

  Attributes:
    initial: [] ``c(n_0)``, the fitted value at the first view.
    plateau: [] ``c_inf``, the fitted limit.
    scale: [] ``tau`` (views), the decay length.
    first_view: [] ``n_0``, the first view count of the curve.
    views_to_plateau: [] int32, the first view count ``n`` at which less than
      ``tolerance`` of the fitted drop ``initial - plateau`` is left:
      ``n_0 + ceil(tau * ln(1 / tolerance))`` (``n_0`` when the fit does not
      decrease).
    rms_error: [] root-mean-square residual of the fit (units of the data).
  """

  initial: jax.Array
  plateau: jax.Array
  scale: jax.Array
  first_view: jax.Array
  views_to_plateau: jax.Array
  rms_error: jax.Array

  def __call__(self, views) -> jax.Array:
    """The fitted curve at ``views``."""
    decay = jnp.exp(-(jnp.asarray(views, jnp.float32) - self.first_view) / self.scale)
    return self.plateau + (self.initial - self.plateau) * decay


@functools.partial(jax.jit, static_argnames=("steps",))
def _fit_plateau(views, values, mask, steps, learning_rate, tolerance):
  weight = mask.astype(jnp.float32)
  count = jnp.maximum(jnp.sum(weight), 1.0)
  first_view = jnp.min(jnp.where(mask, views, jnp.inf))
  last_view = jnp.max(jnp.where(mask, views, -jnp.inf))
  # Fit in units of the data's spread, so one learning rate suits any curve.
  shift = jnp.sum(weight * values) / count
  spread = jnp.sqrt(jnp.sum(weight * (values - shift) ** 2) / count)
  spread = jnp.where(spread > 0, spread, 1.0)
  y = (values - shift) / spread
  first_value = y[jnp.argmin(jnp.where(mask, views, jnp.inf))]
  last_value = y[jnp.argmax(jnp.where(mask, views, -jnp.inf))]
  span = jnp.maximum(last_view - first_view, 1.0)
  params = dict(plateau=last_value, drop=first_value - last_value,
                log_scale=jnp.log(span / 4.0))

  def model(p, n):
    return p["plateau"] + p["drop"] * jnp.exp(-(n - first_view) / jnp.exp(p["log_scale"]))

  def loss(p):
    return jnp.sum(weight * (model(p, views) - y) ** 2) / count

  optimizer = optax.adam(learning_rate)

  def step(carry, _):
    p, state = carry
    grads = jax.grad(loss)(p)
    updates, state = optimizer.update(grads, state, p)
    return (optax.apply_updates(p, updates), state), None

  (params, _), _ = jax.lax.scan(step, (params, optimizer.init(params)), None, length=steps)
  scale = jnp.exp(params["log_scale"])
  plateau = shift + spread * params["plateau"]
  initial = plateau + spread * params["drop"]
  to_plateau = first_view + jnp.ceil(scale * jnp.log(1.0 / tolerance))
  to_plateau = jnp.where(params["drop"] > 0, to_plateau, first_view).astype(jnp.int32)
  rms = spread * jnp.sqrt(loss(params))
  return PlateauFit(initial=initial, plateau=plateau, scale=scale, first_view=first_view,
                    views_to_plateau=to_plateau, rms_error=rms)


def fit_plateau(views, values, *, mask=None, steps: int = 3000, learning_rate: float = 0.05,
                tolerance: float = PLATEAU_TOLERANCE) -> PlateauFit:
  """Least-squares exponential-plateau fit of a curve, with optax's Adam.

  The model is ``c(n) = c_inf + (c_0 - c_inf) exp(-(n - n_0) / tau)`` with
  ``n_0`` the first view count; ``c_inf``, ``c_0 - c_inf`` and ``log tau``
  are fitted in standardized units from the curve's last value, its drop
  and a quarter of its span. Jit-compiled; ``vmap`` over curves works.

  Args:
    views: [F] view counts (x).
    values: [F] the metric (y), e.g. Chamfer distance in mm.
    mask: optional [F] bool, the points to fit (default: finite values).
    steps: static number of Adam steps.
    learning_rate: Adam learning rate (standardized units).
    tolerance: share of the drop left at the plateau (``0 < tolerance < 1``).

  Returns:
    A :class:`PlateauFit`.
  """
  views = jnp.asarray(views, jnp.float32)
  values = jnp.asarray(values, jnp.float32)
  _checks.check_shape("views", views, (None,))
  _checks.check_shape("values", values, views.shape)
  finite = jnp.isfinite(values) & jnp.isfinite(views)
  mask = finite if mask is None else jnp.asarray(mask) & finite
  _checks.check_bool("mask", mask)
  _checks.check_shape("mask", mask, views.shape)
  steps = _checks.check_static_int("steps", steps, minimum=1)
  if not 0 < tolerance < 1:
    raise ValueError(f"tolerance must lie in (0, 1), got {tolerance}")
  if not learning_rate > 0:
    raise ValueError(f"learning_rate must be > 0, got {learning_rate}")
  if _checks.is_concrete(mask) and int(np.sum(np.asarray(mask))) < 3:
    raise ValueError("fit_plateau needs at least 3 finite points")
  return _fit_plateau(views, jnp.where(mask, values, 0.0), mask, steps, learning_rate,
                      tolerance)


def _curve_record(curve: KeyframeCurve, fit: PlateauFit) -> dict:
  count = int(curve.num_views)
  return dict(
      views=[int(v) for v in np.asarray(curve.views)[:count]],
      stop=int(curve.stop),
      **{name: [float(v) for v in np.asarray(getattr(curve, name))[:count]]
         for name in ("chamfer_mm", "iou", "coverage")},
      fit=dict(initial=float(fit.initial), plateau=float(fit.plateau), scale=float(fit.scale),
               views_to_plateau=int(fit.views_to_plateau), rms_error=float(fit.rms_error)))


def keyframe_report(arrays: SceneArrays, config: PlannerConfig, *, initial_frame: int = 0,
                    memory_depth: int = 5, num_keyframes: int = 8) -> dict:
  """Both methods on one frame sequence, with their Chamfer plateau fits (host side).

  Returns:
    ``{"matisse-g": record, "sequential": record}``; each record holds
    ``views``, ``stop``, the per-view ``chamfer_mm``, ``iou`` and ``coverage``
    lists (entry ``n - 1`` is after ``n`` views) and ``fit`` (the
    :class:`PlateauFit` of the Chamfer curve as floats).
  """
  greedy = greedy_keyframes(arrays, config, initial_frame=initial_frame)
  sequential = sequential_keyframes(arrays, memory_depth=memory_depth,
                                    num_keyframes=num_keyframes)
  report = {}
  for name, curve in (("matisse-g", greedy), ("sequential", sequential)):
    views = np.arange(1, int(curve.num_views) + 1)
    fit = fit_plateau(views, np.asarray(curve.chamfer_mm)[:views.size])
    report[name] = _curve_record(curve, fit)
  return report
