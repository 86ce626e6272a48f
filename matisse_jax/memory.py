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
from jax.typing import ArrayLike, DTypeLike
import numpy as np

from matisse_jax import _checks
from matisse_jax import deprecation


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


def memory_init(num_tokens: int, depth: int, dtype: DTypeLike = jnp.float32) -> EvidenceMemory:
  """An empty memory.

  The memory keeps the float dtype it is made with: :func:`memory_update`
  casts new evidence to it, so a memory carried through ``lax.scan`` never
  changes dtype (see docs/api.md, "Dtypes").

  Args:
    num_tokens: Q, the number of tokens (>= 1).
    depth: D, the number of slots per token (>= 1; Stream3D uses 5).
    dtype: the evidence dtype, float32 (default) or, with x64 on, float64.

  Returns:
    An :class:`EvidenceMemory` with evidence [Q, D] zeros and frames [Q, D]
    filled with ``EvidenceMemory.EMPTY``.
  """
  num_tokens = _checks.check_static_int("num_tokens", num_tokens, minimum=1)
  depth = _checks.check_static_int("depth", depth, minimum=1)
  if not jnp.issubdtype(dtype, jnp.floating):
    raise ValueError(f"dtype must be a floating dtype, got {dtype}")
  return EvidenceMemory(
      evidence=jnp.zeros((num_tokens, depth), dtype),
      frames=jnp.full((num_tokens, depth), EvidenceMemory.EMPTY, jnp.int32))


def _as_array(x):
  """Lists and tuples become NumPy arrays; arrays and tracers pass through."""
  return np.asarray(x) if isinstance(x, (list, tuple)) else x


def _check_memory(memory: EvidenceMemory) -> None:
  _checks.check_type("memory", memory, EvidenceMemory)
  _checks.check_rank("memory.evidence", memory.evidence, 2)
  _checks.check_shape("memory.frames", memory.frames, jnp.shape(memory.evidence))
  _checks.check_floating("memory.evidence", memory.evidence)
  _checks.check_integer("memory.frames", memory.frames)


def memory_update(memory: EvidenceMemory, evidence: ArrayLike, frames: ArrayLike) -> EvidenceMemory:
  """Merges a batch of V new views into the memory (Stream3D's AEM update).

  Per token, the D old slots and the V new scores are merged; each frame keeps
  only its best score (a frame already in memory that comes again keeps the
  max of its old and new score, and a frame repeated within the batch keeps
  its max); the D best remain, ordered by score descending, ties broken by
  the smaller frame index; empty slots come last. New scores of exactly 0 are
  not votes and never occupy a slot (see the module docstring).

  Vectorized over tokens (the views are inserted one after the other, a
  short loop over V, never over tokens) and unbatched: ``vmap`` it over
  objects. The memory must meet the row invariant of :class:`EvidenceMemory`,
  as every memory made by :func:`memory_init` and this function does. Under
  a trace the value checks are skipped; there, a view with a negative frame
  index or a NaN score is ignored.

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
  return memory_update_unchecked(memory, evidence, frames)


# Views inserted by one unrolled block of the update kernel. A batch with more
# views runs as a loop over blocks of this many (compile time grows with the
# unrolled length; each loop step costs a few microseconds on CPU).
_VIEWS_PER_BLOCK = 8

# Up to this depth, the rank and the matching slot of a new view come out of
# one integer sum (see _insert_view); deeper memories use two sums.
_MAX_PACKED_DEPTH = 1 << 13

# A frame that never matches a slot, used for the views that are not votes.
_NO_FRAME = np.iinfo(np.int32).max


def _key_dtype(dtype) -> np.dtype:
  """The signed integer type as wide as the float ``dtype``."""
  return np.dtype(f"int{8 * np.dtype(dtype).itemsize}")


def _insert_view(score: jax.Array, frame: jax.Array, key: jax.Array,
                 view_frame: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Inserts one view into every token's sorted slot list.

  Scores are handled as the bit patterns of non-negative floats, which order
  as the floats do; a slot then beats the new entry, (score desc, frame asc),
  iff ``score + (frame < view_frame) > key``, with no separate tie test.

  Per token, the beaten slots form a prefix whose length ``rank`` is where the
  new entry goes, and ``match`` is the slot already holding the view's frame
  (D if none). If ``match < rank`` the stored score of that frame is higher
  and nothing changes; otherwise the entry is written at ``rank`` and the
  slots ``rank .. match - 1`` move down one, which drops the old entry of the
  frame (or the last slot when the frame is new). A view that is not a vote
  has ``key`` 0 and a frame that never matches, so every slot beats it
  (filled slots have a score > 0, empty ones frame -1 < view_frame) and
  ``rank = D``: nothing changes.

  Each of the D rows is a long elementwise loop over Q. As plain elementwise
  code, XLA would fuse the views into one loop that recomputes the earlier
  views per element (exponentially in V); the two integers per token come
  from a sum over the D rows instead, a reduction that XLA:CPU does not fuse
  into its consumers, so the rows of every view are materialized once.

  Args:
    score: [D, Q] integer bit patterns of the slot scores (0 when empty).
    frame: [D, Q] int32 slot frames (``EMPTY`` when empty).
    key: [Q] integer bit patterns of the view's scores, 0 where not a vote.
    view_frame: int32 scalar frame of the view, ``_NO_FRAME`` if not a vote.

  Returns:
    The updated ``(score, frame)``, both [D, Q].
  """
  depth = score.shape[0]
  slot = jnp.arange(depth, dtype=jnp.int32)[:, None]  # [D, 1]
  beaten = (score + (frame < view_frame).astype(score.dtype)) > key  # [D, Q]
  match = frame == view_frame  # [D, Q], at most one per token
  if depth <= _MAX_PACKED_DEPTH:
    # code = rank + ((match - D) << bits) where a slot matches, else rank; so
    # rank = its low bits and (slot <= match) <=> code >= (slot - D) << bits.
    bits = depth.bit_length()  # 2**bits > D >= rank
    code = jnp.sum(jnp.where(match, (slot - depth) << bits, 0) + beaten.astype(jnp.int32),
                   axis=0, dtype=jnp.int32)  # [Q]
    rank = code & ((1 << bits) - 1)
    up_to_match = code >= ((slot - depth) << bits)  # [D, Q]
  else:
    rank = jnp.sum(beaten, axis=0, dtype=jnp.int32)
    up_to_match = jnp.sum(jnp.where(match, slot - depth, 0), axis=0, dtype=jnp.int32) >= (
        slot - depth)
  put = (slot == rank) & up_to_match  # [D, Q]
  moved = (slot > rank) & up_to_match
  score_above = jnp.concatenate([score[:1], score[:-1]], axis=0)  # slot d - 1
  frame_above = jnp.concatenate([frame[:1], frame[:-1]], axis=0)
  score = jnp.where(put, key, jnp.where(moved, score_above, score))
  frame = jnp.where(put, view_frame, jnp.where(moved, frame_above, frame))
  return score, frame


