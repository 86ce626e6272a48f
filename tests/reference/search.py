"""Plain Python references of the discounted receding-horizon search.

The score of a branch ``b = (c_1..c_L)`` (docs/math.md, paper App. B)
is ``R(b) = sum_h gamma^(h-1) gains[c_h] w(c_h; acquired + c_1..c_(h-1))``
with ``w = 1 - lam exp(-rho^2 / (2 ell^2))``, ``rho`` the distance to the
nearest pose (``w = 1`` with no pose). Everything here is float64 and shares
no code with :mod:`matisse_jax.search`:

- :func:`reference_score` scores one branch straight from the definition;
- :func:`brute_force` enumerates every branch with ``itertools``;
- :func:`reference_branch_and_bound` is a depth-first branch and bound (one
  NumPy vector per node) for candidate sets too large to enumerate.
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def pose_distance(a, b, metric, center=None) -> float:
  """Euclidean distance, or the angle between the directions from ``center``."""
  if metric == "euclidean":
    return math.dist(a, b)
  u = [float(x) - float(c) for x, c in zip(a, center)]
  v = [float(x) - float(c) for x, c in zip(b, center)]
  cross = (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])
  return math.atan2(math.sqrt(sum(x * x for x in cross)), sum(x * y for x, y in zip(u, v)))


def exploration(candidate, poses, lam, ell, metric, center=None) -> float:
  """``w(candidate; poses)``: 1 without poses."""
  if not poses:
    return 1.0
  rho = min(pose_distance(candidate, pose, metric, center) for pose in poses)
  return 1.0 - lam * math.exp(-rho * rho / (2.0 * ell * ell))


def reference_score(branch, gains, candidates, acquired, acquired_mask, *, gamma, lam, ell,
                    metric="euclidean", center=None) -> float:
  """``R(branch)`` from the definition; entries of -1 (padding) are skipped."""
  candidates = np.asarray(candidates, np.float64).tolist()
  poses = [list(map(float, a)) for a, m in zip(np.asarray(acquired, np.float64), acquired_mask)
           if m]
  total = 0.0
  for depth, c in enumerate(int(c) for c in branch):
    if c < 0:
      continue
    w = exploration(candidates[c], poses, lam, ell, metric, center)
    total += gamma ** depth * float(gains[c]) * w
    poses.append(candidates[c])
  return total


def _factor_tables(gains, candidates, acquired, acquired_mask, lam, ell, metric, center):
  """Per-candidate factors given the acquired poses and given each candidate."""
  cand = np.asarray(candidates, np.float64).tolist()
  poses = [list(map(float, a)) for a, m in zip(np.asarray(acquired, np.float64), acquired_mask)
           if m]
  base = [exploration(c, poses, lam, ell, metric, center) for c in cand]
  pairwise = [[exploration(c, [p], lam, ell, metric, center) for c in cand] for p in cand]
  return [float(g) for g in gains], base, pairwise


def _branch_length(num_valid, horizon, allow_repeats):
  if allow_repeats:
    return horizon if num_valid else 0
  return min(num_valid, horizon)


def brute_force(gains, candidates, acquired, acquired_mask, valid, *, horizon, gamma, lam, ell,
                metric="euclidean", center=None, allow_repeats=False, first_views=None):
  """Scores every branch (``itertools``) and returns the best.

  Branches hold ``min(#valid, horizon)`` distinct valid candidates (or
  ``horizon`` valid candidates with repeats), padded with -1. Branches are
  visited in lexicographic order and only a strictly better one replaces
  the best, so ties go to the lexicographically smallest branch.

  Args:
    first_views: optional subset of first views to enumerate (the rest of
      each branch is unrestricted), to time a sample of a large problem.

  Returns:
    ``(best_score, best_branch, runner_up)``: the best value, the best branch
    (a tuple of ``horizon`` ints) and the best value of any other branch
    (-inf when there is none).
  """
  g, base, pairwise = _factor_tables(gains, candidates, acquired, acquired_mask, lam, ell,
                                     metric, center)
  indices = [i for i, v in enumerate(valid) if v]
  length = _branch_length(len(indices), horizon, allow_repeats)
  if allow_repeats:
    branches = itertools.product(indices, repeat=length)
  else:
    branches = itertools.permutations(indices, length)
  discount = [gamma ** h for h in range(horizon)]
  allowed_first = None if first_views is None else set(int(c) for c in first_views)
  best, best_branch, runner_up = -math.inf, None, -math.inf
  for branch in branches:
    if allowed_first is not None and branch and branch[0] not in allowed_first:
      continue
    total = 0.0
    for depth, c in enumerate(branch):
      w = base[c]
      for p in branch[:depth]:
        w = min(w, pairwise[p][c])
      total += discount[depth] * g[c] * w
    if total > best:
      best, runner_up, best_branch = total, best, branch
    elif total > runner_up:
      runner_up = total
  if best_branch is None:  # no valid candidate at all
    best = 0.0
    best_branch = ()
  return best, tuple(best_branch) + (-1,) * (horizon - len(best_branch)), runner_up


def reference_branch_and_bound(gains, candidates, acquired, acquired_mask, valid, *, horizon,
                               gamma, lam, ell, metric="euclidean", center=None,
                               allow_repeats=False):
  """Exact best score by a depth-first branch and bound (float64, recursive).

  The bound of a prefix is its value plus, for each remaining level, the
  discount times the next largest ``gains[c] * w(c; acquired + prefix)``
  over the candidates it may still visit (factors only shrink as poses are
  added). Children are visited by decreasing value.

  Returns:
    ``(best_score, best_branch, nodes)``: the optimum, one optimal branch and
    the number of expanded prefixes.
  """
  g, base, pairwise = _factor_tables(gains, candidates, acquired, acquired_mask, lam, ell,
                                     metric, center)
  g = np.asarray(g)
  pairwise = np.asarray(pairwise)
  valid = np.asarray(valid, bool)
  length = _branch_length(int(valid.sum()), horizon, allow_repeats)
  discount = np.array([gamma ** h for h in range(horizon)])
  best = [-math.inf, ()]
  nodes = [0]

  def visit(prefix, factor, allowed, value):
    depth = len(prefix)
    if depth == length:
      if value > best[0]:
        best[0], best[1] = value, tuple(prefix)
      return
    nodes[0] += 1
    reach = np.where(allowed, g * factor, 0.0)
    later = np.sort(reach)[::-1][:length - depth - 1]
    if allow_repeats:
      later = np.full(length - depth - 1, reach.max())
    tail = float(np.dot(discount[depth + 1:length], later))
    gain = discount[depth] * reach
    for c in np.argsort(-gain, kind="stable"):
      if not allowed[c]:
        continue
      child = value + gain[c]
      if child + tail <= best[0]:
        break  # children come by decreasing value and share the tail bound
      next_allowed = allowed if allow_repeats else allowed & (np.arange(len(g)) != c)
      visit(prefix + [int(c)], np.minimum(factor, pairwise[c]), next_allowed, child)

  visit([], np.asarray(base), valid, 0.0)
  if length == 0:
    best[0] = 0.0
  branch = best[1] + (-1,) * (horizon - len(best[1]))
  return best[0], branch, nodes[0]
