"""Tests for matisse_jax.search: the discounted receding-horizon search.

Every method is compared with a float64 ``itertools`` enumeration
(:mod:`tests.reference.search`). Problems use one candidate count
(N = 8 with a validity mask, S = 2 acquired slots with a mask) so that the
number of compiled programs stays small.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.reference.search import (brute_force, reference_branch_and_bound,
                                    reference_score)
from matisse_jax import scoring
from matisse_jax import search
from matisse_jax.search import SearchResult, receding_horizon

NUM = 8
SLOTS = 2
RTOL = 2e-5  # float32 search against float64 references


def _problem(seed, *, p_valid=0.8, p_acquired=0.5, p_zero=0.15, metric="euclidean"):
  rng = np.random.default_rng(seed)
  gains = rng.uniform(0.0, 1.0, NUM).astype(np.float32)
  gains[rng.uniform(size=NUM) < p_zero] = 0.0
  candidates = rng.normal(size=(NUM, 3)).astype(np.float32)
  acquired = rng.normal(size=(SLOTS, 3)).astype(np.float32)
  mask = rng.uniform(size=SLOTS) < p_acquired
  valid = rng.uniform(size=NUM) < p_valid
  params = dict(gamma=float(rng.uniform(0.5, 1.0)), lam=float(rng.uniform(0.0, 1.0)),
                ell=float(rng.uniform(0.2, 2.0)), metric=metric)
  if metric == "angular":
    params["center"] = np.zeros(3, np.float32)
  return (gains, candidates, acquired, mask, valid), params


def _close(a, b):
  return abs(a - b) <= RTOL * max(1.0, abs(b))


def _check_branch(result, problem, params, *, horizon, allow_repeats):
  """The branch is feasible, padded as documented and scores ``result.score``."""
  gains, candidates, acquired, mask, valid = problem
  branch = [int(c) for c in np.asarray(result.branch)]
  assert len(branch) == horizon
  real = [c for c in branch if c != SearchResult.NO_CANDIDATE]
  assert branch == real + [SearchResult.NO_CANDIDATE] * (horizon - len(real))
  assert all(valid[c] for c in real)
  count = int(np.sum(valid))
  expected_length = (horizon if count else 0) if allow_repeats else min(count, horizon)
  assert len(real) == expected_length
  if not allow_repeats:
    assert len(set(real)) == len(real)
  assert int(result.first) == branch[0]
  score = reference_score(branch, gains, candidates, acquired, mask, gamma=params["gamma"],
                          lam=params["lam"], ell=params["ell"], metric=params["metric"],
                          center=params.get("center"))
  assert _close(float(result.score), score)
  return branch


def _search(problem, params, **options):
  return receding_horizon(*problem, **params, **options)


def _brute(problem, params, **options):
  return brute_force(*problem, **params, **options)


problems = st.fixed_dictionaries(dict(
    seed=st.integers(0, 2 ** 32 - 1),
    horizon=st.integers(1, 4),
    allow_repeats=st.booleans(),
    metric=st.sampled_from(["euclidean", "angular"]),
    p_valid=st.sampled_from([0.3, 0.7, 1.0]),
    p_acquired=st.sampled_from([0.0, 0.6]),
))


# --------------------------------------------------------------- exhaustive


@given(case=problems)
def test_exhaustive_equals_brute_force(case):
  problem, params = _problem(case["seed"], p_valid=case["p_valid"],
                             p_acquired=case["p_acquired"], metric=case["metric"])
  options = dict(horizon=case["horizon"], allow_repeats=case["allow_repeats"])
  best, best_branch, runner_up = _brute(problem, params, **options)
  result = _search(problem, params, method="exhaustive", **options)
  branch = _check_branch(result, problem, params, **options)
  assert _close(float(result.score), best)
  if best - runner_up > 1e-4 * max(1.0, best):  # no near-tie: the branch is unique
    assert tuple(branch) == best_branch
  assert bool(result.certified)
  assert float(result.upper_bound) == float(result.score)


# --------------------------------------------------------- branch and bound


@given(seed=st.integers(0, 2 ** 32 - 1), horizon=st.sampled_from([2, 4]),
       allow_repeats=st.booleans(), p_valid=st.sampled_from([0.3, 1.0]))
def test_exact_equals_brute_force_and_is_certified(seed, horizon, allow_repeats, p_valid):
  # width 2 and a pool of 64 prefixes: the branch and bound really prunes.
  problem, params = _problem(seed, p_valid=p_valid)
  options = dict(horizon=horizon, allow_repeats=allow_repeats)
  best, best_branch, runner_up = _brute(problem, params, **options)
  result = _search(problem, params, method="exact", width=2, capacity=64, **options)
  branch = _check_branch(result, problem, params, **options)
  assert bool(result.certified)
  assert _close(float(result.score), best)
  if best - runner_up > 1e-4 * max(1.0, best):
    assert tuple(branch) == best_branch
  exhaustive = _search(problem, params, method="exhaustive", **options)
  assert _close(float(result.score), float(exhaustive.score))


@given(seed=st.integers(0, 2 ** 32 - 1), allow_repeats=st.booleans(),
       max_steps=st.just(2))
def test_exact_certificate_is_never_wrong_when_capacity_runs_out(seed, allow_repeats,
                                                                  max_steps):
  # A pool of 4 prefixes and a few steps: often not certified, never wrongly.
  problem, params = _problem(seed)
  options = dict(horizon=4, allow_repeats=allow_repeats)
  best, _, _ = _brute(problem, params, **options)
  result = _search(problem, params, method="exact", width=1, capacity=4, max_steps=max_steps,
                   **options)
  _check_branch(result, problem, params, **options)
  assert float(result.score) <= best + RTOL * max(1.0, best)
  assert float(result.upper_bound) >= best - RTOL * max(1.0, best)
  if bool(result.certified):
    assert _close(float(result.score), best)


@given(seed=st.integers(0, 2 ** 32 - 1), horizon=st.sampled_from([2, 4]),
       allow_repeats=st.booleans())
def test_beam_is_feasible_and_its_certificate_is_never_wrong(seed, horizon, allow_repeats):
  problem, params = _problem(seed)
  options = dict(horizon=horizon, allow_repeats=allow_repeats)
  best, _, _ = _brute(problem, params, **options)
  # width 2: the beam of the other tests (ties, padding, vmap), so their programs are shared.
  result = _search(problem, params, method="beam", width=2, **options)
  _check_branch(result, problem, params, **options)
  assert float(result.score) <= best + RTOL * max(1.0, best)
  assert float(result.upper_bound) >= best - RTOL * max(1.0, best)
  if bool(result.certified):
    assert _close(float(result.score), best)


def _grid(per_axis, size=6.0):
  unit = np.linspace(-0.5, 0.5, per_axis)
  grid = np.stack(np.meshgrid(unit, unit, unit, indexing="ij"), axis=-1).reshape(-1, 3)
  return (size * grid).astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_equals_exhaustive_on_a_64_candidate_grid(seed):
  rng = np.random.default_rng(seed)
  candidates = _grid(4)  # 64 positions 2 m apart
  smooth = np.cos(candidates @ rng.normal(size=3) / 3.0) + 1.0  # neighbours have similar gains
  gains = (smooth * rng.uniform(0.8, 1.0, 64)).astype(np.float32)
  valid = rng.uniform(size=64) < 0.9
  problem = (gains, candidates, candidates[:1], np.array([True]), valid)
  params = dict(gamma=0.9, lam=0.8, ell=2.0)
  exhaustive = receding_horizon(*problem, horizon=3, method="exhaustive", **params)
  exact = receding_horizon(*problem, horizon=3, method="exact", width=16, **params)
  assert bool(exact.certified)
  np.testing.assert_allclose(float(exact.score), float(exhaustive.score), rtol=1e-6)
  np.testing.assert_array_equal(np.asarray(exact.branch), np.asarray(exhaustive.branch))


def test_auto_certifies_the_512_candidate_room_grid():
  rng = np.random.default_rng(7)
  candidates = _grid(8)  # the room setting: 8 x 8 x 8 in a 6 m cube
  gains = (np.cos(candidates @ rng.normal(size=3) / 2.0) + 1.2).astype(np.float32)
  valid = rng.uniform(size=512) < 0.95
  acquired = candidates[[int(np.argmax(gains))]]
  problem = (gains, candidates, acquired, np.array([True]), valid)
  params = dict(gamma=0.9, lam=0.5, ell=0.5)
  result = receding_horizon(*problem, horizon=4, **params)
  assert bool(result.certified)
  best, _, _ = reference_branch_and_bound(*problem, horizon=4, **params)
  np.testing.assert_allclose(float(result.score), best, rtol=RTOL)
  np.testing.assert_allclose(float(result.upper_bound), float(result.score))
  assert float(receding_horizon(*problem, horizon=4, method="beam", **params).score) <= (
      float(result.score) * (1 + 1e-6))


# ------------------------------------------------------------ special cases


@given(seed=st.integers(0, 2 ** 32 - 1), metric=st.sampled_from(["euclidean", "angular"]),
       p_valid=st.sampled_from([0.0, 0.4, 1.0]))
def test_horizon_one_is_the_greedy_choice(seed, metric, p_valid):
  problem, params = _problem(seed, p_valid=p_valid, metric=metric)
  gains, candidates, acquired, mask, valid = problem
  factor = scoring.exploration_factor(candidates, acquired, mask, lam=params["lam"],
                                      ell=params["ell"], metric=metric,
                                      center=params.get("center"))
  scores = jnp.asarray(gains) * factor
  greedy = int(scoring.greedy_select(scores, valid))
  result = _search(problem, params, horizon=1)
  assert int(result.branch[0]) == int(result.first)
  if greedy < 0:
    assert int(result.first) == -1 and float(result.score) == 0.0
    return
  ranked = np.sort(np.asarray(scores)[valid])[::-1]
  if len(ranked) == 1 or ranked[0] - ranked[1] > 1e-6:  # jit may round w by an ulp
    assert int(result.first) == greedy
  np.testing.assert_allclose(float(result.score), float(scores[greedy]), rtol=1e-6)


# The exact search with width 2 and a pool of 64, as in the brute-force property test,
# whose compiled programs these cases reuse (width 1 is exercised by the certificate test).
@pytest.mark.parametrize("method,options", [("exhaustive", {}),
                                            ("exact", dict(width=2, capacity=64)),
                                            ("beam", dict(width=2))])
@pytest.mark.parametrize("allow_repeats", [False, True])
def test_ties_go_to_the_lexicographically_smallest_branch(method, options, allow_repeats):
  # Equal gains and no exploration penalty: every branch scores the same.
  candidates = np.random.default_rng(0).normal(size=(NUM, 3)).astype(np.float32)
  valid = np.array([False, True, False, True, True, True, True, True])
  problem = (np.full(NUM, 0.5, np.float32), candidates, candidates[:SLOTS],
             np.zeros(SLOTS, bool), valid)
  result = receding_horizon(*problem, horizon=4, gamma=0.9, lam=0.0, ell=1.0,
                            allow_repeats=allow_repeats, method=method, **options)
  expected = [1, 1, 1, 1] if allow_repeats else [1, 3, 4, 5]
  assert list(np.asarray(result.branch)) == expected
  np.testing.assert_allclose(float(result.score), 0.5 * (1 + 0.9 + 0.81 + 0.729), rtol=1e-6)


@pytest.mark.parametrize("method,options", [("exhaustive", {}),
                                            ("exact", dict(width=2, capacity=64)),
                                            ("beam", dict(width=2))])
def test_fewer_valid_candidates_than_the_horizon_pad_the_branch(method, options):
  problem, params = _problem(3)
  gains, candidates, acquired, mask, _ = problem
  for valid_index in ([], [5], [2, 6]):
    valid = np.zeros(NUM, bool)
    valid[valid_index] = True
    case = (gains, candidates, acquired, mask, valid)
    result = receding_horizon(*case, horizon=4, method=method, **params, **options)
    branch = _check_branch(result, case, params, horizon=4, allow_repeats=False)
    best, best_branch, _ = brute_force(*case, horizon=4, **params)
    assert tuple(branch) == best_branch
    assert _close(float(result.score), best)
    assert int(result.length) == len(valid_index)
    assert bool(result.certified)
  assert int(result.first) != SearchResult.NO_CANDIDATE


def test_no_valid_candidate_gives_an_empty_branch():
  problem, params = _problem(4, p_valid=0.0)
  for allow_repeats in (False, True):
    result = _search(problem, params, horizon=3, allow_repeats=allow_repeats)
    assert list(np.asarray(result.branch)) == [-1, -1, -1]
    assert int(result.first) == -1 and float(result.score) == 0.0 and bool(result.certified)


@given(seed=st.integers(0, 2 ** 32 - 1), scale=st.sampled_from([0.25, 3.0]))
def test_any_gain_vector_plans_an_occupancy_baseline(seed, scale):
  # Occupancy-RH: the same search with a frontier-count gain instead of the
  # evidential one. Scaling the gains scales every branch value alike.
  problem, params = _problem(seed)
  rng = np.random.default_rng(seed)
  frontier_counts = rng.integers(0, 50, NUM).astype(np.float32)
  occupancy_problem = (frontier_counts,) + problem[1:]
  best, best_branch, runner_up = _brute(occupancy_problem, params, horizon=3)
  result = _search(occupancy_problem, params, horizon=3)
  branch = _check_branch(result, occupancy_problem, params, horizon=3, allow_repeats=False)
  assert _close(float(result.score), best)
  if best - runner_up > 1e-4 * max(1.0, best):
    assert tuple(branch) == best_branch
  scaled = _search((frontier_counts * np.float32(scale),) + problem[1:], params, horizon=3)
  np.testing.assert_allclose(float(scaled.score), scale * float(result.score), rtol=1e-5)


# ----------------------------------------------------------------- batching


@pytest.mark.parametrize("method,options", [("exhaustive", {}),
                                            ("exact", dict(width=2, capacity=64)),
                                            ("beam", dict(width=2))])
def test_vmap_over_problems_and_configurations_equals_a_loop(method, options):
  batch = [_problem(seed, p_valid=0.7, p_acquired=0.6) for seed in range(5)]
  stacked = [np.stack([p[0][i] for p in batch]) for i in range(5)]
  gammas, lams, ells = (np.array([p[1][k] for p in batch], np.float32)
                        for k in ("gamma", "lam", "ell"))

  # horizon 4: the unbatched calls below reuse the other tests' compiled searches.
  def plan(gains, candidates, acquired, mask, valid, gamma, lam, ell):
    return receding_horizon(gains, candidates, acquired, mask, valid, horizon=4, gamma=gamma,
                            lam=lam, ell=ell, method=method, **options)

  batched = jax.jit(jax.vmap(plan))(*stacked, gammas, lams, ells)
  assert batched.branch.shape == (5, 4)
  for i, (problem, params) in enumerate(batch):
    params = {k: v for k, v in params.items() if k != "metric"}
    single = plan(*problem, params["gamma"], params["lam"], params["ell"])
    np.testing.assert_array_equal(np.asarray(batched.branch[i]), np.asarray(single.branch))
    np.testing.assert_allclose(float(batched.score[i]), float(single.score), rtol=1e-6)
    assert bool(batched.certified[i]) == bool(single.certified)


def test_repeated_planning_does_not_recompile():
  traces = []

  @jax.jit
  def plan(gains, valid, lam):
    traces.append(None)
    return receding_horizon(gains, problem[1], problem[2], problem[3], valid, horizon=4,
                            gamma=0.9, lam=lam, ell=0.5, method="exact", width=2, capacity=64)

  problem, _ = _problem(0)
  for seed in range(3):
    other, params = _problem(seed)
    plan(other[0], other[4], np.float32(params["lam"])).score.block_until_ready()
  assert len(traces) == 1
  # The public call normalizes scalar dtypes: Python floats and ints share one program.
  before = search._search._cache_size()
  for lam in (0.5, 1, np.float64(0.25)):
    receding_horizon(*problem, horizon=4, gamma=0.9, lam=lam, ell=0.5, method="exact",
                     width=2, capacity=64).score.block_until_ready()
  assert search._search._cache_size() - before <= 1


def test_result_is_a_pytree_with_documented_shapes():
  problem, params = _problem(5)
  result = _search(problem, params, horizon=4)
  assert isinstance(result, SearchResult)
  leaves = jax.tree_util.tree_leaves(result)
  assert len(leaves) == 5
  assert result.branch.shape == (4,) and result.branch.dtype == jnp.int32
  assert result.first.shape == () and result.first.dtype == jnp.int32
  assert result.score.shape == () and result.upper_bound.shape == ()
  assert result.certified.dtype == jnp.bool_
  assert result.horizon == 4
  assert float(result.upper_bound) >= float(result.score)


# --------------------------------------------------------------- bad inputs


def _valid_args():
  problem, _ = _problem(6)
  return dict(gains=problem[0], candidates=problem[1], acquired=problem[2],
              acquired_mask=problem[3], valid=problem[4], horizon=3, gamma=0.9, lam=0.5,
              ell=0.5)


@pytest.mark.parametrize("change,match", [
    (dict(gains=-np.ones(NUM, np.float32)), "gains"),
    (dict(gains=np.full(NUM, np.nan, np.float32)), "gains"),
    (dict(gains=np.ones((NUM, 1), np.float32)), "gains"),
    (dict(gains=np.ones(NUM, np.int32)), "gains"),
    (dict(gains=np.ones(0, np.float32), candidates=np.ones((0, 3), np.float32),
          valid=np.ones(0, bool)), "gains"),
    (dict(candidates=np.ones((NUM, 2), np.float32)), "candidates"),
    (dict(candidates=np.ones((NUM + 1, 3), np.float32)), "candidates"),
    (dict(acquired=np.ones((SLOTS, 4), np.float32)), "acquired"),
    (dict(acquired_mask=np.ones(SLOTS + 1, bool)), "acquired_mask"),
    (dict(acquired_mask=np.ones(SLOTS, np.int32)), "acquired_mask"),
    (dict(valid=np.ones(NUM, np.float32)), "valid"),
    (dict(valid=np.ones(NUM - 1, bool)), "valid"),
    (dict(horizon=0), "horizon"),
    (dict(horizon=2.0), "horizon"),
    (dict(gamma=0.0), "gamma"),
    (dict(gamma=1.5), "gamma"),
    (dict(gamma=np.ones(2)), "gamma"),
    (dict(lam=-0.1), "lam"),
    (dict(lam=1.5), "lam"),
    (dict(ell=0.0), "ell"),
    (dict(ell=math.nan), "ell"),
    (dict(metric="manhattan"), "metric"),
    (dict(metric="angular"), "center"),
    (dict(method="greedy"), "method"),
    (dict(method="beam", width=0), "width"),
    (dict(method="exact", width=8, capacity=4), "capacity"),
    (dict(max_steps=0), "max_steps"),
    (dict(allow_repeats=1), "allow_repeats"),
    (dict(gains=np.ones(200, np.float32), candidates=np.ones((200, 3), np.float32),
          valid=np.ones(200, bool), horizon=4, method="exhaustive"), "exhaustive"),
])
def test_bad_inputs_raise(change, match):
  args = _valid_args()
  args.update(change)
  with pytest.raises(ValueError, match=match):
    receding_horizon(**args)


def test_invalid_candidates_may_hold_any_gain():
  args = _valid_args()
  gains = np.array(args["gains"])
  valid = np.array(args["valid"])
  valid[0] = False
  gains[0] = np.nan
  args.update(gains=gains, valid=valid)
  result = receding_horizon(**args)
  assert 0 not in list(np.asarray(result.branch))
  assert math.isfinite(float(result.score))


def test_value_checks_are_skipped_under_jit():
  args = _valid_args()
  static = {k: args.pop(k) for k in ("horizon",)}
  plan = jax.jit(functools.partial(receding_horizon, **static))
  result = plan(**{k: jnp.asarray(v) for k, v in args.items()})
  assert result.branch.shape == (3,)
