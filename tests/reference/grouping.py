"""Plain Python reference of the paper's greedy, order-dependent object grouping.

Written from the paper's words (its real-world appendix) with lists and
loops, sharing no code with :mod:`matisse_jax.grouping`: the first pending
object starts a group; each later pending object joins only if its centre is
within ``radius`` of every centre already in the group; repeat on the objects
left. Padded objects (mask False) get -1.
"""

from __future__ import annotations


def squared_distance(a, b) -> float:
  return sum((float(x) - float(y)) ** 2 for x, y in zip(a, b))


def reference_groups(centers, mask=None, radius=0.5) -> list[int]:
  """Group id per object (consecutive from 0; -1 for padded objects)."""
  count = len(centers)
  mask = [True] * count if mask is None else [bool(m) for m in mask]
  labels = [-1] * count
  pending = [i for i in range(count) if mask[i]]
  group = 0
  while pending:
    members = [pending[0]]
    for j in pending[1:]:
      if all(squared_distance(centers[j], centers[i]) <= radius * radius for i in members):
        members.append(j)
    for i in members:
      labels[i] = group
    pending = [i for i in pending if i not in members]
    group += 1
  return labels


def reference_deadlines(labels, budget: int) -> list[int]:
  """Cumulative views by the end of each group id 0 .. O - 1, halves rounded up."""
  count = len(labels)
  sizes = [sum(1 for label in labels if label == g) for g in range(count)]
  total = max(sum(sizes), 1)
  deadlines, running = [], 0
  for size in sizes:
    running += size
    deadlines.append(int(budget * running / total + 0.5) if running else 0)
  return deadlines
