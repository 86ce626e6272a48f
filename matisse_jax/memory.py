"""Stream3D's Adaptive Evidential Memory and the Gaussian token posterior.

Per object, a grid of Q tokens keeps its D best evidence scores together with
the frames (views) that gave them. The functions here are written for one
object (an unbatched [Q, D] memory); ``jax.vmap`` them over objects, scenes or
configurations at the edge.

A new score of exactly 0 is *not a vote*: a view that gives a token no
evidence (it does not see it) does not occupy one of that token's slots, so
it can never be selected for that token by :func:`memory_vote`, and it could
not change :func:`accumulated_evidence` anyway. This follows the Gaussian
model of the paper, where a view with ``M_v[q] = 0`` adds no likelihood term.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from matisse_jax import _checks


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class EvidenceMemory:
  """The evidence memory of one object (batch it with leading axes).

  Each row holds the token's filled slots first, ordered by score descending
  (ties by smaller frame index), then its empty slots. No frame appears twice
  in a row, and every filled slot has a score > 0.

  Attributes:
    evidence: [..., Q, D] float32 retained evidence scores, 0 in empty slots.
    frames: [..., Q, D] int32 frame index of each slot, ``EMPTY`` (-1) for an
      empty slot.
  """

  EMPTY = -1  # Frame index of an empty slot (a class constant, not a leaf).

  evidence: jax.Array  # [..., Q, D]
  frames: jax.Array  # [..., Q, D]

  @property
  def num_tokens(self) -> int:
    """Q, the number of tokens."""
    return self.evidence.shape[-2]

  @property
  def depth(self) -> int:
    """D, the number of slots kept per token."""
    return self.evidence.shape[-1]

  @property
  def batch_shape(self) -> tuple[int, ...]:
    return self.evidence.shape[:-2]

  @property
  def filled(self) -> jax.Array:
    """[..., Q, D] bool, True for the slots that hold a frame."""
    return self.frames != self.EMPTY


def memory_init(num_tokens: int, depth: int) -> EvidenceMemory:
  """An empty memory.

  Args:
    num_tokens: Q, the number of tokens (>= 1).
    depth: D, the number of slots per token (>= 1; Stream3D uses 5).

  Returns:
    An :class:`EvidenceMemory` with evidence [Q, D] zeros and frames [Q, D]
    filled with ``EvidenceMemory.EMPTY``.
  """
  num_tokens = _checks.check_static_int("num_tokens", num_tokens, minimum=1)
  depth = _checks.check_static_int("depth", depth, minimum=1)
  return EvidenceMemory(
      evidence=jnp.zeros((num_tokens, depth), jnp.float32),
      frames=jnp.full((num_tokens, depth), EvidenceMemory.EMPTY, jnp.int32))


def _as_array(x):
  """Lists and tuples become NumPy arrays; arrays and tracers pass through."""
  return np.asarray(x) if isinstance(x, (list, tuple)) else x


def _check_memory(memory: EvidenceMemory) -> None:
  if not isinstance(memory, EvidenceMemory):
    raise ValueError(f"memory must be an EvidenceMemory, got {type(memory).__name__}")
  _checks.check_rank("memory.evidence", memory.evidence, 2)
  _checks.check_shape("memory.frames", memory.frames, jnp.shape(memory.evidence))
  _checks.check_floating("memory.evidence", memory.evidence)
  _checks.check_integer("memory.frames", memory.frames)


def memory_update(memory: EvidenceMemory, evidence, frames) -> EvidenceMemory:
  """Merges a batch of V new views into the memory (Stream3D's AEM update).

  Per token, the D old slots and the V new scores are merged; each frame keeps
  only its best score (a frame already in memory that comes again keeps the
  max of its old and new score, and a frame repeated within the batch keeps
  its max); the D best remain, ordered by score descending, ties broken by
  the smaller frame index; empty slots come last. New scores of exactly 0 are
  not votes and never occupy a slot (see the module docstring).

  Fully vectorized (no loops over tokens or views) and unbatched: ``vmap`` it
  over objects. Under a trace the value checks are skipped; there, a view
  with a negative frame index or a NaN score is ignored.

  Args:
    memory: an unbatched :class:`EvidenceMemory` with fields [Q, D].
    evidence: [V, Q] float new scores M_v[q] >= 0, one row per view.
    frames: [V] int frame index (>= 0) of each view.

  Returns:
    The updated :class:`EvidenceMemory`, fields [Q, D].
  """
  _check_memory(memory)
  evidence, frames = _as_array(evidence), _as_array(frames)
  num_tokens = memory.num_tokens
  _checks.check_rank("evidence", evidence, 2)
  _checks.check_floating("evidence", evidence)
  num_views = jnp.shape(evidence)[0]
  _checks.check_shape("evidence", evidence, (num_views, num_tokens))
  _checks.check_shape("frames", frames, (num_views,))
  _checks.check_integer("frames", frames)
  _checks.check_finite("evidence", evidence)
  _checks.check_nonnegative("evidence", evidence)
  if _checks.is_concrete(frames) and np.any(np.asarray(frames) < 0):
    raise ValueError(f"frames must be >= 0, got {np.asarray(frames)}")
  evidence = jnp.asarray(evidence, memory.evidence.dtype)
  frames = jnp.asarray(frames, jnp.int32)
  return _update(memory, evidence, frames)


@jax.jit
def _update(memory: EvidenceMemory, evidence: jax.Array, frames: jax.Array) -> EvidenceMemory:
  """The update kernel over [Q, n] candidates, n = D + V."""
  depth = memory.depth
  num_views, num_tokens = evidence.shape
  score = jnp.concatenate([memory.evidence, evidence.T], axis=1)  # [Q, n]
  frame = jnp.concatenate(
      [memory.frames.astype(jnp.int32),
       jnp.broadcast_to(frames[None, :], (num_tokens, num_views))], axis=1)  # [Q, n]
  valid = jnp.concatenate(
      [memory.frames != EvidenceMemory.EMPTY, (evidence.T > 0) & (frames[None, :] >= 0)],
      axis=1)  # [Q, n]

  # Pairwise comparisons of the n = D + V candidates of each token (i, then
  # j); with n ~ 13 this is much cheaper than two keyed sorts.
  position = jnp.arange(score.shape[1])
  s_i, s_j = score[:, :, None], score[:, None, :]  # [Q, n, 1], [Q, 1, n]
  f_i, f_j = frame[:, :, None], frame[:, None, :]
  # A candidate is a repeat if another valid candidate of the same frame has a
  # higher score (or the same score and an earlier position).
  earlier = position[None, :] < position[:, None]  # [n, n]
  repeat = jnp.any(valid[:, None, :] & (f_j == f_i) & ((s_j > s_i) | ((s_j == s_i) & earlier)),
                   axis=2)  # [Q, n]
  keep = valid & ~repeat
  # The kept candidates have distinct frames, so (score desc, frame asc) is a
  # strict order on them and the ranks below are distinct.
  beats = keep[:, None, :] & ((s_j > s_i) | ((s_j == s_i) & (f_j < f_i)))  # [Q, n, n]
  rank = jnp.sum(beats, axis=2, dtype=jnp.int32)  # [Q, n]
  slot = keep[:, :, None] & (rank[:, :, None] == jnp.arange(depth))  # [Q, n, D]
  new_evidence = jnp.sum(jnp.where(slot, score[:, :, None], 0), axis=1)  # [Q, D]
  new_frames = jnp.max(jnp.where(slot, frame[:, :, None], EvidenceMemory.EMPTY), axis=1)
  return EvidenceMemory(evidence=new_evidence.astype(memory.evidence.dtype),
                        frames=new_frames.astype(jnp.int32))


def memory_vote(memory: EvidenceMemory, k: int, *, num_frames: int | None = None) -> jax.Array:
  """The K frames selected by the tokens' votes (Stream3D's view selection).

  Each filled slot is one vote for its frame. Frames are ranked by vote count
  (descending), then by the mean score of their votes (descending), then by
  frame index (ascending). Vectorized over the distinct frames present in the
  memory, found by sorting its Q*D frames; when the frames are known to lie
  in ``[0, num_frames)`` (candidate indices, say), a dense table of
  ``num_frames`` entries replaces the sort. Unbatched: ``vmap`` over objects.

  Args:
    memory: an unbatched :class:`EvidenceMemory` with fields [Q, D].
    k: static number of frames to return (>= 1; Stream3D uses 8).
    num_frames: optional static bound on the frame indices (checked when
      concrete; under a trace, frames outside ``[0, num_frames)`` get no votes).

  Returns:
    int32 [k] selected frame indices, best first, padded with ``EMPTY`` (-1)
    when fewer than k frames have votes.
  """
  _check_memory(memory)
  k = _checks.check_static_int("k", k, minimum=1)
  if num_frames is not None:
    num_frames = _checks.check_static_int("num_frames", num_frames, minimum=1)
    if _checks.is_concrete(memory.frames):
      frames = np.asarray(memory.frames)
      if np.any((frames != EvidenceMemory.EMPTY) & ((frames < 0) | (frames >= num_frames))):
        raise ValueError(f"memory frames must lie in [0, num_frames={num_frames})")
  return _vote(memory, k, num_frames)


# Up to this many selected frames, pick them by k masked reductions rather than
# by sorting all the groups.
_MAX_K_BY_SELECTION = 16


@functools.partial(jax.jit, static_argnums=(1, 2))
def _vote(memory: EvidenceMemory, k: int, num_frames: int | None) -> jax.Array:
  frames = memory.frames.reshape(-1).astype(jnp.int32)  # [n], n = Q * D
  scores = memory.evidence.reshape(-1)
  filled = frames != EvidenceMemory.EMPTY
  n = frames.shape[0]
  if num_frames is None:
    # Empty slots sort last, as one group without votes. Only the frames are
    # sorted (a single-operand sort is the fast one); each slot then finds its
    # group by binary search.
    key = jnp.where(filled, frames, jnp.iinfo(jnp.int32).max)
    ordered = jnp.sort(key)
    first = jnp.concatenate([jnp.ones((1,), bool), ordered[1:] != ordered[:-1]])
    group_at = jnp.cumsum(first, dtype=jnp.int32) - 1  # [n] group of each sorted slot
    group = group_at[jnp.searchsorted(ordered, key, side="left", method="scan")]
    group_frame = jnp.full((n,), EvidenceMemory.EMPTY, jnp.int32).at[
        jnp.where(first, group_at, n)].set(ordered, mode="drop")
    num_groups = n
  else:
    group = jnp.where(filled, frames, num_frames)  # out-of-range ids are dropped
    group_frame = jnp.arange(num_frames, dtype=jnp.int32)
    num_groups = num_frames
  votes = jax.ops.segment_sum(filled.astype(jnp.int32), group, num_segments=num_groups)
  # Equal counts compare their means exactly as their sums, so rank by sums.
  total = jax.ops.segment_sum(jnp.where(filled, scores, 0), group, num_segments=num_groups)
  if k <= _MAX_K_BY_SELECTION:
    return _select_by_passes(votes, total, group_frame, k)
  group_frame = jnp.where(votes > 0, group_frame, EvidenceMemory.EMPTY)
  ranked = jnp.lexsort((group_frame, -total, -votes))
  chosen = group_frame[ranked[:min(k, num_groups)]]
  if k > num_groups:
    chosen = jnp.concatenate(
        [chosen, jnp.full((k - num_groups,), EvidenceMemory.EMPTY, jnp.int32)])
  return chosen


def _select_by_passes(votes, total, group_frame, k):
  """The k best groups by (votes desc, total desc, frame asc), one pass each.

  Args:
    votes: [G] int32 vote count of each group (0 for unused groups).
    total: [G] float sum of the scores of its votes.
    group_frame: [G] int32 distinct frame of each group.
    k: static number of groups to pick.

  Returns:
    [k] int32 frames, ``EMPTY`` once no group with votes is left.
  """
  int_max = jnp.iinfo(jnp.int32).max

  def pick(i, carry):
    chosen, alive = carry
    best_votes = jnp.max(jnp.where(alive, votes, 0))
    tied = alive & (votes == best_votes)
    tied = tied & (total == jnp.max(jnp.where(tied, total, -jnp.inf)))
    best_frame = jnp.min(jnp.where(tied, group_frame, int_max))
    found = (best_votes > 0) & jnp.any(tied)
    chosen = chosen.at[i].set(jnp.where(found, best_frame, EvidenceMemory.EMPTY))
    alive = alive & ~(tied & (group_frame == best_frame))
    return chosen, alive

  chosen = jnp.full((k,), EvidenceMemory.EMPTY, jnp.int32)
  chosen, _ = jax.lax.fori_loop(0, k, pick, (chosen, votes > 0))
  return chosen


def accumulated_evidence(memory: EvidenceMemory, frames) -> jax.Array:
  """Accumulated evidence E[q] of a set of frames, from the retained slots.

  Sums, per token, the retained scores of the slots whose frame is in
  ``frames``. A frame that did not make a token's D best contributes nothing
  to that token. Works on batched memories too (leading axes broadcast
  against those of ``frames``).

  Args:
    memory: an :class:`EvidenceMemory` with fields [..., Q, D].
    frames: [..., S] int selected frames; ``EMPTY`` (-1) entries are ignored.

  Returns:
    [..., Q] float32 accumulated evidence.
  """
  if not isinstance(memory, EvidenceMemory):
    raise ValueError(f"memory must be an EvidenceMemory, got {type(memory).__name__}")
  frames = _as_array(frames)
  _checks.check_integer("frames", frames)
  if jnp.ndim(frames) < 1:
    raise ValueError(f"frames must have shape [..., S], got {jnp.shape(frames)}")
  if _checks.is_concrete(frames) and np.any(np.asarray(frames) < EvidenceMemory.EMPTY):
    raise ValueError(f"frames must be >= 0 or EMPTY (-1), got {np.asarray(frames)}")
  return _accumulated(memory, jnp.asarray(frames, jnp.int32))


@jax.jit
def _accumulated(memory: EvidenceMemory, frames: jax.Array) -> jax.Array:
  selected = frames[..., None, None, :]  # [..., 1, 1, S]
  hit = jnp.any((memory.frames[..., None] == selected) & (selected != EvidenceMemory.EMPTY),
                axis=-1)  # [..., Q, D]
  hit = hit & memory.filled
  return jnp.sum(jnp.where(hit, memory.evidence, 0), axis=-1)


def total_evidence(memory: EvidenceMemory) -> jax.Array:
  """Per-token sum of all filled slots, [..., Q] float32."""
  if not isinstance(memory, EvidenceMemory):
    raise ValueError(f"memory must be an EvidenceMemory, got {type(memory).__name__}")
  return jnp.sum(jnp.where(memory.filled, memory.evidence, 0), axis=-1)


def _check_weights_features(weights, features) -> tuple[jax.Array, jax.Array]:
  weights, features = _as_array(weights), _as_array(features)
  _checks.check_rank("weights", weights, 2)
  _checks.check_rank("features", features, 3)
  _checks.check_floating("weights", weights)
  _checks.check_floating("features", features)
  num_views, num_tokens = jnp.shape(weights)
  _checks.check_shape("features", features, (num_views, num_tokens, None))
  _checks.check_finite("weights", weights)
  _checks.check_nonnegative("weights", weights)
  _checks.check_finite("features", features)
  return jnp.asarray(weights), jnp.asarray(features)


def fuse_features(weights, features) -> jax.Array:
  """Stream3D's evidence-weighted feature fusion (paper Eq. 1).

  ``fused[q] = sum_v (M_v[q] / sum_u M_u[q]) V_v[q]``; a token with zero
  total weight gets 0 (not NaN).

  Args:
    weights: [V, Q] float evidence weights M_v[q] >= 0 of the selected views.
    features: [V, Q, C] float per-view token features V_v[q].

  Returns:
    [Q, C] fused features.
  """
  weights, features = _check_weights_features(weights, features)
  return _fuse(weights, features)


@jax.jit
def _fuse(weights: jax.Array, features: jax.Array) -> jax.Array:
  total = jnp.sum(weights, axis=0)  # [Q]
  weighted = jnp.einsum("vq,vqc->qc", weights, features)
  # Where the total is 0 every weight is 0, so the numerator is 0 as well.
  safe = jnp.where(total > 0, total, 1)
  return weighted / safe[:, None]


def posterior(weights, features, *, prior_mean, alpha, sigma=1.0) -> tuple[jax.Array, jax.Array]:
  """Gaussian token posterior given the selected views (paper Theorem 1).

  ``mean[q] = (alpha mu0 + sum_v M_v[q] V_v[q]) / (alpha + E[q])`` and the
  covariance is ``variance[q] I`` with ``variance[q] = sigma^2 / (alpha + E[q])``,
  where ``E[q] = sum_v M_v[q]``. Equivalently
  ``mean = alpha/(alpha+E) mu0 + E/(alpha+E) fuse_features(weights, features)``.

  Args:
    weights: [V, Q] float evidence weights M_v[q] >= 0.
    features: [V, Q, C] float per-view token features V_v[q].
    prior_mean: prior mean mu0, broadcastable to [Q, C].
    alpha: [] prior pseudo-evidence (> 0), an array leaf (sweepable).
    sigma: [] observation noise scale sigma.

  Returns:
    ``(mean, variance)``: [Q, C] posterior mean and [Q] per-coordinate
    posterior variance.
  """
  weights, features = _check_weights_features(weights, features)
  num_tokens, channels = jnp.shape(features)[1:]
  prior_mean = jnp.asarray(_as_array(prior_mean))
  try:
    broadcast = jnp.broadcast_shapes(jnp.shape(prior_mean), (num_tokens, channels))
  except ValueError:
    broadcast = None
  if broadcast != (num_tokens, channels):
    raise ValueError(f"prior_mean must broadcast to {(num_tokens, channels)}, "
                     f"got shape {jnp.shape(prior_mean)}")
  if jnp.ndim(alpha) != 0 or jnp.ndim(sigma) != 0:
    raise ValueError(f"alpha and sigma must be scalars, got shapes "
                     f"{jnp.shape(alpha)} and {jnp.shape(sigma)}")
  _checks.check_finite("alpha", alpha)
  _checks.check_positive("alpha", alpha)
  _checks.check_finite("sigma", sigma)
  _checks.check_positive("sigma", sigma)
  _checks.check_finite("prior_mean", prior_mean)
  return _posterior(weights, features, prior_mean, alpha, sigma)


@jax.jit
def _posterior(weights, features, prior_mean, alpha, sigma) -> tuple[jax.Array, jax.Array]:
  precision = alpha + jnp.sum(weights, axis=0)  # [Q]
  mean = (alpha * prior_mean + jnp.einsum("vq,vqc->qc", weights, features)) / precision[:, None]
  variance = jnp.square(sigma) / precision
  return mean, variance