def _insert_views(score, frame, keys, frames):
  """Inserts the views ``keys`` [V, Q], ``frames`` [V] in order (unrolled)."""
  for view in range(keys.shape[0]):
    score, frame = _insert_view(score, frame, keys[view], frames[view])
  return score, frame


@jax.jit
def memory_update_unchecked(memory: EvidenceMemory, evidence: jax.Array,
                            frames: jax.Array) -> EvidenceMemory:
  """The update kernel: the V views are inserted into the slots one by one.

  Inserting the views one after the other, keeping the D best after each,
  gives the same memory as merging the D + V candidates at once. Per token,
  let U_t map every frame of the old slots and of the first t views to its
  best score, and S_t be the D best entries of U_t (a strict order: the
  frames are distinct). A frame of U_t outside S_t is beaten by all D entries
  of S_t. View t + 1, (s, g), changes only the entry of g, raising or adding
  it, so every other entry outside S_t is still beaten by D entries and the
  D best of U_{t+1} are among S_t and (s, g): what the insertion computes.
  If g was dropped earlier with a score a >= s, U does not change and (s, g)
  ranks after the D entries of S_t, so nothing is inserted; if s > a, the old
  entry of g is not in S_t and g is inserted like a new frame. In short, the
  D-th best score of a token never decreases, so a dropped entry could never
  re-enter the D best of the whole merge.

  The rows are kept in a [D, Q] layout (Q minor), so all the work is
  elementwise over Q, which XLA:CPU vectorizes well. This relies on the input
  memory meeting the row invariant of :class:`EvidenceMemory`.
  """
  dtype = memory.evidence.dtype
  key_dtype = _key_dtype(dtype)
  num_views, num_tokens = evidence.shape
  # Votes are told apart on the bits, in integers: XLA:CPU treats subnormal
  # floats as 0 in float comparisons, the reference loop does not. Negative
  # scores (sign bit set) and NaNs (above +inf) are no votes.
  keys = jax.lax.bitcast_convert_type(evidence, key_dtype)  # [V, Q]
  inf_bits = jax.lax.bitcast_convert_type(jnp.asarray(jnp.inf, dtype), key_dtype)
  vote = (keys > 0) & (keys <= inf_bits) & (frames[:, None] >= 0)
  keys = jnp.where(vote, keys, 0)
  frames = jnp.where(frames >= 0, frames, _NO_FRAME)
  filled = memory.frames != EvidenceMemory.EMPTY
  score = jnp.where(filled, jax.lax.bitcast_convert_type(memory.evidence, key_dtype), 0).T
  frame = memory.frames.astype(jnp.int32).T  # [D, Q]
  if num_views <= _VIEWS_PER_BLOCK:
    score, frame = _insert_views(score, frame, keys, frames)
  else:
    # Padding views have key 0: they are no votes. Each loop step reads its
    # block from the carry, where the previous step put it, so that the
    # unrolled rows index it statically (a dynamic view index inside the row
    # loops keeps XLA:CPU from vectorizing them).
    num_blocks = -(-num_views // _VIEWS_PER_BLOCK)
    block_size = -(-num_views // num_blocks)  # <= _VIEWS_PER_BLOCK, least padding
    pad = num_blocks * block_size - num_views
    keys = jnp.pad(keys, ((0, pad), (0, 0))).reshape(num_blocks, block_size, num_tokens)
    frames = jnp.pad(frames, (0, pad), constant_values=_NO_FRAME).reshape(num_blocks, block_size)

    def step(block, carry):
      score, frame, block_keys, block_frames = carry
      score, frame = _insert_views(score, frame, block_keys, block_frames)
      following = jnp.minimum(block + 1, num_blocks - 1)
      return score, frame, keys[following], frames[following]

    score, frame, _, _ = jax.lax.fori_loop(0, num_blocks, step,
                                           (score, frame, keys[0], frames[0]))
  return EvidenceMemory(evidence=jax.lax.bitcast_convert_type(score.T, dtype),
                        frames=frame.T)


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
  return memory_vote_unchecked(memory, k, num_frames)


# Up to this many selected frames, pick them by k masked reductions rather than
# by sorting all the groups.
_MAX_K_BY_SELECTION = 16


@functools.partial(jax.jit, static_argnums=(1, 2))
def memory_vote_unchecked(memory: EvidenceMemory, k: int, num_frames: int | None) -> jax.Array:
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


def accumulated_evidence(memory: EvidenceMemory, frames: ArrayLike | None = None) -> jax.Array:
  """Accumulated evidence E[q] of a set of frames, from the retained slots (Eq. 3).

  Sums, per token, the retained scores of the slots whose frame is in
  ``frames`` (the paper's voted views); ``frames=None`` sums every retained
  slot (every view the memory kept). A frame that did not make a token's D
  best contributes nothing to that token. Works on batched memories too
  (leading axes broadcast against those of ``frames``).

  Args:
    memory: an :class:`EvidenceMemory` with fields [..., Q, D].
    frames: optional [..., S] int selected frames; ``EMPTY`` (-1) entries are
      ignored.

  Returns:
    [..., Q] float32 accumulated evidence.
  """
  _checks.check_type("memory", memory, EvidenceMemory)
  if frames is None:
    return _retained(memory)
  frames = _as_array(frames)
  _checks.check_integer("frames", frames)
  if jnp.ndim(frames) < 1:
    raise ValueError(f"frames must have shape [..., S], got {jnp.shape(frames)}")
  if _checks.is_concrete(frames) and np.any(np.asarray(frames) < EvidenceMemory.EMPTY):
    raise ValueError(f"frames must be >= 0 or EMPTY (-1), got {np.asarray(frames)}")
  return accumulated_evidence_unchecked(memory, jnp.asarray(frames, jnp.int32))


@jax.jit
def accumulated_evidence_unchecked(memory: EvidenceMemory, frames: jax.Array) -> jax.Array:
  selected = frames[..., None, None, :]  # [..., 1, 1, S]
  hit = jnp.any((memory.frames[..., None] == selected) & (selected != EvidenceMemory.EMPTY),
                axis=-1)  # [..., Q, D]
  hit = hit & memory.filled
  return jnp.sum(jnp.where(hit, memory.evidence, 0), axis=-1)


@jax.jit
def _retained(memory: EvidenceMemory) -> jax.Array:
  """[..., Q] per-token sum of all filled slots (no checks)."""
  return jnp.sum(jnp.where(memory.filled, memory.evidence, 0), axis=-1)


def total_evidence(memory: EvidenceMemory) -> jax.Array:
  """Deprecated alias of ``accumulated_evidence(memory)`` (every retained slot).

  Removed in the next release.
  """
  deprecation.warn("matisse_jax.total_evidence(memory)",
                   "use matisse_jax.accumulated_evidence(memory)")
  return accumulated_evidence(memory)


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


def fuse_features(weights: ArrayLike, features: ArrayLike) -> jax.Array:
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


def posterior(weights: ArrayLike, features: ArrayLike, *, prior_mean: ArrayLike, alpha: ArrayLike,
              sigma: ArrayLike = 1.0) -> tuple[jax.Array, jax.Array]:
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
