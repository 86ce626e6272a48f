"""Candidate scoring: object-balanced scene gain, exploration factor, greedy choice.

The one-step score of a candidate ``c`` is ``s(c) = IG_scene(c) * w(c; S)``
(docs/math.md): :func:`scene_information_gain` gives the first factor
from the token visibility of ``c``, :func:`exploration_factor` the second
from the poses acquired so far, and :func:`greedy_select` the best valid
candidate.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
import numpy as np

from matisse_jax import _checks
from matisse_jax import visibility
from matisse_jax.camera import Camera

METRICS = ("euclidean", "angular")
"""The pose distances of the exploration factor (see :func:`pose_distance`)."""


def _leading_shapes(**arrays) -> tuple[int, ...]:
  """The broadcast of the leading (batch) shapes, or a ValueError naming them."""
  try:
    return np.broadcast_shapes(*(shape for shape in arrays.values()))
  except ValueError:
    raise ValueError("leading (batch) axes of " + ", ".join(arrays)
                     + f" do not broadcast: {dict(arrays)}") from None


def scene_information_gain(uncertainty: ArrayLike, visible: ArrayLike, occupied: ArrayLike,
                           active: ArrayLike) -> jax.Array:
  """Object-balanced gain: per object ``U`` summed over its visible tokens / ``|Q_i|``, averaged.

  Per object ``i``, ``IG_i = sum_{q occupied and visible} U_i[q] / |Q_i|``
  with ``|Q_i|`` the number of occupied tokens of object ``i``; the scene
  score is the mean of ``IG_i`` over the active objects that have at least
  one occupied token. An object without occupied tokens adds nothing and is
  not counted; with no counted object the score is 0 (never NaN). With
  ``U`` in (0, 1] the score lies in [0, 1].

  Leading batch axes broadcast against each other: give ``visible`` a
  leading candidate axis ([N, O, Q]) to score N candidates at once (-> [N]).

  Args:
    uncertainty: [..., O, Q] float evidential uncertainty ``U_i[q]``.
    visible: [..., O, Q] bool, which tokens the view sees.
    occupied: [..., O, Q] bool, which tokens are occupied.
    active: [..., O] bool, which objects are still active (not frozen).

  Returns:
    [...] the scene score (scalar without batch axes), in the dtype of
    ``uncertainty``.
  """
  uncertainty = jnp.asarray(uncertainty)
  visible = jnp.asarray(visible)
  occupied = jnp.asarray(occupied)
  active = jnp.asarray(active)
  _checks.check_floating("uncertainty", uncertainty)
  _checks.check_bool("visible", visible)
  _checks.check_bool("occupied", occupied)
  _checks.check_bool("active", active)
  for name, value in (("uncertainty", uncertainty), ("visible", visible),
                      ("occupied", occupied)):
    if jnp.ndim(value) < 2:
      raise ValueError(f"{name} must have shape [..., O, Q], got {jnp.shape(value)}")
  if jnp.ndim(active) < 1:
    raise ValueError(f"active must have shape [..., O], got {jnp.shape(active)}")
  tokens = uncertainty.shape[-2:]
  for name, value in (("visible", visible), ("occupied", occupied)):
    if value.shape[-2:] != tokens:
      raise ValueError(f"{name} must end in {tokens} like uncertainty, got {value.shape}")
  if active.shape[-1] != tokens[0]:
    raise ValueError(f"active must end in ({tokens[0]},) (one flag per object), "
                     f"got {active.shape}")
  _leading_shapes(uncertainty=uncertainty.shape[:-2], visible=visible.shape[:-2],
                  occupied=occupied.shape[:-2], active=active.shape[:-1])
  _checks.check_finite("uncertainty", uncertainty)

  seen = jnp.sum(jnp.where(visible & occupied, uncertainty, 0.0), axis=-1)  # [..., O]
  size = jnp.sum(occupied, axis=-1)  # [..., O]
  per_object = seen / jnp.maximum(size, 1).astype(seen.dtype)
  counted = active & (size > 0)
  total = jnp.sum(jnp.where(counted, per_object, 0.0), axis=-1)
  return total / jnp.maximum(jnp.sum(counted, axis=-1), 1).astype(total.dtype)


def _pose_distance_squared_and_angle(a, b, metric, center, *, safe_norm=False):
  if metric == "euclidean":
    diff = a - b
    return jnp.sum(diff * diff, axis=-1)
  u = a - center
  v = b - center
  cross = jnp.cross(u, v)
  # The floored norm keeps the gradient finite where u x v = 0 (the refinement's).
  sine = (jnp.sqrt(jnp.sum(cross * cross, axis=-1) + 1e-20) if safe_norm
          else jnp.linalg.norm(cross, axis=-1))
  dot = jnp.sum(u * v, axis=-1)
  # arctan2 of |u x v| and u . v is accurate at all angles, unlike arccos of
  # the normalized dot product near 0 and pi; it is 0 when u or v is zero.
  angle = jnp.arctan2(sine, dot)
  return angle * angle


def check_metric(metric, center):
  _checks.check_choice("metric", metric, METRICS)
  if metric == "angular":
    if center is None:
      raise ValueError("center is required for metric='angular'")
    center = jnp.asarray(center)
    _checks.check_floating("center", center)
    _checks.check_shape("center", center, (3,))
    _checks.check_finite("center", center)
  return center


def _check_points(name, x):
  x = jnp.asarray(x)
  _checks.check_floating(name, x)
  if jnp.ndim(x) < 1 or x.shape[-1] != 3:
    raise ValueError(f"{name} must have shape [..., 3], got {jnp.shape(x)}")
  _checks.check_finite(name, x)
  return x


def pose_distance(a: ArrayLike, b: ArrayLike, *, metric: str,
                  center: ArrayLike | None = None) -> jax.Array:
  """Distance between camera positions.

  Args:
    a: [..., 3] positions.
    b: [..., 3] positions (broadcast against ``a``).
    metric: static ``"euclidean"`` (distance between the positions) or
      ``"angular"`` (angle in radians, in [0, pi], between the directions
      from ``center`` to the positions; 0 when a position equals ``center``).
    center: [3] scene centre, required for ``"angular"`` (ignored otherwise).

  Returns:
    [...] distances (the broadcast batch shape of ``a`` and ``b``).
  """
  a = _check_points("a", a)
  b = _check_points("b", b)
  center = check_metric(metric, center)
  _leading_shapes(a=a.shape[:-1], b=b.shape[:-1])
  if metric == "euclidean":
    return jnp.linalg.norm(a - b, axis=-1)
  return jnp.sqrt(_pose_distance_squared_and_angle(a, b, metric, center))


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class ExplorationTerms:
  """What the exploration factor ``w(c; S)`` measures a candidate against (a pytree).

  The arguments of :func:`exploration_factor` besides the candidates, as one
  value: the planning step, the receding-horizon search and the refinement
  pass it to :func:`exploration_factor_unchecked`.

  Attributes:
    acquired: [S, 3] acquired camera positions.
    acquired_mask: [S] bool, which rows of ``acquired`` are real poses.
    lam: [] exploration strength in [0, 1].
    ell: [] length scale (> 0; metres, or radians for ``"angular"``).
    center: [3] scene centre of the angular metric, or None (euclidean).
    metric: static ``"euclidean"`` or ``"angular"``.
  """

  acquired: jax.Array  # [S, 3]
  acquired_mask: jax.Array  # [S]
  lam: jax.Array  # []
  ell: jax.Array  # []
  center: jax.Array | None = None  # [3]
  metric: str = dataclasses.field(default="euclidean", metadata=dict(static=True))


def check_acquired(acquired, acquired_mask) -> tuple[jax.Array, jax.Array]:
  """Checks acquired positions [S, 3] and their mask [S]."""
  acquired = jnp.asarray(acquired)
  acquired_mask = jnp.asarray(acquired_mask)
  _checks.check_floating("acquired", acquired)
  _checks.check_shape("acquired", acquired, (None, 3))
  _checks.check_bool("acquired_mask", acquired_mask)
  _checks.check_shape("acquired_mask", acquired_mask, (acquired.shape[0],))
  return acquired, acquired_mask


def check_poses(candidates, acquired, acquired_mask, *, num_candidates: int | None = None):
  """Checks candidate positions [N, 3], acquired positions [S, 3] and their mask [S]."""
  candidates = jnp.asarray(candidates)
  _checks.check_floating("candidates", candidates)
  _checks.check_shape("candidates", candidates, (num_candidates, 3))
  acquired, acquired_mask = check_acquired(acquired, acquired_mask)
  _checks.check_finite("candidates", candidates)
  _checks.check_finite("acquired", acquired)
  return candidates, acquired, acquired_mask


def exploration_factor(candidates: ArrayLike, acquired: ArrayLike, acquired_mask: ArrayLike, *,
                       lam: ArrayLike, ell: ArrayLike, metric: str = "euclidean",
                       center: ArrayLike | None = None) -> jax.Array:
  """Exploration factor ``w(c; S) = 1 - lam * exp(-rho(c, S)^2 / (2 ell^2))``.

  ``rho(c, S)`` is the :func:`pose_distance` from candidate ``c`` to the
  nearest acquired pose whose mask is True; with no such pose (all of
  ``acquired_mask`` False, or ``S = 0``) ``w = 1``. The factor lies in
  ``[1 - lam, 1]`` and does not decrease with ``rho``. ``lam`` and ``ell``
  may be traced (vmap over configurations); inside a trace ``ell = 0``
  gives the ``ell -> 0`` limit instead of NaN.

  Args:
    candidates: [N, 3] candidate camera positions.
    acquired: [S, 3] acquired camera positions.
    acquired_mask: [S] bool, which rows of ``acquired`` are real poses.
    lam: scalar exploration strength in [0, 1].
    ell: scalar length scale (> 0; metres, or radians for ``"angular"``).
    metric: static ``"euclidean"`` or ``"angular"``.
    center: [3] scene centre, required for ``"angular"``.

  Returns:
    [N] factors in the dtype of ``candidates``.
  """
  candidates, acquired, acquired_mask = check_poses(candidates, acquired, acquired_mask)
  center = check_metric(metric, center)
  lam = _checks.check_real_scalar("lam", lam)
  ell = _checks.check_real_scalar("ell", ell)
  _checks.check_lam(lam)
  _checks.check_positive("ell", ell)
  terms = ExplorationTerms(acquired=acquired, acquired_mask=acquired_mask, lam=lam, ell=ell,
                           center=center, metric=metric)
  return exploration_factor_unchecked(candidates, terms)


@functools.partial(jax.jit, static_argnames=("safe_norm",))
def exploration_factor_unchecked(candidates: jax.Array, terms: ExplorationTerms, *,
                                 safe_norm: bool = False) -> jax.Array:
  """[N] :func:`exploration_factor` of [N, 3] ``candidates`` without checks.

  For callers that checked once. ``safe_norm``: the angular metric's
  ``|u x v|`` floored (``sqrt(|u x v|^2 + 1e-20)``), so that the gradient in
  ``candidates`` is finite where ``u x v = 0`` (the refinement's surrogate).
  """
  lam, ell = jnp.asarray(terms.lam), jnp.asarray(terms.ell)
  dtype = jnp.promote_types(candidates.dtype, terms.acquired.dtype)
  center = None if terms.center is None else jnp.asarray(terms.center, dtype)
  squared = _pose_distance_squared_and_angle(
      candidates.astype(dtype)[:, None, :], terms.acquired.astype(dtype)[None, :, :],
      terms.metric, center, safe_norm=safe_norm)  # [N, S]
  squared = jnp.where(terms.acquired_mask[None, :], squared, jnp.inf)
  nearest = jnp.min(squared, axis=-1, initial=jnp.inf)  # [N]
  ell = ell.astype(dtype)
  # rho = 0 gives exponent 0 for every ell (also the ell -> 0 limit, not 0/0).
  exponent = jnp.where(nearest > 0, nearest / (2.0 * ell * ell), 0.0)
  return 1.0 - lam.astype(dtype) * jnp.exp(-exponent)


def greedy_select(scores: ArrayLike, valid: ArrayLike) -> jax.Array:
  """Index of the best valid candidate.

  NaN scores count as -inf (they never beat a number, but a valid candidate
  with a NaN or -inf score is still chosen when it is the only valid one).
  Ties go to the smallest index.

  Args:
    scores: [..., N] float scores (N >= 1).
    valid: [..., N] bool validity (broadcast against ``scores``).

  Returns:
    [...] int32 index of the argmax over valid candidates along the last
    axis, or -1 where no candidate is valid (a scalar without batch axes).
  """
  scores = jnp.asarray(scores)
  valid = jnp.asarray(valid)
  _checks.check_floating("scores", scores)
  _checks.check_bool("valid", valid)
  for name, value in (("scores", scores), ("valid", valid)):
    if jnp.ndim(value) < 1:
      raise ValueError(f"{name} must have shape [..., N], got {jnp.shape(value)}")
  if scores.shape[-1] != valid.shape[-1]:
    raise ValueError(f"scores and valid must have the same number of candidates, got "
                     f"{scores.shape} and {valid.shape}")
  if scores.shape[-1] == 0:
    raise ValueError("scores must hold at least one candidate, got an empty candidate set")
  _leading_shapes(scores=scores.shape[:-1], valid=valid.shape[:-1])
  return greedy_select_unchecked(scores, valid)


@jax.jit
def greedy_select_unchecked(scores, valid) -> jax.Array:
  """:func:`greedy_select` without checks (for callers that checked once)."""
  scores, valid = jnp.broadcast_arrays(scores, valid)
  key = jnp.where(valid & ~jnp.isnan(scores), scores, -jnp.inf)
  best = jnp.max(key, axis=-1, keepdims=True)
  # First valid index attaining the best key (-inf included, so an all -inf
  # valid set still returns a valid index rather than an invalid one).
  index = jnp.argmax(valid & (key == best), axis=-1).astype(jnp.int32)
  return jnp.where(jnp.any(valid, axis=-1), index, jnp.int32(-1))


def scene_gains(cameras: Camera, token_centers: ArrayLike, occupied: ArrayLike,
                uncertainty: ArrayLike, active: ArrayLike, *, token_size: ArrayLike,
                occluders: ArrayLike | None = None, occluder_boxes: ArrayLike | None = None,
                max_occupied: int | None = None, buffer_size: int = visibility.DEFAULT_BUFFER_SIZE,
                splats: int | None = None, slivers: bool = False,
                footprint_scale: float | None = None,
                return_overflow: bool = False) -> jax.Array | tuple[jax.Array, jax.Array]:
  """:func:`scene_information_gain` of N candidate cameras, their visibility included.

  Equal to ``scene_information_gain(uncertainty, visible, occupied, active)``
  with ``visible`` from :func:`~matisse_jax.visible_tokens_batched`, but
  reduced in the compacted token space: the gain is linear in the visibility,
  so each compact token gets its weight ``U / (|Q_i| * #counted objects)`` and
  the [N, O, Q] visibility is never built. Each object has its own depth
  buffer per camera, at its own resolution (``object_ids`` of
  :func:`~matisse_jax.visible_tokens_batched`); a sample counts only when no
  other object's buffer holds a nearer entry on its ray, so the objects
  occlude each other, and the static boxes occlude them all; a static box is
  never gain.

  Args:
    cameras: a :class:`~matisse_jax.Camera` with batch shape [N].
    token_centers: [O, Q, 3] token centres of each object (world coordinates).
    occupied: [O, Q] bool token occupancy (defines ``|Q_i|``).
    uncertainty: [O, Q] evidential uncertainty ``U``.
    active: [O] bool, objects still being reconstructed.
    token_size: token edge length, a scalar or [O].
    occluders: optional [O, Q] bool subset of ``occupied`` that enters the
      depth buffer, e.g. :func:`~matisse_jax.exposed_tokens` of the grid
      (interior tokens are never seen first, so dropping them is exact and
      cheaper). Default: ``occupied``, with its interior tokens dropped when
      it is concrete.
    occluder_boxes: optional [K, 2, 3] (min, max) corners of static boxes
      (table top, walls, furniture) that hide the tokens behind them.
    max_occupied: static bound on the number of occluders (see
      :func:`~matisse_jax.visible_tokens_batched`). Default: the count of
      the concrete occluders rounded up to a multiple of 64, or all ``O * Q``
      tokens under ``jit``, which never drops one. Under ``jit`` the
      occluders past an explicit bound are dropped (ask for
      ``return_overflow``).
    buffer_size: static buffer cells per axis.
    splats: static samples per footprint axis; default from the compacted
      count (:func:`~matisse_jax.visibility.resolve_splats`).
    slivers: static; the face-centre rays of
      :func:`~matisse_jax.visible_tokens_batched` (``slivers``).
    footprint_scale: deprecated, ignored.
    return_overflow: static; also return ``overflow``, [] bool, True when the
      occluders outnumber ``max_occupied`` (the gains then miss tokens).

  Returns:
    [N] float32 scene gain of each camera, in [0, 1] when U is in (0, 1]
    (and ``overflow`` with ``return_overflow``).

  Gradients: the hard visibility is piecewise constant in the camera pose, so
  ``jax.grad`` of this gain with respect to the cameras is zero almost
  everywhere (no error, no warning). To optimize a pose, differentiate
  :func:`~matisse_jax.surrogate_gain` (soft depth and frustum tests) instead;
  :func:`~matisse_jax.refine_view` does it.
  """
  visibility.warn_footprint_scale(footprint_scale)
  # The default compaction reads the inputs as given (a NumPy array closed
  # over by a jitted function is concrete, its jnp conversion is not).
  raw = (token_centers, occupied, occluders, token_size)
  token_centers = jnp.asarray(token_centers)
  occupied = jnp.asarray(occupied)
  uncertainty = jnp.asarray(uncertainty)
  active = jnp.asarray(active)
  _checks.check_shape("token_centers", token_centers, ("O", "Q", 3))
  num_objects, num_tokens = token_centers.shape[:2]
  _checks.check_shape("occupied", occupied, (num_objects, num_tokens))
  _checks.check_bool("occupied", occupied)
  _checks.check_shape("uncertainty", uncertainty, (num_objects, num_tokens))
  _checks.check_floating("uncertainty", uncertainty)
  _checks.check_shape("active", active, (num_objects,))
  _checks.check_bool("active", active)
  occluders = occupied if occluders is None else jnp.asarray(occluders)
  _checks.check_shape("occluders", occluders, (num_objects, num_tokens))
  _checks.check_bool("occluders", occluders)
  sizes = jnp.asarray(token_size, jnp.float32)
  if sizes.ndim not in (0, 1) or (sizes.ndim == 1 and sizes.shape[0] != num_objects):
    raise ValueError(f"token_size must be a scalar or have shape ({num_objects},), "
                     f"got {sizes.shape}")
  points = token_centers.reshape(-1, 3)
  in_buffer = (occluders & occupied).reshape(-1)
  per_point = jnp.broadcast_to(jnp.reshape(sizes, (-1, 1)), (num_objects, num_tokens)).reshape(-1)
  visibility.check_camera(cameras, 1)
  visibility.check_visibility_inputs(points, in_buffer, per_point)
  visibility.check_options(buffer_size, splats, max_occupied, in_buffer, slivers)
  boxes = visibility.check_occluder_boxes(occluder_boxes)
  if max_occupied is None and _checks.is_concrete(*raw):
    raw_centers, raw_occupied, raw_occluders, raw_size = raw
    raw_buffer = np.asarray(raw_occupied, bool)
    if raw_occluders is not None:
      raw_buffer = raw_buffer & np.asarray(raw_occluders, bool)
    compacted, bound = visibility.default_compaction(
        np.asarray(raw_centers).reshape(-1, 3), raw_buffer.reshape(-1),
        np.broadcast_to(np.reshape(np.asarray(raw_size, np.float32), (-1, 1)),
                        (num_objects, num_tokens)).reshape(-1), None)
  else:
    compacted, bound = in_buffer, max_occupied
  splats = visibility.resolve_splats(splats, bound or points.shape[0])
  gains = _scene_gains(cameras, points, compacted, per_point, occupied, uncertainty, active,
                       boxes, max_occupied=bound, buffer_size=buffer_size, splats=splats,
                       num_objects=num_objects, slivers=slivers)
  if return_overflow:
    return gains, visibility.buffer_overflow(in_buffer, max_occupied)
  return gains


@functools.partial(jax.jit, static_argnames=("max_occupied", "buffer_size", "splats",
                                             "num_objects", "slivers"))
def _scene_gains(cameras, points, in_buffer, token_size, occupied, uncertainty, active,
                 occluder_boxes, *, max_occupied, buffer_size, splats, num_objects, slivers):
  index, visible = visibility.compact_visibility(
      cameras, points, in_buffer, token_size, occluder_boxes,
      visibility.object_blocks(num_objects, points.shape[0] // num_objects),
      max_occupied=max_occupied, buffer_size=buffer_size, splats=splats,
      num_objects=num_objects, slivers=slivers)
  weight = token_weights(occupied, uncertainty, active)
  weight = jnp.concatenate([weight, jnp.zeros(1, weight.dtype)])[index]  # [M]
  return visible.astype(weight.dtype) @ weight


def token_weights(occupied, uncertainty, active) -> jax.Array:
  """[O * Q] each token's share of the scene gain, ``U / (|Q_i| * #counted objects)``.

  The object-balanced gain is linear in the visibility: a view's gain is the
  sum of these weights over the tokens it sees. Unoccupied tokens and
  objects that are inactive or have no occupied token weigh 0.

  Args:
    occupied: [O, Q] bool token occupancy.
    uncertainty: [O, Q] float uncertainty ``U``.
    active: [O] bool active objects.
  """
  counts = jnp.sum(occupied, axis=1)  # [O]
  counted = active & (counts > 0)
  per_object = jnp.where(counted, 1.0 / jnp.maximum(counts, 1), 0.0)
  per_object = per_object / jnp.maximum(jnp.sum(counted), 1)
  return jnp.where(occupied, uncertainty * per_object[:, None], 0.0).reshape(-1)
