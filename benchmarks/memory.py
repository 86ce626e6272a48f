"""Evidence-memory update and vote: vectorized JAX against Stream3D's token loop.

Times one ``memory_update`` of V = 8 views into a full Q = 4096, D = 5 memory
(compile and steady state separately), the per-token Python loop that
Stream3D uses on the same inputs, and the same for ``memory_vote`` (K = 8;
by sorting the frames, and with a known frame bound by a dense table).
Checks that the results are identical before reporting the ratios.

Run: ``python -m benchmarks.memory``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import block, report, time_compile, time_steady, write_results
from tests.reference.memory import reference_update, reference_vote
from matisse_jax.memory import memory_init, memory_update, memory_vote

NUM_TOKENS = 4096
DEPTH = 5
NUM_VIEWS = 8
NUM_SELECTED = 8
NUM_OBJECTS = 6
NUM_FRAMES = 20  # frames 0..19 appear: the bound for the dense-table vote


def _views(rng, frames):
  """[V, Q] scores, 0 for the ~40% of tokens a view does not see."""
  evidence = rng.random((len(frames), NUM_TOKENS), np.float32)
  evidence[rng.random(evidence.shape) < 0.4] = 0.0
  return evidence, np.asarray(frames, np.int32)


def _problem(seed=0):
  """A memory filled by two earlier batches, and a batch that repeats frames."""
  rng = np.random.default_rng(seed)
  memory = memory_init(NUM_TOKENS, DEPTH)
  for frames in (range(0, 8), range(8, 16)):
    memory = memory_update(memory, *_views(rng, list(frames)))
  # Frames 12..15 come again, 16..19 are new.
  evidence, frames = _views(rng, [12, 13, 14, 15, 16, 17, 18, 19])
  return memory, evidence, frames


def measure() -> list[dict]:
  memory, evidence, frames = _problem()
  memory_np = (np.asarray(memory.evidence), np.asarray(memory.frames))
  evidence_j, frames_j = jnp.asarray(evidence), jnp.asarray(frames)
  shape = dict(V=NUM_VIEWS, Q=NUM_TOKENS, D=DEPTH)
  records = []

  # --- update -------------------------------------------------------------------
  update = jax.jit(memory_update)
  compile_s = time_compile(update, memory, evidence_j, frames_j)
  steady_s = time_steady(update, memory, evidence_j, frames_j, repeats=50)
  eager_s = time_steady(memory_update, memory, evidence, frames, repeats=50)
  reference_s = time_steady(reference_update, *memory_np, evidence, frames, repeats=5, warmup=1)
  out = block(update(memory, evidence_j, frames_j))
  ref_e, ref_f = reference_update(*memory_np, evidence, frames)
  identical = bool(np.array_equal(np.asarray(out.evidence), ref_e)
                   and np.array_equal(np.asarray(out.frames), ref_f))
  if not identical:
    raise AssertionError("memory_update differs from the reference loop")
  records += [
      report("memory_update.compile", compile_s, "s", **shape),
      report("memory_update.steady_jit", steady_s, "s", **shape),
      report("memory_update.steady_eager_checked", eager_s, "s", **shape,
             note="public call on host arrays, value checks included"),
      report("memory_update.reference_loop", reference_s, "s", **shape),
      report("memory_update.speedup_vs_loop", reference_s / steady_s, "x", **shape,
             identical=identical),
  ]

  # --- update, vmapped over objects ---------------------------------------------
  memories = jax.tree.map(lambda x: jnp.stack([x] * NUM_OBJECTS), memory)
  evidences = jnp.stack([jnp.roll(evidence_j, i, axis=1) for i in range(NUM_OBJECTS)])
  frames_b = jnp.broadcast_to(frames_j, (NUM_OBJECTS, NUM_VIEWS))
  batched = jax.jit(jax.vmap(memory_update))
  time_compile(batched, memories, evidences, frames_b)
  batched_s = time_steady(batched, memories, evidences, frames_b, repeats=20)
  first = jax.tree.map(lambda x: x[0], batched(memories, evidences, frames_b))
  if not (np.array_equal(np.asarray(first.frames), ref_f)
          and np.array_equal(np.asarray(first.evidence), ref_e)):
    raise AssertionError("vmapped memory_update differs from the reference loop")
  records.append(report("memory_update.vmap_per_object", batched_s / NUM_OBJECTS, "s",
                        **shape, objects=NUM_OBJECTS))

  # --- vote -----------------------------------------------------------------------
  vote = jax.jit(memory_vote, static_argnums=1)
  updated_np = (np.asarray(out.evidence), np.asarray(out.frames))
  vote_compile_s = time_compile(vote, out, NUM_SELECTED)
  vote_s = time_steady(vote, out, NUM_SELECTED, repeats=50)
  vote_reference_s = time_steady(reference_vote, *updated_np, NUM_SELECTED, repeats=5,
                                 warmup=1)
  same_vote = bool(np.array_equal(np.asarray(vote(out, NUM_SELECTED)),
                                  reference_vote(*updated_np, NUM_SELECTED)))
  if not same_vote:
    raise AssertionError("memory_vote differs from the reference ranking")
  vote_shape = dict(Q=NUM_TOKENS, D=DEPTH, K=NUM_SELECTED)
  records += [
      report("memory_vote.compile", vote_compile_s, "s", **vote_shape),
      report("memory_vote.steady_jit", vote_s, "s", **vote_shape),
      report("memory_vote.reference_loop", vote_reference_s, "s", **vote_shape),
      report("memory_vote.speedup_vs_loop", vote_reference_s / vote_s, "x", **vote_shape,
             identical=same_vote),
  ]
  dense_vote = jax.jit(lambda m: memory_vote(m, NUM_SELECTED, num_frames=NUM_FRAMES))
  time_compile(dense_vote, out)
  dense_s = time_steady(dense_vote, out, repeats=50)
  if not np.array_equal(np.asarray(dense_vote(out)), np.asarray(vote(out, NUM_SELECTED))):
    raise AssertionError("memory_vote with num_frames differs from the sorted path")
  records += [
      report("memory_vote.steady_jit_num_frames", dense_s, "s", **vote_shape,
             num_frames=NUM_FRAMES),
      report("memory_vote.speedup_vs_loop_num_frames", vote_reference_s / dense_s, "x",
             **vote_shape, num_frames=NUM_FRAMES),
  ]
  return records


if __name__ == "__main__":
  write_results("memory", measure())
