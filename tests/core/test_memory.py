"""Tests of the evidence memory against the per-token Stream3D loop and NumPy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tests.reference.memory import (reference_accumulated, reference_update,
                                    reference_vote)
import matisse_jax as mj
from matisse_jax import memory as memory_module
from matisse_jax.memory import (EvidenceMemory, accumulated_evidence, fuse_features,
                                memory_init, memory_update, memory_vote, posterior)

EMPTY = EvidenceMemory.EMPTY
# Few distinct values, so that ties and zeros are frequent; all are exact in
# float32 and their sums are exact too, so mean-score ties are real ties.
TIE_VALUES = np.array([0.0, 0.0, 0.25, 0.5, 0.5, 1.0, 1.5, 2.0], np.float32)


def _random_batch(rng, num_views, num_tokens, *, num_frames, ties):
  if ties:
    evidence = rng.choice(TIE_VALUES, size=(num_views, num_tokens))
  else:
    evidence = rng.random((num_views, num_tokens), np.float32)
    evidence[rng.random((num_views, num_tokens)) < 0.3] = 0.0
  frames = rng.integers(0, num_frames, num_views).astype(np.int32)
  return evidence.astype(np.float32), frames


def _stream(seed, *, num_tokens, num_views, steps, num_frames, ties):
  rng = np.random.default_rng(seed)
  return [_random_batch(rng, num_views, num_tokens, num_frames=num_frames, ties=ties)
          for _ in range(steps)]


def _assert_memory_equal(memory, evidence, frames):
  np.testing.assert_array_equal(np.asarray(memory.frames), frames)
  np.testing.assert_array_equal(np.asarray(memory.evidence), evidence)


def _assert_memory_invariants(memory):
  evidence = np.asarray(memory.evidence)
  frames = np.asarray(memory.frames)
  assert evidence.dtype == np.float32 and frames.dtype == np.int32
  filled = frames != EMPTY
  for row_e, row_f, row_filled in zip(evidence, frames, filled):
    count = int(row_filled.sum())
    assert row_filled[:count].all() and not row_filled[count:].any(), "empty slots last"
    assert (row_e[count:] == 0).all()
    assert (row_e[:count] > 0).all(), "a filled slot is a vote with a score > 0"
    assert len(set(row_f[:count].tolist())) == count, "no duplicate frame in a row"
    pairs = list(zip((-row_e[:count]).tolist(), row_f[:count].tolist()))
    assert pairs == sorted(pairs), "score descending, ties by smaller frame"


# --- memory_init ------------------------------------------------------------------



def _replay_against_reference(memory, stream):
  """Feeds every (evidence, frames) batch to both updates; equal after each one."""
  ref_e, ref_f = np.asarray(memory.evidence), np.asarray(memory.frames)
  for evidence, frames in stream:
    memory = memory_update(memory, evidence, frames)
    ref_e, ref_f = reference_update(ref_e, ref_f, evidence, frames)
    _assert_memory_equal(memory, ref_e, ref_f)
  _assert_memory_invariants(memory)

def test_init_is_empty_with_requested_sizes():
  memory = memory_init(7, 3)
  assert memory.num_tokens == 7 and memory.depth == 3
  assert memory.evidence.shape == (7, 3) and memory.evidence.dtype == jnp.float32
  assert memory.frames.dtype == jnp.int32
  assert not np.asarray(memory.filled).any()
  np.testing.assert_array_equal(np.asarray(accumulated_evidence(memory)), np.zeros(7))


@pytest.mark.parametrize("num_tokens,depth,name", [(0, 5, "num_tokens"), (4, 0, "depth"),
                                                    (-1, 5, "num_tokens"), (4, 2.0, "depth")])
def test_init_rejects_bad_sizes(num_tokens, depth, name):
  with pytest.raises(ValueError, match=name):
    memory_init(num_tokens, depth)


def test_memory_is_a_pytree_with_two_leaves():
  memory = memory_init(4, 2)
  leaves, treedef = jax.tree_util.tree_flatten(memory)
  assert len(leaves) == 2
  rebuilt = jax.tree_util.tree_unflatten(treedef, leaves)
  assert isinstance(rebuilt, EvidenceMemory)


# --- memory_update ----------------------------------------------------------------


# Each (Q, D, V) compiles its own kernel: besides the degenerate (1, 1, 1), one
# full block of V = 8 and V < D with an odd Q, these are the sizes of other
# tests (order independence, the hypothesis invariants, the vote helper), whose
# programs they share: D = 1 with V > D, V > D, and V < D with Q a multiple of 8.
@pytest.mark.parametrize("ties", [True, False])
@pytest.mark.parametrize("num_tokens,depth,num_views", [
    (1, 1, 1), (5, 1, 6), (9, 3, 2), (17, 5, 8), (6, 2, 5), (40, 5, 4)])
def test_update_matches_reference_loop(num_tokens, depth, num_views, ties):
  for seed in range(8):
    stream = _stream(seed, num_tokens=num_tokens, num_views=num_views,
                     steps=4, num_frames=6, ties=ties)
    memory = memory_init(num_tokens, depth)
    _replay_against_reference(memory, stream)


def test_repeated_frame_keeps_max_of_old_and_new():
  memory = memory_init(2, 3)
  memory = memory_update(memory, np.array([[1.0, 2.0], [0.5, 0.5]], np.float32), [4, 7])
  # Frame 4 comes again: higher on token 0, lower on token 1.
  memory = memory_update(memory, np.array([[3.0, 1.0]], np.float32), [4])
  np.testing.assert_array_equal(np.asarray(memory.frames), [[4, 7, EMPTY], [4, 7, EMPTY]])
  np.testing.assert_array_equal(np.asarray(memory.evidence), [[3.0, 0.5, 0.0],
                                                              [2.0, 0.5, 0.0]])


def test_duplicate_frames_in_one_batch_take_the_max():
  memory = memory_init(3, 2)
  evidence = np.array([[0.2, 0.9, 0.0], [0.7, 0.1, 0.0], [0.4, 0.4, 0.3]], np.float32)
  memory = memory_update(memory, evidence, [2, 2, 5])
  np.testing.assert_array_equal(np.asarray(memory.frames), [[2, 5], [2, 5], [5, EMPTY]])
  np.testing.assert_array_equal(np.asarray(memory.evidence),
                                np.array([[0.7, 0.4], [0.9, 0.4], [0.3, 0.0]], np.float32))


def test_zero_scores_do_not_occupy_slots():
  memory = memory_update(memory_init(3, 2), np.zeros((4, 3), np.float32), [0, 1, 2, 3])
  assert not np.asarray(memory.filled).any()
  memory = memory_update(memory, np.array([[1.0, 0.0, 0.5]], np.float32), [6])
  # A later zero from a frame already stored neither removes nor lowers it.
  memory = memory_update(memory, np.array([[0.0, 0.0, 0.0]], np.float32), [6])
  np.testing.assert_array_equal(np.asarray(memory.frames), [[6, EMPTY], [EMPTY, EMPTY],
                                                            [6, EMPTY]])
  np.testing.assert_array_equal(np.asarray(memory.evidence)[:, 0], [1.0, 0.0, 0.5])
  np.testing.assert_array_equal(np.asarray(memory_vote(memory, 2)), [6, EMPTY])


def test_equal_scores_prefer_the_smaller_frame():
  memory = memory_update(memory_init(1, 2), np.ones((3, 1), np.float32), [9, 3, 5])
  np.testing.assert_array_equal(np.asarray(memory.frames), [[3, 5]])


def test_update_with_no_views_keeps_the_memory():
  stream = _stream(0, num_tokens=8, num_views=4, steps=2, num_frames=5, ties=True)
  memory = memory_init(8, 3)
  for evidence, frames in stream:
    memory = memory_update(memory, evidence, frames)
  same = memory_update(memory, np.zeros((0, 8), np.float32), np.zeros((0,), np.int32))
  _assert_memory_equal(same, np.asarray(memory.evidence), np.asarray(memory.frames))


def _pad_views(evidence, frames, num_views):
  """Pads a batch with zero-score views (not votes), to keep shapes and compiles few."""
  pad = num_views - len(frames)
  evidence = np.concatenate([evidence, np.zeros((pad,) + evidence.shape[1:], np.float32)])
  frames = np.concatenate([frames, np.zeros((pad,), np.int32)]).astype(np.int32)
  return evidence, frames


def test_zero_score_padding_views_change_nothing():
  stream = _stream(2, num_tokens=10, num_views=3, steps=3, num_frames=5, ties=True)
  memory = padded = memory_init(10, 3)
  for evidence, frames in stream:
    memory = memory_update(memory, evidence, frames)
    # The padding views reuse frame 0, which may also be a real view's frame.
    padded = memory_update(padded, *_pad_views(evidence, frames, 6))
  _assert_memory_equal(padded, np.asarray(memory.evidence), np.asarray(memory.frames))


_small_batches = st.integers(1, 5).flatmap(lambda v: st.tuples(
    hnp.arrays(np.float32, (v, 6), elements=st.sampled_from(TIE_VALUES.tolist())),
    hnp.arrays(np.int32, (v,), elements=st.integers(0, 7))))


@given(batches=st.lists(_small_batches, min_size=1, max_size=4),
       depth=st.sampled_from([1, 2, 4]))
def test_update_invariants_and_reference(batches, depth):
  memory = memory_init(6, depth)
  ref_e, ref_f = np.asarray(memory.evidence), np.asarray(memory.frames)
  for evidence, frames in batches:
    memory = memory_update(memory, *_pad_views(evidence, frames, 5))
    ref_e, ref_f = reference_update(ref_e, ref_f, evidence, frames)
    _assert_memory_invariants(memory)
  _assert_memory_equal(memory, ref_e, ref_f)


@given(evidence=hnp.arrays(np.float32, (6, 5), elements=st.sampled_from(TIE_VALUES.tolist())),
       frames=st.permutations(list(range(10))).map(lambda p: np.array(p[:6], np.int32)),
       split=st.integers(0, 6), perm=st.permutations(list(range(6))),
       depth=st.sampled_from([1, 3]))
def test_update_order_independent_for_distinct_frames(evidence, frames, split, perm, depth):
  start = memory_update(memory_init(5, depth), evidence[::2] * 0.5, frames[::2])
  one = memory_update(start, evidence, frames)
  two = memory_update(memory_update(start, *_pad_views(evidence[:split], frames[:split], 6)),
                      *_pad_views(evidence[split:], frames[split:], 6))
  perm = np.asarray(perm)
  shuffled = memory_update(start, evidence[perm], frames[perm])
  for other in (two, shuffled):
    _assert_memory_equal(other, np.asarray(one.evidence), np.asarray(one.frames))


def test_vmap_over_objects_equals_a_loop():
  num_objects, num_tokens, depth = 3, 10, 3
  rng = np.random.default_rng(3)
  memories = [memory_init(num_tokens, depth) for _ in range(num_objects)]
  batched = jax.tree.map(lambda *xs: jnp.stack(xs), *memories)
  update = jax.vmap(memory_update)
  for _ in range(3):
    # 3 views of 10 tokens, depth 3: the unbatched kernel of the padding test.
    batch = [_random_batch(rng, 3, num_tokens, num_frames=6, ties=True)
             for _ in range(num_objects)]
    evidence = np.stack([b[0] for b in batch])
    frames = np.stack([b[1] for b in batch])
    batched = update(batched, evidence, frames)
    memories = [memory_update(m, e, f) for m, (e, f) in zip(memories, batch)]
  assert batched.batch_shape == (num_objects,)
  for i, memory in enumerate(memories):
    _assert_memory_equal(memory, np.asarray(batched.evidence[i]), np.asarray(batched.frames[i]))
  votes = jax.vmap(memory_vote, in_axes=(0, None))(batched, 4)
  for i, memory in enumerate(memories):
    np.testing.assert_array_equal(np.asarray(votes[i]), np.asarray(memory_vote(memory, 4)))


# Each V compiles its own kernel: 9 views are two blocks (as 13 would be), 20 three.
@pytest.mark.parametrize("num_views", [9, 20])
def test_long_batches_match_reference_loop(num_views):
  # More views than one unrolled block of the kernel: the loop over blocks,
  # with a padded last block; frames repeat within and across the batches.
  for seed in range(3):
    stream = _stream(seed, num_tokens=21, num_views=num_views, steps=3, num_frames=7,
                     ties=seed != 1)
    memory = memory_init(21, 4)
    _replay_against_reference(memory, stream)


def test_vmap_of_a_long_batch_equals_a_loop():
  rng = np.random.default_rng(7)
  batch = [_random_batch(rng, 11, 9, num_frames=5, ties=True) for _ in range(3)]
  # The first 2 views: the (9, 3, 2) kernel of the reference-loop test.
  memories = [memory_update(memory_init(9, 3), e[:2], f[:2]) for e, f in batch]
  batched = jax.tree.map(lambda *xs: jnp.stack(xs), *memories)
  batched = jax.vmap(memory_update)(batched, np.stack([e for e, _ in batch]),
                                    np.stack([f for _, f in batch]))
  for i, (memory, (evidence, frames)) in enumerate(zip(memories, batch)):
    ref_e, ref_f = reference_update(np.asarray(memory.evidence), np.asarray(memory.frames),
                                    evidence, frames)
    _assert_memory_equal(jax.tree.map(lambda x: x[i], batched), ref_e, ref_f)


def test_subnormal_scores_are_votes():
  # Compared as floats, XLA:CPU would flush these to 0; the reference loop
  # counts every score > 0 as a vote.
  evidence = np.array([[1e-45, 0.0, 2.0], [1e-40, 1e-45, 0.0]], np.float32)
  frames = np.array([3, 1], np.int32)
  memory = memory_update(memory_init(3, 2), evidence, frames)
  empty = memory_init(3, 2)
  ref_e, ref_f = reference_update(np.asarray(empty.evidence), np.asarray(empty.frames),
                                  evidence, frames)
  _assert_memory_equal(memory, ref_e, ref_f)
  np.testing.assert_array_equal(np.asarray(memory.frames), [[1, 3], [1, EMPTY], [3, EMPTY]])


def test_very_deep_memory_matches_reference_loop():
  # Past this depth the kernel finds the rank and the matching slot by two
  # sums instead of one packed sum.
  depth = memory_module._MAX_PACKED_DEPTH + 3
  stream = _stream(4, num_tokens=3, num_views=6, steps=3, num_frames=9, ties=True)
  memory = memory_init(3, depth)
  ref_e, ref_f = np.asarray(memory.evidence), np.asarray(memory.frames)
  for evidence, frames in stream:
    memory = memory_update(memory, evidence, frames)
    ref_e, ref_f = reference_update(ref_e, ref_f, evidence, frames)
    _assert_memory_equal(memory, ref_e, ref_f)


def test_jit_equals_eager():
  stream = _stream(5, num_tokens=12, num_views=5, steps=3, num_frames=8, ties=False)
  eager = jitted = memory_init(12, 4)
  update = jax.jit(memory_update)
  for evidence, frames in stream:
    eager = memory_update(eager, evidence, frames)
    jitted = update(jitted, jnp.asarray(evidence), jnp.asarray(frames))
  _assert_memory_equal(jitted, np.asarray(eager.evidence), np.asarray(eager.frames))
  np.testing.assert_array_equal(np.asarray(jax.jit(memory_vote, static_argnums=1)(jitted, 5)),
                                np.asarray(memory_vote(eager, 5)))


def test_jitted_update_does_not_retrace():
  traces = []

  def step(memory, evidence, frames):
    traces.append(None)
    return memory_update(memory, evidence, frames)

  update = jax.jit(step)
  stream = _stream(1, num_tokens=16, num_views=4, steps=3, num_frames=9, ties=True)
  memory = memory_init(16, 3)
  for evidence, frames in stream:
    memory = update(memory, evidence, frames)
  assert len(traces) == 1
  assert update._cache_size() == 1


@pytest.mark.parametrize("make_args,match", [
    (lambda m: (np.ones((2, 5), np.float32), [0, 1]), "evidence"),  # Q mismatch
    (lambda m: (np.ones((2, 4), np.float32), [0, 1, 2]), "frames"),
    (lambda m: (np.ones((4,), np.float32), [0]), "evidence"),
    (lambda m: (np.ones((2, 4), np.int32), [0, 1]), "evidence"),
    (lambda m: (np.ones((2, 4), np.float32), np.array([0.0, 1.0])), "frames"),
    (lambda m: (-np.ones((2, 4), np.float32), [0, 1]), "evidence"),
    (lambda m: (np.full((2, 4), np.nan, np.float32), [0, 1]), "evidence"),
    (lambda m: (np.full((2, 4), np.inf, np.float32), [0, 1]), "evidence"),
    (lambda m: (np.ones((2, 4), np.float32), [0, -1]), "frames"),
])
def test_update_rejects_bad_inputs(make_args, match):
  memory = memory_init(4, 2)
  with pytest.raises(ValueError, match=match):
    memory_update(memory, *make_args(memory))


def test_update_rejects_a_batched_or_foreign_memory():
  batched = jax.tree.map(lambda x: jnp.stack([x, x]), memory_init(4, 2))
  with pytest.raises(ValueError, match="memory"):
    memory_update(batched, np.ones((1, 4), np.float32), [0])
  with pytest.raises(ValueError, match="memory"):
    memory_update((np.zeros((4, 2)), np.zeros((4, 2))), np.ones((1, 4), np.float32), [0])


def test_value_checks_are_skipped_under_jit():
  memory = memory_init(3, 2)
  bad = jnp.array([[-1.0, jnp.nan, 2.0]], jnp.float32)
  out = jax.jit(memory_update)(memory, bad, jnp.array([4]))
  # Under a trace, negative and NaN scores are simply not votes.
  np.testing.assert_array_equal(np.asarray(out.frames), [[EMPTY, EMPTY], [EMPTY, EMPTY],
                                                         [4, EMPTY]])
  out = jax.jit(memory_update)(memory, jnp.ones((1, 3)), jnp.array([-3]))
  assert not np.asarray(out.filled).any()


# --- memory_vote ------------------------------------------------------------------


def _random_memory(seed, *, num_tokens, depth, num_frames, ties, steps=3, num_views=4):
  memory = memory_init(num_tokens, depth)
  for evidence, frames in _stream(seed, num_tokens=num_tokens, num_views=num_views, steps=steps,
                                  num_frames=num_frames, ties=ties):
    memory = memory_update(memory, evidence, frames)
  return memory


# The dense-table path gets a tight or a loose bound on the frames, alternately
# per case (the bound is static: one per case keeps the compiled programs few).
@pytest.mark.parametrize("ties", [True, False])
@pytest.mark.parametrize("num_tokens,depth,num_frames,k,loose", [
    (1, 1, 3, 1, False), (6, 2, 5, 8, True), (20, 3, 12, 8, False), (40, 5, 30, 4, True),
    (3, 2, 4, 20, False), (40, 5, 30, 24, True)])
def test_vote_matches_brute_force_ranking(num_tokens, depth, num_frames, k, loose, ties):
  bound = num_frames + 7 * loose
  for seed in range(8):
    memory = _random_memory(seed, num_tokens=num_tokens, depth=depth,
                            num_frames=num_frames, ties=ties)
    expected = reference_vote(np.asarray(memory.evidence), np.asarray(memory.frames), k)
    np.testing.assert_array_equal(np.asarray(memory_vote(memory, k)), expected)
    np.testing.assert_array_equal(np.asarray(memory_vote(memory, k, num_frames=bound)),
                                  expected)


def test_vote_rejects_frames_outside_num_frames():
  memory = memory_update(memory_init(2, 2), np.ones((1, 2), np.float32), [5])
  with pytest.raises(ValueError, match="num_frames"):
    memory_vote(memory, 2, num_frames=5)
  with pytest.raises(ValueError, match="num_frames"):
    memory_vote(memory, 2, num_frames=0)
  # Under a trace the out-of-range frame just gets no votes.
  vote = jax.jit(lambda m: memory_vote(m, 2, num_frames=5))
  np.testing.assert_array_equal(np.asarray(vote(memory)), [EMPTY, EMPTY])


def test_vote_handles_large_and_sparse_frame_indices():
  frames = np.array([[1_000_000, 7], [7, EMPTY], [2**31 - 1, 1_000_000]], np.int32)
  evidence = np.where(frames == EMPTY, 0.0, np.array([[1.0, 2.0], [3.0, 0.0], [9.0, 0.5]]))
  memory = EvidenceMemory(evidence=jnp.asarray(evidence, jnp.float32),
                          frames=jnp.asarray(frames))
  expected = reference_vote(evidence, frames, 6)  # k = 6 and [3, 2]: the next test's program
  np.testing.assert_array_equal(np.asarray(memory_vote(memory, 6)), expected)


def test_vote_ranks_count_then_mean_then_frame():
  # Frame 5: 2 votes; frames 1 and 3: 1 vote each with equal means; frame 8:
  # 1 vote with a higher mean.
  frames = np.array([[5, 3], [5, 1], [8, EMPTY]], np.int32)
  evidence = np.array([[0.1, 0.5], [0.1, 0.5], [0.9, 0.0]], np.float32)
  memory = EvidenceMemory(evidence=jnp.asarray(evidence), frames=jnp.asarray(frames))
  np.testing.assert_array_equal(np.asarray(memory_vote(memory, 6)), [5, 8, 1, 3, EMPTY, EMPTY])


def test_vote_of_an_empty_memory_is_all_empty():
  # [3, 2] and k = 6: the program of the two tests above.
  np.testing.assert_array_equal(np.asarray(memory_vote(memory_init(3, 2), 6)), [EMPTY] * 6)


@pytest.mark.parametrize("k", [0, -2, 1.5])
def test_vote_rejects_bad_k(k):
  with pytest.raises(ValueError, match="k"):
    memory_vote(memory_init(3, 2), k)


# --- accumulated evidence -----------------------------------------------------------


@pytest.mark.parametrize("ties", [True, False])
def test_accumulated_evidence_matches_loop(ties):
  rng = np.random.default_rng(11)
  for seed in range(10):
    # Q = 20, D = 3: the update program of the vote test's (20, 3) memories.
    memory = _random_memory(seed, num_tokens=20, depth=3, num_frames=8, ties=ties)
    selected = rng.integers(-1, 9, size=5).astype(np.int32)
    expected = reference_accumulated(np.asarray(memory.evidence), np.asarray(memory.frames),
                                     selected)
    np.testing.assert_allclose(np.asarray(accumulated_evidence(memory, selected)), expected,
                               rtol=1e-6)
    everything = reference_accumulated(np.asarray(memory.evidence),
                                       np.asarray(memory.frames), np.arange(8))
    np.testing.assert_allclose(np.asarray(accumulated_evidence(memory)), everything, rtol=1e-6)


def test_accumulated_evidence_of_no_frames_is_zero():
  memory = _random_memory(0, num_tokens=6, depth=2, num_frames=4, ties=True)  # vote test's Q, D
  out = accumulated_evidence(memory, np.array([EMPTY, EMPTY], np.int32))
  np.testing.assert_array_equal(np.asarray(out), np.zeros(6))


def test_accumulated_evidence_broadcasts_over_objects():
  memories = [_random_memory(s, num_tokens=6, depth=2, num_frames=5, ties=False)
              for s in range(3)]
  batched = jax.tree.map(lambda *xs: jnp.stack(xs), *memories)
  selected = np.array([[0, 1], [2, EMPTY], [4, 3]], np.int32)
  out = accumulated_evidence(batched, selected)
  assert out.shape == (3, 6)
  for i, memory in enumerate(memories):
    np.testing.assert_array_equal(np.asarray(out[i]),
                                  np.asarray(accumulated_evidence(memory, selected[i])))


def test_accumulated_evidence_rejects_bad_frames():
  memory = memory_init(3, 2)
  with pytest.raises(ValueError, match="frames"):
    accumulated_evidence(memory, np.array([0.0, 1.0]))
  with pytest.raises(ValueError, match="frames"):
    accumulated_evidence(memory, np.array([0, -2]))


# --- fusion and posterior -----------------------------------------------------------


def _fusion_problem(seed, num_views=4, num_tokens=9, channels=3):
  rng = np.random.default_rng(seed)
  weights = rng.random((num_views, num_tokens)).astype(np.float32)
  weights[rng.random((num_views, num_tokens)) < 0.3] = 0.0
  weights[:, 0] = 0.0  # a token that no view supports
  features = rng.normal(size=(num_views, num_tokens, channels)).astype(np.float32)
  prior_mean = rng.normal(size=(num_tokens, channels)).astype(np.float32)
  return weights, features, prior_mean


def _numpy_fuse(weights, features):
  weights = weights.astype(np.float64)
  features = features.astype(np.float64)
  out = np.zeros(features.shape[1:])
  for q in range(weights.shape[1]):
    total = weights[:, q].sum()
    if total > 0:
      out[q] = (weights[:, q, None] * features[:, q]).sum(0) / total
  return out


def test_fuse_matches_numpy_and_is_nan_free():
  for seed in range(5):
    weights, features, _ = _fusion_problem(seed)
    fused = np.asarray(fuse_features(weights, features))
    assert np.isfinite(fused).all()
    np.testing.assert_allclose(fused, _numpy_fuse(weights, features), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(fused[0], 0.0)


@pytest.mark.parametrize("alpha,sigma", [(1.0, 1.0), (0.1, 2.0), (25.0, 0.5)])
def test_posterior_matches_theorem_1(alpha, sigma):
  weights, features, prior_mean = _fusion_problem(7)
  mean, variance = posterior(weights, features, prior_mean=prior_mean, alpha=alpha, sigma=sigma)
  w = weights.astype(np.float64)
  evidence = w.sum(0)
  expected_mean = ((alpha * prior_mean + np.einsum("vq,vqc->qc", w, features))
                   / (alpha + evidence)[:, None])
  np.testing.assert_allclose(np.asarray(mean), expected_mean, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.asarray(variance), sigma**2 / (alpha + evidence), rtol=1e-6)
  # The exact relation to Stream3D's fusion.
  fused = _numpy_fuse(weights, features)
  mixture = (alpha / (alpha + evidence))[:, None] * prior_mean + \
      (evidence / (alpha + evidence))[:, None] * fused
  np.testing.assert_allclose(np.asarray(mean), mixture, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.asarray(mean)[0], prior_mean[0], rtol=1e-6)


def test_posterior_broadcasts_the_prior_mean():
  weights, features, _ = _fusion_problem(2)
  scalar, _ = posterior(weights, features, prior_mean=0.5, alpha=2.0)
  full, _ = posterior(weights, features, prior_mean=np.full(features.shape[1:], 0.5),
                      alpha=2.0)
  np.testing.assert_allclose(np.asarray(scalar), np.asarray(full), rtol=1e-6)


@given(weights=hnp.arrays(np.float64, (3, 4),
                         elements=st.one_of(st.just(0.0), st.floats(1e-3, 1e3))),
       features=hnp.arrays(np.float64, (3, 4, 2), elements=st.floats(-1e3, 1e3)),
       alpha=st.floats(1e-2, 1e2))
def test_posterior_float32_is_close_to_float64(weights, features, alpha):
  mean, variance = posterior(weights.astype(np.float32), features.astype(np.float32),
                             prior_mean=0.0, alpha=np.float32(alpha))
  evidence = weights.sum(0)
  expected = np.einsum("vq,vqc->qc", weights, features) / (alpha + evidence)[:, None]
  scale = np.abs(features).max() + 1.0
  np.testing.assert_allclose(np.asarray(mean), expected, rtol=1e-4, atol=1e-5 * scale)
  np.testing.assert_allclose(np.asarray(variance), 1.0 / (alpha + evidence), rtol=1e-5)
  fused = fuse_features(weights.astype(np.float32), features.astype(np.float32))
  np.testing.assert_allclose(np.asarray(fused), _numpy_fuse(weights, features), rtol=1e-4,
                             atol=1e-5 * scale)


def test_posterior_vmaps_over_alpha():
  weights, features, prior_mean = _fusion_problem(4)
  alphas = jnp.array([0.5, 1.0, 4.0])
  means, variances = jax.vmap(
      lambda a: posterior(weights, features, prior_mean=prior_mean, alpha=a))(alphas)
  for i, alpha in enumerate(np.asarray(alphas)):
    mean, variance = posterior(weights, features, prior_mean=prior_mean, alpha=float(alpha))
    np.testing.assert_allclose(np.asarray(means[i]), np.asarray(mean), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(variances[i]), np.asarray(variance), rtol=1e-6)


@pytest.mark.parametrize("alpha", [0.0, -1.0, np.nan])
def test_posterior_rejects_bad_alpha(alpha):
  weights, features, prior_mean = _fusion_problem(0)
  with pytest.raises(ValueError, match="alpha"):
    posterior(weights, features, prior_mean=prior_mean, alpha=alpha)


def test_posterior_skips_value_checks_under_jit():
  weights, features, prior_mean = _fusion_problem(0)
  fn = jax.jit(lambda a: posterior(weights, features, prior_mean=prior_mean, alpha=a))
  mean, variance = fn(jnp.float32(0.0))  # alpha = 0 is only rejected when concrete
  assert mean.shape == prior_mean.shape and variance.shape == (weights.shape[1],)


@pytest.mark.parametrize("make_args,match", [
    (lambda w, f: (w[:, :-1], f), "features"),
    (lambda w, f: (w[0], f), "weights"),
    (lambda w, f: (w, f[..., 0]), "features"),
    (lambda w, f: (-w, f), "weights"),
    (lambda w, f: ((w > 0).astype(np.int32), f), "weights"),
])
def test_fusion_rejects_bad_inputs(make_args, match):
  weights, features, prior_mean = _fusion_problem(0)
  weights, features = make_args(weights, features)
  with pytest.raises(ValueError, match=match):
    fuse_features(weights, features)
  with pytest.raises(ValueError, match=match):
    posterior(weights, features, prior_mean=0.0, alpha=1.0)


def test_posterior_rejects_a_prior_mean_of_the_wrong_shape():
  weights, features, _ = _fusion_problem(0)
  with pytest.raises(ValueError, match="prior_mean"):
    posterior(weights, features, prior_mean=np.zeros((2, 3)), alpha=1.0)
  with pytest.raises(ValueError, match="prior_mean"):
    posterior(weights, features, prior_mean=np.zeros((2,) + features.shape[1:]), alpha=1.0)
  with pytest.raises(ValueError, match="alpha"):
    posterior(weights, features, prior_mean=0.0, alpha=np.ones(3))


def test_total_evidence_is_a_deprecated_alias_of_accumulated_evidence():
  memory = memory_update(memory_init(4, 2), jnp.array([[0.5, 0.0, 1.0, 2.0]]), jnp.array([3]))
  with pytest.warns(DeprecationWarning, match="accumulated_evidence"):
    total = mj.total_evidence(memory)
  np.testing.assert_array_equal(total, accumulated_evidence(memory))
  np.testing.assert_array_equal(accumulated_evidence(memory), [0.5, 0.0, 1.0, 2.0])
