"""Plain per-token Python reference of Stream3D's Adaptive Evidential Memory.

This is the loop formulation of docs/math.md (the public Stream3D code
updates its memory with Python loops over tokens). It is deliberately
straightforward and shares no code with :mod:`matisse_jax.memory`; the tests
and the benchmark compare the vectorized version against it.

Conventions match :mod:`matisse_jax.memory`: frame ``-1`` marks an empty slot,
and a new score of exactly 0 is not a vote (it does not occupy a slot).
"""

from __future__ import annotations

import numpy as np

EMPTY = -1


def reference_update(evidence_memory, frame_memory, evidence, frames):
  """Per-token loop update of the memory.

  Args:
    evidence_memory: [Q, D] retained scores (0 in empty slots).
    frame_memory: [Q, D] frame indices (-1 in empty slots).
    evidence: [V, Q] new non-negative scores, one row per view.
    frames: [V] frame index of each view.

  Returns:
    ``(evidence_memory, frame_memory)``: new float32 [Q, D] and int32 [Q, D].
  """
  evidence_memory = np.asarray(evidence_memory, np.float32)
  frame_memory = np.asarray(frame_memory, np.int64)
  evidence = np.asarray(evidence, np.float32)
  frames = np.asarray(frames, np.int64)
  num_tokens, depth = evidence_memory.shape
  out_evidence = np.zeros((num_tokens, depth), np.float32)
  out_frames = np.full((num_tokens, depth), EMPTY, np.int32)
  for q in range(num_tokens):
    best = {}
    for slot in range(depth):
      frame = int(frame_memory[q, slot])
      if frame == EMPTY:
        continue
      score = float(evidence_memory[q, slot])
      if frame not in best or score > best[frame]:
        best[frame] = score
    for v in range(len(frames)):
      score = float(evidence[v, q])
      if score <= 0.0:
        continue
      frame = int(frames[v])
      if frame not in best or score > best[frame]:
        best[frame] = score
    ranked = sorted(best.items(), key=lambda item: (-item[1], item[0]))[:depth]
    for slot, (frame, score) in enumerate(ranked):
      out_evidence[q, slot] = score
      out_frames[q, slot] = frame
  return out_evidence, out_frames


def reference_vote(evidence_memory, frame_memory, k):
  """Frames ranked by votes, then mean score of the votes, then frame index.

  Args:
    evidence_memory: [Q, D] retained scores.
    frame_memory: [Q, D] frame indices (-1 in empty slots).
    k: number of frames to return.

  Returns:
    int32 [k] frame indices, padded with -1.
  """
  counts = {}
  sums = {}
  num_tokens, depth = np.shape(frame_memory)
  for q in range(num_tokens):
    for slot in range(depth):
      frame = int(frame_memory[q, slot])
      if frame == EMPTY:
        continue
      counts[frame] = counts.get(frame, 0) + 1
      sums[frame] = sums.get(frame, 0.0) + float(evidence_memory[q, slot])
  ranked = sorted(counts, key=lambda f: (-counts[f], -sums[f] / counts[f], f))[:k]
  return np.array(ranked + [EMPTY] * (k - len(ranked)), np.int32)


def reference_accumulated(evidence_memory, frame_memory, frames):
  """Per-token sum of the retained scores of the slots whose frame is in ``frames``.

  Args:
    evidence_memory: [Q, D] retained scores.
    frame_memory: [Q, D] frame indices (-1 in empty slots).
    frames: [S] selected frames; -1 entries are ignored.

  Returns:
    float64 [Q] accumulated evidence.
  """
  selected = {int(f) for f in np.asarray(frames).ravel() if int(f) != EMPTY}
  num_tokens, depth = np.shape(frame_memory)
  out = np.zeros(num_tokens, np.float64)
  for q in range(num_tokens):
    for slot in range(depth):
      if int(frame_memory[q, slot]) in selected:
        out[q] += float(evidence_memory[q, slot])
  return out
