"""How well a generator's evidence tracks what each view showed (issue 26).

Labels come from the exact rendering of the true token cubes
(:mod:`benchmarks._exact_render`, one ray per pixel, a token is visible when
its cube is a ray's first hit), never from the planner's visibility kernel.
Every statistic is taken among the **surface tokens** (occupied, with an
empty face neighbour; the grid's outside counts as empty), so that it
measures seen against unseen, not surface against interior:

* per view: the AUC of that view's evidence for tokens it sees against
  tokens it does not;
* accumulated: the AUC of the summed evidence of the taken views for tokens
  some taken view sees against tokens none sees, in two ways:
  ``recomputed`` (every view's evidence re-read from the call on all views so
  far, what ``matisse_jax.app.learned`` does) and ``frozen`` (each view's
  evidence from the call when it was taken, kept as it was: a streaming
  memory).
"""

from __future__ import annotations

import numpy as np

from benchmarks._exact_render import ExactRenderer, TokenGroup


def surface_tokens(occupied: np.ndarray) -> np.ndarray:
  """[T^3] bool: occupied tokens of a [T, T, T] grid with an empty face neighbour."""
  padded = np.pad(np.asarray(occupied, bool), 1, constant_values=False)
  inner = padded[1:-1, 1:-1, 1:-1]
  enclosed = np.ones_like(inner)
  for axis in range(3):
    for shift in (-1, 1):
      enclosed &= np.roll(padded, shift, axis=axis)[1:-1, 1:-1, 1:-1]
  return (inner & ~enclosed).reshape(-1)


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
  """Area under the ROC curve of ``scores`` for ``labels`` (ties share ranks); NaN
  without both classes."""
  scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
  positives, negatives = int(labels.sum()), int((~labels).sum())
  if not positives or not negatives:
    return float("nan")
  order = np.argsort(scores, kind="mergesort")
  ranks = np.empty(len(scores))
  sorted_scores = scores[order]
  # Average ranks of ties.
  starts = np.flatnonzero(np.r_[True, sorted_scores[1:] != sorted_scores[:-1]])
  ends = np.r_[starts[1:], len(scores)]
  for start, end in zip(starts, ends):
    ranks[order[start:end]] = 0.5 * (start + end - 1) + 1.0
  return float((ranks[labels].sum() - positives * (positives + 1) / 2)
               / (positives * negatives))


def exact_visibility(centers: np.ndarray, occupied: np.ndarray, token_size: float,
                     cameras) -> np.ndarray:
  """[V, Q] bool: which true tokens each camera sees, by exact rendering of their cubes.

  Args:
    centers: [Q, 3] token centres; occupied: [Q] bool; token_size: cube edge.
    cameras: a sequence of ``(intrinsics [3, 3], world_from_camera [4, 4], width,
      height)``.
  """
  renderer = ExactRenderer([TokenGroup(centers, occupied, token_size)])
  return np.stack([renderer.visible(k, pose, width, height)
                   for k, pose, width, height in cameras])


def view_set_statistics(evidence_by_count: list[np.ndarray], visible: np.ndarray,
                        surface: np.ndarray) -> dict:
  """The evidence statistics of one view order.

  Args:
    evidence_by_count: entry ``k - 1`` is the [k, Q] evidence of the call on
      the first k views of the order.
    visible: [K, Q] bool exact visibility of the order's first K views.
    surface: [Q] bool surface tokens.

  Returns:
    per view count k (str): ``per_view_auc`` (mean over the k views of the
    call on k views), ``accumulated_auc`` (recomputed) and
    ``accumulated_auc_frozen``; NaN where a class is empty.
  """
  results = {}
  for k, evidence in enumerate(evidence_by_count, start=1):
    per_view = [auc(evidence[v][surface], visible[v][surface]) for v in range(k)]
    seen = visible[:k].any(axis=0)[surface]
    recomputed = evidence.sum(axis=0)[surface]
    frozen = sum(evidence_by_count[v][v] for v in range(k))[surface]
    results[str(k)] = dict(per_view_auc=float(np.nanmean(per_view)) if not np.all(
        np.isnan(per_view)) else float("nan"),
                           accumulated_auc=auc(recomputed, seen),
                           accumulated_auc_frozen=auc(frozen, seen))
  return results


def mean_statistics(rows: list[dict]) -> dict:
  """The NaN-skipping mean of :func:`view_set_statistics` results, per count and name."""
  counts = rows[0].keys()
  return {k: {name: float(np.nanmean([row[k][name] for row in rows]))
              for name in rows[0][k]} for k in counts}
