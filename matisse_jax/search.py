"""Discounted receding-horizon search over branches of candidate views.

A branch ``b = (c_1, ..., c_L)`` is scored (paper App. B) as

  ``R(b) = sum_h gamma^(h-1) * gains[c_h] * w(c_h; acquired + {c_1..c_(h-1)})``

with ``w`` the exploration factor of :func:`matisse_jax.exploration_factor`.
The gains stay fixed during the search (hypothetical views never update the
evidence), so any gain vector works: the evidential gain of Matisse, or an
occupancy/frontier gain for an occupancy receding-horizon baseline.

Because ``w`` does not decrease with the distance ``rho`` to the nearest pose,
the factor of a candidate given a set of poses is the minimum of its factors
given each pose alone. The search therefore carries, for every prefix of a
branch, the factor of every candidate given the acquired poses and the
prefix ([P, N]); extending a prefix by candidate ``j`` is an elementwise
minimum with row ``j`` of a table of pairwise factors computed once.

Methods:

- ``"exhaustive"``: level by level, every prefix is kept (a static C-order
  branch table), so the last level holds all ``N^L`` branches and one
  vectorized pass picks the best.
- ``"exact"``: a best-first branch and bound in a ``lax.while_loop`` over a
  pool of at most ``capacity`` prefixes. Bound: factors only shrink as poses
  are added, so a later view ``c`` is worth at most ``gains[c]`` times its
  factor under the parent prefix; the largest of these values (other than
  the prefix's own views), matched with the remaining discounts in
  decreasing order, bound every completion. Each step expands the
  ``width`` pooled prefixes with the largest bounds, scores the complete
  branches among their children, and pools the children whose bound may
  still beat the incumbent (first found by a small beam). The result is
  ``certified`` when the pool empties with no prefix dropped for lack of
  room (or the dropped bounds are below the result) within ``max_steps``.
- ``"beam"``: level by level, keeping the ``width`` children with the
  largest values (classic beam search). It computes the same bounds and is
  ``certified`` only when the result beats the bound of every pruned prefix.

Bounds are widened by a few ulps so that rounding cannot make a certificate
wrong. ``"auto"`` picks the exhaustive table when it has at most
:data:`AUTO_EXHAUSTIVE_BRANCHES` branches and the exact search otherwise.
There is no Python loop over branches or candidates (only over the ``L``
levels, at trace time). Everything is written for one planning problem:
``vmap`` it over problems or configurations.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
import numpy as np
from jax import lax

from matisse_jax import _checks
from matisse_jax.scoring import ExplorationTerms
from matisse_jax.scoring import check_metric
from matisse_jax.scoring import check_poses
from matisse_jax.scoring import exploration_factor_unchecked

METHODS = ("auto", "exhaustive", "exact", "beam")
# N^L up to which "auto" enumerates every branch (N = 38 at L = 4); beyond it
# the bounded search is faster.
AUTO_EXHAUSTIVE_BRANCHES = 1 << 21
# N^L up to which "exhaustive" may be asked for (the last level holds two
# [N^(L-1), N] arrays).
MAX_EXHAUSTIVE_BRANCHES = 1 << 24
DEFAULT_EXACT_WIDTH = 64  # prefixes the branch and bound expands per step
DEFAULT_CAPACITY = 1 << 15  # prefixes the branch and bound can hold
DEFAULT_MAX_STEPS = 512  # expansion steps of the branch and bound
DEFAULT_BEAM_WIDTH = 32
SEED_BEAM_WIDTH = 16  # the beam that gives the branch and bound its first incumbent


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class SearchResult:
  """The best branch of a receding-horizon search (batch it with leading axes).

  Attributes:
    branch: [..., L] int32 candidate indices of the best branch; when fewer
      than L candidates can be visited the tail is ``NO_CANDIDATE`` (-1).
    score: [...] its discounted value ``R(branch)``.
    first: [...] int32 ``branch[..., 0]``, the view to execute, or
      ``NO_CANDIDATE`` when no candidate is valid.
    certified: [...] bool, True when ``branch`` is proven optimal (False
      when, under a trace, ``gamma``, ``lam`` or the gains lie outside their
      documented ranges).
    upper_bound: [...] an upper bound on the optimal value: ``score`` when
      certified, otherwise also the largest bound of a prefix the search left
      unexplored.
  """

  NO_CANDIDATE = -1  # Index of an empty branch slot (a class constant, not a leaf).

  branch: jax.Array  # [..., L]
  score: jax.Array  # [...]
  first: jax.Array  # [...]
  certified: jax.Array  # [...]
  upper_bound: jax.Array  # [...]

  @property
  def horizon(self) -> int:
    """L, the number of slots of a branch."""
    return self.branch.shape[-1]

  @property
  def length(self) -> jax.Array:
    """[...] int32 number of views in the branch (not ``NO_CANDIDATE``)."""
    return jnp.sum(self.branch != self.NO_CANDIDATE, axis=-1, dtype=jnp.int32)


class _Tables(NamedTuple):
  """Per-problem quantities computed once before the expansion."""

  gains: jax.Array  # [N] gains, 0 on invalid candidates
  base: jax.Array  # [N] factor of each candidate given the acquired poses
  pairwise: jax.Array  # [N, N] factor of candidate c (column) given candidate j (row)
  discount: jax.Array  # [L] gamma^h for h = 0..L-1
  length: jax.Array  # [] int32 number of views a branch holds (<= L)


class _Frontier(NamedTuple):
  """P branch prefixes of depth d."""

  digits: jax.Array | np.ndarray  # [P, d] int32 candidate indices (0 in padding); NumPy
  # (a static table) while every level has kept all children in C order
  value: jax.Array  # [P] discounted value so far, -inf for an empty slot
  factor: jax.Array  # [P, N] factor of every candidate given acquired + prefix
  allowed: jax.Array  # [P, N] bool, candidates the prefix may visit next


def _tables(gains, candidates, terms: ExplorationTerms, valid, gamma, *, horizon,
            allow_repeats) -> _Tables:
  """The gains, factor tables, discounts and branch length of one problem."""
  base = exploration_factor_unchecked(candidates, terms)  # [N]
  one = jnp.ones((1,), bool)
  pairwise = jax.vmap(lambda pose: exploration_factor_unchecked(
      candidates, dataclasses.replace(terms, acquired=pose[None], acquired_mask=one)))(
          candidates)  # [N, N]
  dtype = jnp.result_type(gains.dtype, base.dtype)
  gains = jnp.where(valid, gains.astype(dtype), 0.0)
  discount = jnp.asarray(gamma, dtype) ** jnp.arange(horizon, dtype=dtype)
  count = jnp.sum(valid, dtype=jnp.int32)
  if allow_repeats:
    length = jnp.where(count > 0, jnp.int32(horizon), jnp.int32(0))
  else:
    length = jnp.minimum(count, horizon)
  return _Tables(gains, base.astype(dtype), pairwise.astype(dtype), discount, length)


def _root(tables: _Tables, valid) -> _Frontier:
  num = tables.gains.shape[0]
  return _Frontier(digits=np.zeros((1, 0), np.int32),
                   value=jnp.zeros((1,), tables.gains.dtype),
                   factor=tables.base[None, :], allowed=jnp.reshape(valid, (1, num)))


def _column(x):
  """A per-row quantity [P] as a column [P, 1]; a scalar stays a scalar."""
  x = jnp.asarray(x)
  return x[:, None] if x.ndim == 1 else x


def _child_values(tables: _Tables, frontier: _Frontier, depth) -> jax.Array:
  """[P, N] value of each prefix extended by each candidate (-inf: not allowed).

  ``depth`` is the prefixes' depth, a Python int or [P] int32. Beyond
  ``tables.length`` a branch is padded: its only child is slot 0, worth 0.
  """
  num = tables.gains.shape[0]
  active = _column(depth < tables.length)
  open_ = jnp.where(active, frontier.allowed, (jnp.arange(num) == 0)[None, :])
  discount = _column(tables.discount[depth])
  gain = discount * (tables.gains[None, :] * frontier.factor)
  gain = jnp.where(active, gain, 0.0)
  return jnp.where(open_, frontier.value[:, None] + gain, -jnp.inf)


def _completion_bound(tables: _Tables, frontier: _Frontier, depth, *, remaining: int,
                      allow_repeats: bool) -> jax.Array:
  """Upper bound on the levels after each child of the prefixes: [P, N] or [P, 1].

  A later view ``c`` is worth at most ``gains[c]`` times its factor under the
  parent prefix (factors only shrink as poses are added). Without repeats the
  later views are distinct and differ from the child's own candidate, so the
  largest of these values among the others, matched with the discounts in
  decreasing order (rearrangement inequality), bound them; with repeats the
  largest value bounds every later view.

  Args:
    tables: the problem tables.
    frontier: P prefixes.
    depth: their depth, a Python int or [P] int32.
    remaining: static number of discount slots to fill (``L - depth - 1`` for
      an int depth, ``L - 1`` for per-row depths; slots at or beyond the
      branch length get weight 0).
    allow_repeats: static.
  """
  horizon = tables.discount.shape[0]
  if remaining == 0:
    return jnp.zeros((frontier.value.shape[0], 1), tables.gains.dtype)
  levels = jnp.asarray(depth)[..., None] + 1 + jnp.arange(remaining)  # [R] or [P, R]
  weights = jnp.where(levels < jnp.minimum(tables.length, horizon),
                      tables.discount[jnp.minimum(levels, horizon - 1)], 0.0)
  reach = jnp.where(frontier.allowed, tables.gains[None, :] * frontier.factor, 0.0)  # [P, N]
  if allow_repeats:
    return jnp.max(reach, axis=1, keepdims=True) * _column(jnp.sum(weights, axis=-1))
  num = reach.shape[1]
  count = remaining + 1
  padded = jnp.concatenate([reach, jnp.zeros((reach.shape[0], count), reach.dtype)], axis=1)
  # The barrier keeps XLA from fusing the slices of the result into the
  # consumer, which would turn the TopK call back into a full row sort.
  top, index = lax.optimization_barrier(lax.top_k(padded, count))  # [P, R + 1]
  candidate = jnp.arange(num)[None, :]
  removed = jnp.zeros(reach.shape, bool)
  total = jnp.zeros(reach.shape, reach.dtype)
  # The k-th largest value other than the child's own is top[k + 1] once the
  # child's entry has been passed in the sorted list, top[k] before.
  for k in range(remaining):
    removed = removed | (index[:, k, None] == candidate)
    kth = jnp.where(removed, top[:, k + 1, None], top[:, k, None])
    total = total + _column(weights[..., k]) * kth
  return total


def _widen(bound, horizon: int):
  """Widens bounds by a few ulps per level.

  A bound is summed in another order than the branch values it bounds, so
  without this margin rounding could put a bound just below a value.
  """
  slack = 4.0 * (horizon + 1) * float(jnp.finfo(bound.dtype).eps)
  return bound + slack * jnp.abs(jnp.where(jnp.isfinite(bound), bound, 0.0))


def _expand_all(tables: _Tables, frontier: _Frontier, values, depth: int, *,
                allow_repeats: bool) -> _Frontier:
  """Keeps every child, in C order (the static branch table of the exhaustive search)."""
  count, num = values.shape
  active = depth < tables.length
  digits = np.concatenate([np.repeat(frontier.digits, num, axis=0),
                           np.tile(np.arange(num, dtype=np.int32), count)[:, None]], axis=1)
  factor = jnp.minimum(frontier.factor[:, None, :], tables.pairwise[None, :, :])
  factor = jnp.where(active, factor, frontier.factor[:, None, :]).reshape(count * num, num)
  allowed = jnp.broadcast_to(frontier.allowed[:, None, :], (count, num, num))
  if not allow_repeats:
    allowed = allowed & (~np.eye(num, dtype=bool) | ~active)[None]
  return _Frontier(digits, values.reshape(-1), factor, allowed.reshape(count * num, num))


def _expand_top(tables: _Tables, frontier: _Frontier, values, key, depth: int, *,
                width: int, allow_repeats: bool) -> tuple[_Frontier, jax.Array]:
  """Keeps the ``width`` children with the largest ``key``; returns them and the pick."""
  num = values.shape[1]
  active = depth < tables.length
  # Sorting the picks keeps the frontier in lexicographic order of the
  # prefixes (children of a sorted frontier in flat order are sorted).
  pick = jnp.sort(lax.top_k(key.reshape(-1), width)[1])  # [B]
  parent = pick // num
  child = (pick % num).astype(jnp.int32)
  digits = jnp.concatenate([jnp.asarray(frontier.digits)[parent], child[:, None]], axis=1)
  parent_factor = frontier.factor[parent]
  factor = jnp.where(active, jnp.minimum(parent_factor, tables.pairwise[child]), parent_factor)
  allowed = frontier.allowed[parent]
  if not allow_repeats:
    allowed = allowed & ((jnp.arange(num)[None, :] != child[:, None]) | ~active)
  return _Frontier(digits, values.reshape(-1)[pick], factor, allowed), pick


def _level_search(tables: _Tables, valid, *, width: int | None, by_bound: bool,
                  allow_repeats: bool, certify: bool = True):
  """Level-by-level search over at most ``width`` prefixes (all when None).

  Keeps the children with the largest bounds (``by_bound``) or values.

  Returns:
    ``(digits, score, pruned)``: [L] int32 best branch (0 in padding slots),
    its value, and the largest widened bound of a pruned prefix (-inf when
    nothing was pruned; not computed, -inf, without ``certify``).
  """
  horizon = tables.discount.shape[0]
  frontier = _root(tables, valid)
  pruned = jnp.array(-jnp.inf, tables.gains.dtype)
  for depth in range(horizon - 1):
    values = _child_values(tables, frontier, depth)
    if width is None or values.size <= width:
      frontier = _expand_all(tables, frontier, values, depth, allow_repeats=allow_repeats)
      continue
    if not (certify or by_bound):
      frontier, _ = _expand_top(tables, frontier, values, values, depth, width=width,
                                allow_repeats=allow_repeats)
      continue
    bound = values + _completion_bound(tables, frontier, depth, remaining=horizon - depth - 1,
                                       allow_repeats=allow_repeats)
    bound = _widen(bound, horizon)
    frontier, pick = _expand_top(tables, frontier, values, bound if by_bound else values,
                                 depth, width=width, allow_repeats=allow_repeats)
    if certify:
      kept = jnp.zeros((values.size,), bool).at[pick].set(True)
      pruned = jnp.maximum(pruned, jnp.max(jnp.where(kept, -jnp.inf, bound.reshape(-1))))
  leaves = _child_values(tables, frontier, horizon - 1)  # [P, N]
  # The frontier is in lexicographic order, so the first best row and its
  # first best column give the lexicographically smallest best branch. The
  # row maxima take one vectorized pass over the leaves; the argmaxes (slow
  # variadic reductions on CPU) only see P and N values. Equality is never
  # tested between two fusions of the leaves: XLA may round each copy
  # differently (e.g. contract a multiply-add in one of them).
  row_best = jnp.max(leaves, axis=1)  # [P]
  row = jnp.argmax(row_best)
  score = row_best[row]
  column = jnp.argmax(leaves[row]).astype(jnp.int32)
  if isinstance(frontier.digits, np.ndarray):  # every level kept: C-order digits
    num = leaves.shape[1]
    prefix = (row // (num ** np.arange(horizon - 2, -1, -1))) % num
  else:
    prefix = frontier.digits[row]
  digits = jnp.concatenate([jnp.asarray(prefix, jnp.int32), column[None]])
  return digits, score, pruned


# ------------------------------------------------------------- branch and bound


class _Pool(NamedTuple):
  """The carry of the best-first branch and bound (C pooled prefixes)."""

  digits: jax.Array  # [C, L-1] int32 pooled prefixes, -1 past their depth (0 in padding)
  bound: jax.Array  # [C] widened upper bound of each pooled prefix, -inf for a free slot
  best: jax.Array  # [L] int32 incumbent branch (0 in padding slots)
  score: jax.Array  # [] the incumbent's value
  lost: jax.Array  # [] largest bound of a prefix dropped for lack of room, or -inf
  steps: jax.Array  # [] int32 expansion steps taken


def _lex_sign(digits, reference):
  """Sign (-1, 0, 1) of each prefix against the same-length start of ``reference``.

  Args:
    digits: [..., K] int32 prefixes, -1 past their depth.
    reference: [>= K] int32 branch.

  Returns:
    [...] int32: -1 when the prefix is lexicographically smaller than the
    start of ``reference``, 0 when equal, 1 when larger.
  """
  sign = jnp.zeros(digits.shape[:-1], jnp.int32)
  for k in range(digits.shape[-1]):
    digit = digits[..., k]
    differs = (sign == 0) & (digit >= 0) & (digit != reference[k])
    sign = jnp.where(differs, jnp.where(digit < reference[k], -1, 1), sign)
  return sign


def _may_improve(bound, sign, score):
  """Whether a prefix may hold a better branch, or an equal one that is smaller."""
  return (bound > score) | ((bound == score) & (sign <= 0))


def _prefix_state(tables: _Tables, digits, valid, *, allow_repeats: bool):
  """Rebuilds value, factors and allowed moves of [P, L-1] prefixes (-1 past depth).

  The value is accumulated in the same order as in the level-by-level
  expansion, so both compute the same branch values (up to XLA's rounding
  choices in each fusion).
  """
  count = digits.shape[0]
  num = tables.gains.shape[0]
  factor = jnp.broadcast_to(tables.base[None, :], (count, num))
  value = jnp.zeros((count,), tables.gains.dtype)
  allowed = jnp.broadcast_to(valid[None, :], (count, num))
  candidate = jnp.arange(num)[None, :]
  for k in range(digits.shape[1]):
    digit = jnp.maximum(digits[:, k], 0)
    active = (digits[:, k] >= 0) & (k < tables.length)
    here = jnp.take_along_axis(factor, digit[:, None], axis=1)[:, 0]
    gain = tables.discount[k] * (tables.gains[digit] * here)
    value = jnp.where(active, value + gain, value)
    factor = jnp.where(active[:, None], jnp.minimum(factor, tables.pairwise[digit]), factor)
    if not allow_repeats:
      allowed = allowed & ~(active[:, None] & (candidate == digit[:, None]))
  depth = jnp.sum(digits >= 0, axis=1, dtype=jnp.int32)
  return _Frontier(digits, value, factor, allowed), depth


def _best_leaf(digits, leaves):
  """Best of [P, N] complete branches (prefix rows ``digits`` [P, L-1]).

  Ties go to the lexicographically smallest branch. Returns ``(branch [L],
  score)``.
  """
  big = jnp.iinfo(jnp.int32).max
  row_best = jnp.max(leaves, axis=1)  # [P]
  # A separate argmax, not leaves == row_best: see _level_search.
  row_first = jnp.argmax(leaves, axis=1).astype(jnp.int32)
  score = jnp.max(row_best)
  tie = row_best == score
  for k in range(digits.shape[1]):
    smallest = jnp.min(jnp.where(tie, digits[:, k], big))
    tie = tie & (digits[:, k] == smallest)
  last = jnp.min(jnp.where(tie, row_first, big))
  row = jnp.argmax(tie & (row_first == last))
  return jnp.concatenate([digits[row], last[None]]), score


def _branch_and_bound(tables: _Tables, valid, seed, seed_score, *, width: int, capacity: int,
                      max_steps: int, allow_repeats: bool) -> _Pool:
  """Best-first branch and bound from an incumbent; returns the final ``_Pool``.

  Each step pops the ``width`` pooled prefixes with the largest bounds,
  scores the complete branches among their children (updating the
  incumbent) and pools the other children that may still beat it. The pool
  is pruned against the incumbent after every step, so it is empty exactly
  when the incumbent is proven optimal.
  """
  horizon = tables.discount.shape[0]
  num = tables.gains.shape[0]
  depth_slots = horizon - 1
  dtype = tables.gains.dtype
  candidate = jnp.arange(num, dtype=jnp.int32)[None, :]

  def prune(pool: _Pool) -> _Pool:
    sign = _lex_sign(pool.digits, pool.best)
    keep = _may_improve(pool.bound, sign, pool.score)
    return pool._replace(bound=jnp.where(keep, pool.bound, -jnp.inf))

  def expand(pool: _Pool, digits, popped) -> _Pool:
    """Expands [P, L-1] prefixes (rows where ``popped`` is False are ignored)."""
    frontier, depth = _prefix_state(tables, digits, valid, allow_repeats=allow_repeats)
    values = jnp.where(popped[:, None], _child_values(tables, frontier, depth), -jnp.inf)
    is_leaf = depth == depth_slots

    branch, score = _best_leaf(digits, jnp.where(is_leaf[:, None], values, -jnp.inf))
    better = (score > pool.score) | ((score == pool.score)
                                     & (_lex_sign(branch[None], pool.best)[0] < 0))
    best = jnp.where(better, branch, pool.best)
    score = jnp.where(better, score, pool.score)

    children = values + _completion_bound(tables, frontier, depth, remaining=depth_slots,
                                          allow_repeats=allow_repeats)
    children = jnp.where(is_leaf[:, None], -jnp.inf, _widen(children, horizon))  # [P, N]
    parent_sign = _lex_sign(digits, best)
    slot_digit = best[jnp.minimum(depth, horizon - 1)]
    child_sign = jnp.where(parent_sign[:, None] != 0, parent_sign[:, None],
                           jnp.sign(candidate - slot_digit[:, None]))
    keep = _may_improve(children, child_sign, score).reshape(-1)
    child_digits = jnp.where(jnp.arange(depth_slots)[None, None, :] == depth[:, None, None],
                             candidate[:, :, None], digits[:, None, :])
    # First fit of the kept children into the free slots; the rest is lost.
    free = pool.bound == -jnp.inf
    (slots,) = jnp.nonzero(free, size=capacity, fill_value=capacity)
    rank = jnp.cumsum(keep, dtype=jnp.int32) - 1
    fits = keep & (rank < jnp.sum(free, dtype=jnp.int32))
    target = jnp.where(fits, slots[jnp.clip(rank, 0, capacity - 1)], capacity)
    flat = children.reshape(-1)
    lost = jnp.maximum(pool.lost, jnp.max(jnp.where(keep & ~fits, flat, -jnp.inf)))
    return prune(_Pool(
        digits=pool.digits.at[target].set(child_digits.reshape(-1, depth_slots), mode="drop"),
        bound=pool.bound.at[target].set(flat, mode="drop"),
        best=best, score=score, lost=lost, steps=pool.steps))

  def step(pool: _Pool) -> _Pool:
    top, pop = lax.top_k(pool.bound, width)  # best first
    pool = pool._replace(bound=pool.bound.at[pop].set(-jnp.inf), steps=pool.steps + 1)
    return expand(pool, pool.digits[pop], top > -jnp.inf)

  def running(pool: _Pool):
    return (pool.steps < max_steps) & jnp.any(pool.bound > -jnp.inf)

  empty = _Pool(digits=jnp.full((capacity, depth_slots), -1, jnp.int32),
                bound=jnp.full((capacity,), -jnp.inf, dtype), best=seed, score=seed_score,
                lost=jnp.array(-jnp.inf, dtype), steps=jnp.int32(0))
  root = jnp.full((1, depth_slots), -1, jnp.int32)
  return lax.while_loop(running, step, expand(empty, root, jnp.ones((1,), bool)))


@functools.partial(jax.jit, static_argnames=("horizon", "allow_repeats", "method", "width",
                                             "capacity", "max_steps"))
def _search(gains, candidates, terms: ExplorationTerms, valid, gamma, *, horizon, allow_repeats,
            method, width, capacity, max_steps):
  tables = _tables(gains, candidates, terms, valid, gamma, horizon=horizon,
                   allow_repeats=allow_repeats)
  num = gains.shape[0]
  if method == "exhaustive" or (method == "exact" and num ** (horizon - 1) <= width):
    digits, score, _ = _level_search(tables, valid, width=None, by_bound=False,
                                     allow_repeats=allow_repeats)
    certified = jnp.array(True)
    upper_bound = score
  elif method == "beam":
    digits, score, pruned = _level_search(tables, valid, width=width, by_bound=False,
                                          allow_repeats=allow_repeats)
    # A pruned prefix holding a tie has a widened bound above the score, so
    # the strict test also proves the lexicographic tie-break.
    certified = score > pruned
    upper_bound = jnp.maximum(score, pruned)
  else:
    seed, seed_score, _ = _level_search(tables, valid, width=min(width, SEED_BEAM_WIDTH),
                                        by_bound=False, allow_repeats=allow_repeats,
                                        certify=False)
    pool = _branch_and_bound(tables, valid, seed, seed_score, width=width, capacity=capacity,
                             max_steps=max_steps, allow_repeats=allow_repeats)
    digits, score = pool.best, pool.score
    certified = ~jnp.any(pool.bound > -jnp.inf) & (pool.lost < score)
    upper_bound = jnp.maximum(jnp.maximum(score, pool.lost), jnp.max(pool.bound))
  # The factor tables and the bounds rest on these ranges (checked on concrete
  # inputs); under a trace, values outside them cannot be certified.
  in_range = ((gamma > 0) & (gamma <= 1) & (terms.lam >= 0) & (terms.lam <= 1)
              & jnp.all(jnp.where(valid, gains >= 0, True)))
  branch = jnp.where(jnp.arange(horizon) < tables.length, digits,
                     jnp.int32(SearchResult.NO_CANDIDATE))
  return SearchResult(branch=branch, score=score, first=branch[0],
                      certified=certified & in_range, upper_bound=upper_bound)


def receding_horizon(gains: ArrayLike, candidates: ArrayLike, acquired: ArrayLike,
                     acquired_mask: ArrayLike, valid: ArrayLike, *, horizon: int, gamma: ArrayLike,
                     lam: ArrayLike, ell: ArrayLike, metric: str = "euclidean",
                     center: ArrayLike | None = None, allow_repeats: bool = False,
                     method: str = "auto", width: int | None = None,
                     capacity: int = DEFAULT_CAPACITY,
                     max_steps: int = DEFAULT_MAX_STEPS) -> SearchResult:
  """The best branch of the discounted receding-horizon search (paper App. B).

  ``R(b) = sum_h gamma^(h-1) * gains[c_h] * w(c_h; acquired + {c_1..c_(h-1)})``
  with ``w`` as in :func:`matisse_jax.exploration_factor` (same ``metric``,
  ``center``, ``lam`` and ``ell``). The gains stay fixed: pass any gain
  vector (evidential, occupancy/frontier, ...) to plan with it. Invalid
  candidates never appear; without ``allow_repeats`` a branch visits a
  candidate at most once, and when fewer than ``horizon`` valid candidates
  exist the branch holds all of them and ends in ``SearchResult.NO_CANDIDATE``.
  Ties go to the lexicographically smallest branch. ``horizon = 1`` is the
  greedy choice (:func:`matisse_jax.greedy_select` of ``gains * w``).

  Methods (see the module docstring): ``"exhaustive"`` scores all ``N^L``
  branches; ``"exact"`` is a branch and bound that is ``certified`` when it
  proves the result optimal and says False (never a wrong certificate) when
  ``capacity`` or ``max_steps`` do not suffice; ``"beam"`` keeps the
  ``width`` best-valued prefixes per level and is certified only when the
  same bounds prove it; ``"auto"`` is exhaustive for at most
  :data:`AUTO_EXHAUSTIVE_BRANCHES` branches and exact otherwise. A certified
  result is optimal and the lexicographically smallest optimal branch (up
  to float rounding of the scores).

  Written for one planning problem; ``gamma``, ``lam`` and ``ell`` may be
  traced, so ``vmap`` over problems and configurations. The search itself is
  jit-compiled (one program per shape and static option).

  Args:
    gains: [N] float gain of each candidate (>= 0 on valid candidates;
      invalid entries are ignored).
    candidates: [N, 3] candidate camera positions.
    acquired: [S, 3] acquired camera positions (S may be 0).
    acquired_mask: [S] bool, which rows of ``acquired`` are real poses.
    valid: [N] bool, which candidates may be visited.
    horizon: static L >= 1, the number of views of a branch.
    gamma: scalar discount in (0, 1].
    lam: scalar exploration strength in [0, 1].
    ell: scalar length scale (> 0; metres, or radians for ``"angular"``).
    metric: static ``"euclidean"`` or ``"angular"`` (see
      :func:`matisse_jax.pose_distance`).
    center: [3] scene centre, required for ``"angular"``.
    allow_repeats: static; whether a branch may visit a candidate again.
    method: static ``"auto"``, ``"exhaustive"``, ``"exact"`` or ``"beam"``.
    width: static; for ``"exact"`` the prefixes expanded per step (default
      :data:`DEFAULT_EXACT_WIDTH`), for ``"beam"`` the beam width (default
      :data:`DEFAULT_BEAM_WIDTH`). Exact problems with at most ``width``
      prefixes of depth ``L - 1`` are enumerated instead.
    capacity: static number of prefixes the ``"exact"`` pool holds (>= width).
    max_steps: static number of ``"exact"`` expansion steps (>= 1).

  Returns:
    A :class:`SearchResult` with ``branch`` [L] int32, ``score`` [],
    ``first`` [] int32, ``certified`` [] bool and ``upper_bound`` [].

  Raises:
    ValueError: on bad shapes, dtypes or options, and (on concrete inputs) on
      negative or non-finite gains of valid candidates or parameters out of
      range.
  """
  horizon = _checks.check_static_int("horizon", horizon, minimum=1)
  _checks.check_choice("method", method, METHODS)
  if not isinstance(allow_repeats, (bool, np.bool_)):
    raise ValueError(f"allow_repeats must be a bool, got {type(allow_repeats).__name__}")
  if width is not None:
    width = _checks.check_static_int("width", width, minimum=1)
  capacity = _checks.check_static_int("capacity", capacity, minimum=1)
  max_steps = _checks.check_static_int("max_steps", max_steps, minimum=1)
  gains = jnp.asarray(gains)
  valid = jnp.asarray(valid)
  _checks.check_floating("gains", gains)
  _checks.check_shape("gains", gains, (None,))
  num = gains.shape[0]
  if num == 0:
    raise ValueError("gains must hold at least one candidate, got an empty candidate set")
  candidates, acquired, acquired_mask = check_poses(candidates, acquired, acquired_mask,
                                                    num_candidates=num)
  _checks.check_bool("valid", valid)
  _checks.check_shape("valid", valid, (num,))
  if _checks.is_concrete(gains, valid):
    chosen = np.asarray(gains)[np.asarray(valid)]
    if not np.all(np.isfinite(chosen)):
      raise ValueError("gains must be finite (no NaN or inf) on valid candidates")
    if np.any(chosen < 0):
      raise ValueError("gains must be >= 0 on valid candidates")
  center = check_metric(metric, center)
  if metric == "euclidean":
    center = None
  gamma = _checks.check_real_scalar("gamma", gamma)
  lam = _checks.check_real_scalar("lam", lam)
  ell = _checks.check_real_scalar("ell", ell)
  # One dtype whatever Python or NumPy scalars come in, so that changing a
  # value never recompiles.
  dtype = jnp.promote_types(gains.dtype, candidates.dtype)
  gamma, lam, ell = (x.astype(dtype) for x in (gamma, lam, ell))
  _checks.check_gamma(gamma)
  _checks.check_lam(lam)
  _checks.check_positive("ell", ell)

  branches = num ** horizon
  if method == "auto":
    method = "exhaustive" if branches <= AUTO_EXHAUSTIVE_BRANCHES else "exact"
  if method == "exhaustive":
    if branches > MAX_EXHAUSTIVE_BRANCHES:
      raise ValueError(f"method='exhaustive' would score N^L = {num}^{horizon} = {branches} "
                       f"branches (at most {MAX_EXHAUSTIVE_BRANCHES}); use method='exact'")
    width = None
  elif width is None:
    width = DEFAULT_EXACT_WIDTH if method == "exact" else DEFAULT_BEAM_WIDTH
  if method == "exact" and capacity < width:
    raise ValueError(f"capacity ({capacity}) must be at least width ({width})")
  terms = ExplorationTerms(acquired=acquired, acquired_mask=acquired_mask, lam=lam, ell=ell,
                           center=center, metric=metric)
  return _search(gains, candidates, terms, valid, gamma, horizon=horizon,
                 allow_repeats=bool(allow_repeats), method=method, width=width,
                 capacity=capacity, max_steps=max_steps)
