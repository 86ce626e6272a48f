"""The public planning step: a user's own loop, a registered planner, observe's rules."""

import dataclasses

import hypothesis
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import matisse_jax as mj
from tests._fixtures import object_case

BUDGET = 4


def _arrays():
  return object_case()[1]


def _config(**overrides):
  return mj.planner_config(**dict(dict(tau_occ=0.0, horizon=2, budget=BUDGET), **overrides))


def _first(arrays):
  return int(np.flatnonzero(np.asarray(arrays.valid))[0])


def _own_loop(arrays, config, planner):
  """A user's host loop over the public sub-steps, with the precomputed observations."""
  state = mj.init_state(arrays, memory_depth=config.memory_depth, budget=config.budget)
  view = jnp.int32(_first(arrays))
  occluders = 0
  while True:
    state = mj.observe(state, view, arrays.evidence[view],
                       mj.carve(state.occupancy, arrays.free_bits[view]),
                       pose=arrays.positions[view], tau_occ=config.tau_occ,
                       occluders=occluders, scene=arrays)
    if bool(state.done):
      return state
    choice = mj.select_view(state, arrays, config, planner=planner,
                            max_occupied=arrays.num_objects * arrays.num_tokens)
    view, occluders = jnp.maximum(choice.view, 0), choice.occluders
    if int(choice.view) < 0:
      return state


@pytest.mark.parametrize("planner", ["matisse-g", "occupancy-f"])
def test_a_users_own_loop_equals_run_episode(planner):
  arrays, config = _arrays(), _config()
  state = _own_loop(arrays, config, planner)
  result = mj.run_episode(arrays, config, initial_view=_first(arrays), planner=planner)
  np.testing.assert_array_equal(state.views, result.views)
  np.testing.assert_array_equal(state.occupancy, result.occupancy)
  np.testing.assert_array_equal(state.memory.evidence, result.memory.evidence)


def test_observed_tokens_are_what_the_acquired_views_see_of_the_current_reconstruction():
  arrays, config = _arrays(), _config()
  result = mj.run_episode(arrays, config, initial_view=_first(arrays), planner="coverage-f")
  state = mj.init_state(arrays, memory_depth=config.memory_depth, budget=config.budget)
  # Every view's evidence is positive everywhere (as a learned generator's attention is):
  # "observed" must not read it.
  evidence = jnp.ones((arrays.num_objects, arrays.num_tokens))
  views = [int(v) for v in result.views if v >= 0][:2]
  for view in views:
    state = mj.observe(state, jnp.int32(view), evidence, result.occupancy, pose=arrays.positions[view],
                       tau_occ=0.0)
  bound = arrays.num_objects * arrays.num_tokens
  observed = np.asarray(mj.observed_tokens(state, arrays, max_occupied=bound))
  # The reference: the union of the public kernel's visibility from each acquired camera.
  occupied = np.asarray(mj.planning.token_occupancy(state, arrays)).reshape(-1)
  sizes = np.repeat(np.asarray(arrays.token_size), arrays.num_tokens)
  visible = mj.visible_tokens_batched(arrays.cameras[np.asarray(views)],
                                      np.asarray(arrays.token_centers).reshape(-1, 3), occupied,
                                      token_size=sizes, occluder_boxes=arrays.occluder_boxes,
                                      max_occupied=bound)
  expected = np.asarray(visible).any(axis=0).reshape(observed.shape)
  assert expected.any() and not expected.all()
  np.testing.assert_array_equal(observed, expected)
  # No view taken: nothing observed.
  empty = mj.init_state(arrays, memory_depth=2, budget=3)
  assert not np.asarray(mj.observed_tokens(empty, arrays, max_occupied=bound)).any()


def test_the_uncertainty_reads_the_evidence_of_the_voted_views_only():
  arrays = _arrays()
  rng = np.random.default_rng(0)
  state = mj.init_state(arrays, memory_depth=3, budget=2)
  memory = state.memory
  for frame in range(12):  # more distinct frames than K: the vote drops some
    evidence = rng.uniform(0.0, 1.0, (arrays.num_objects, 1, arrays.num_tokens))
    memory = jax.vmap(mj.memory_update, in_axes=(0, 0, None))(
        memory, jnp.asarray(evidence, jnp.float32), jnp.asarray([frame], jnp.int32))
  state = dataclasses.replace(state, memory=memory)
  config = _config(num_selected=4)
  got = np.asarray(mj.planning.voted_evidence(state, config))
  frames, scores = np.asarray(memory.frames), np.asarray(memory.evidence)
  for o in range(arrays.num_objects):
    one = jax.tree_util.tree_map(lambda x: x[o], memory)  # pylint: disable=cell-var-from-loop
    votes = set(np.asarray(mj.memory_vote(one, 4, num_frames=arrays.num_candidates)).tolist())
    expected = np.where(np.isin(frames[o], list(votes)) & (frames[o] >= 0), scores[o], 0).sum(-1)
    np.testing.assert_allclose(got[o], expected, rtol=1e-6)
  assert not np.allclose(got, np.asarray(mj.accumulated_evidence(memory)))
  # With at most K frames in the memory it is every retained slot.
  np.testing.assert_allclose(np.asarray(mj.planning.voted_evidence(state, _config(num_selected=12))),
                             np.asarray(mj.accumulated_evidence(memory)), rtol=1e-6)


def test_a_registered_planner_runs_everywhere_by_name():
  arrays, config = _arrays(), _config()

  def farthest_gains(state, scene, config, *, max_occupied):
    del config, max_occupied
    return jnp.linalg.norm(scene.positions - scene.target, axis=-1), jnp.int32(0)

  name = "test-farthest"
  if name not in mj.PLANNERS:
    mj.register_planner(name, mj.Planner(farthest_gains, explore=False, search="greedy"))
  with pytest.raises(ValueError, match="already registered"):
    mj.register_planner(name, mj.Planner(farthest_gains, explore=False, search="greedy"))
  result = mj.run_episode(arrays, config, initial_view=_first(arrays), planner=name)
  # The reference: the farthest valid unvisited candidates, in order (ties: smallest index).
  distance = np.linalg.norm(np.asarray(arrays.positions - arrays.target), axis=-1)
  visited, expected = {_first(arrays)}, [_first(arrays)]
  for _ in range(BUDGET - 1):
    allowed = np.asarray(arrays.valid) & ~np.isin(np.arange(arrays.num_candidates), list(visited))
    best = int(np.flatnonzero(allowed & (distance == distance[allowed].max()))[0])
    visited.add(best)
    expected.append(best)
  np.testing.assert_array_equal(result.views, expected)
  # The same planner as a value, never registered: the same program and views.
  value = mj.Planner(farthest_gains, explore=False, search="greedy")
  by_value = mj.run_episode(arrays, config, initial_view=_first(arrays), planner=value)
  np.testing.assert_array_equal(by_value.views, expected)


def test_a_planner_value_carries_its_options_and_plays_as_its_name():
  arrays, config = _arrays(), _config()
  bound = arrays.num_objects * arrays.num_tokens  # run_episode's default for this scene
  value = mj.PLANNERS["matisse-g"].with_options(max_occupied=bound)
  assert value.max_occupied == bound and value.method == "auto"
  assert mj.as_planner("matisse-g", max_occupied=bound) == value
  assert mj.as_planner(value, method="beam") == value._replace(method="beam")
  assert hash(mj.as_planner("matisse-g")) == hash(mj.PLANNERS["matisse-g"])
  by_name = mj.run_episode(arrays, config, initial_view=_first(arrays), planner="matisse-g")
  by_value = mj.run_episode(arrays, config, initial_view=_first(arrays), planner=value)
  np.testing.assert_array_equal(by_value.views, by_name.views)
  np.testing.assert_array_equal(by_value.occupancy, by_name.occupancy)
  state = _own_loop(arrays, config, "matisse-g")
  choice = mj.select_view(state, arrays, config, planner=value)
  keyword = mj.select_view(state, arrays, config, planner="matisse-g", max_occupied=bound)
  np.testing.assert_array_equal(choice.scores, keyword.scores)
  for bad, match in ((lambda: mj.as_planner("nope"), "planner must be one of"),
                     (lambda: mj.as_planner(3), "planner must be a Planner"),
                     (lambda: value.with_options(max_occupied=0), "max_occupied must be >= 1"),
                     (lambda: value.with_options(method="annealing"), "method must be one of"),
                     (lambda: mj.select_view(state, arrays, config,
                                             planner=value._replace(search="annealing")),
                      "planner.search must be one of")):
    with pytest.raises(ValueError, match=match):
      bad()


def test_bad_planner_entries_are_refused():
  with pytest.raises(ValueError, match="search"):
    mj.register_planner("x-bad", mj.Planner(None, explore=False, search="annealing"))
  with pytest.raises(ValueError, match="gains must be None"):
    mj.register_planner("x-bad", mj.Planner(None, explore=False, search="greedy"))


def test_observe_freezes_only_after_a_previous_reconstruction_and_ignores_minus_one():
  arrays = _arrays()
  state = mj.init_state(arrays, memory_depth=2, budget=3)
  same = state.occupancy  # a view that changes nothing: Delta = 0
  evidence = jnp.ones((arrays.num_objects, arrays.num_tokens))
  first = mj.observe(state, jnp.int32(0), evidence, same, pose=jnp.zeros(3), tau_occ=0.5)
  assert bool(first.active.all()) and int(first.step) == 1  # no previous: never freezes
  second = mj.observe(first, jnp.int32(1), evidence, same, pose=jnp.ones(3), tau_occ=0.5)
  assert not bool(second.active.any()) and bool(second.done)  # Delta 0 < tau: frozen
  np.testing.assert_array_equal(second.views, [0, 1, -1])
  np.testing.assert_array_equal(second.poses[1], np.ones(3))
  none = mj.observe(first, jnp.int32(-1), evidence, same, pose=jnp.ones(3), tau_occ=0.5)
  assert bool(none.done) and int(none.step) == 1
  np.testing.assert_array_equal(none.views, first.views)
  # A finished state changes nothing more.
  after = mj.observe(second, jnp.int32(2), evidence, ~same, pose=jnp.ones(3), tau_occ=0.5)
  np.testing.assert_array_equal(after.views, second.views)
  np.testing.assert_array_equal(after.occupancy, second.occupancy)


def test_the_planning_step_is_jittable_and_vmaps_over_configurations():
  arrays, config = _arrays(), _config()
  state = mj.init_state(arrays, memory_depth=config.memory_depth, budget=config.budget)
  first = _first(arrays)
  state = mj.observe(state, jnp.int32(first), arrays.evidence[first],
                     mj.carve(state.occupancy, arrays.free_bits[first]),
                     pose=arrays.positions[first], tau_occ=0.0)
  lams = jnp.array([0.0, 0.5, 1.0])
  configs = mj.planner_config(lam=lams, alpha=jnp.ones(3), ell=jnp.full(3, 0.5),
                              gamma=jnp.full(3, 0.9), tau_occ=jnp.zeros(3), budget=BUDGET,
                              horizon=2)
  select = jax.jit(jax.vmap(lambda c: mj.select_view(
      state, arrays, c, planner="matisse-g", max_occupied=arrays.num_tokens).view))
  views = np.asarray(select(configs))
  for lam, view in zip(np.asarray(lams), views):
    single = mj.select_view(state, arrays, _config(lam=float(lam)), planner="matisse-g",
                            max_occupied=arrays.num_tokens)
    assert int(single.view) == int(view)


def _memory_of_rows(rows, frames, depth):
  """Reference: the memory of evidence rows [V, Q] inserted one view at a time."""
  memory = mj.memory_init(rows.shape[1], depth)
  for row, frame in zip(rows, frames):
    memory = mj.memory_update(memory, row[None], np.array([frame]))
  return memory


@hypothesis.settings(max_examples=8, deadline=None)
@hypothesis.given(seed=st.integers(0, 2 ** 16), freeze=st.booleans())
def test_observe_views_rebuilds_each_updated_memory_from_every_views_rows(seed, freeze):
  arrays, config = _arrays(), _config()
  rng = np.random.default_rng(seed)
  views = rng.choice(np.flatnonzero(np.asarray(arrays.valid)), BUDGET, replace=False)
  rows = rng.exponential(1.0, (1, BUDGET, arrays.num_tokens)).astype(np.float32)
  state = mj.init_state(arrays, memory_depth=config.memory_depth, budget=BUDGET)
  step = jax.jit(lambda s, v, e, o: mj.observe_views(s, v, e, o, pose=arrays.positions[v],
                                                     tau_occ=1e6 if freeze else 0.0))
  for t, view in enumerate(views):
    if t == 0:  # one view: observe_views is observe
      single = mj.observe(state, view, rows[:, 0], state.occupancy,
                          pose=arrays.positions[view], tau_occ=0.0)
    # rows past the current view must be ignored: fill them with junk
    given = rows.copy()
    given[:, t + 1:] = 99.0
    active = np.asarray(state.active)
    state = step(state, view, given, state.occupancy)
    if t == 0:
      np.testing.assert_array_equal(state.memory.evidence, single.memory.evidence)
    if active[0]:
      expected = _memory_of_rows(rows[0, :t + 1], views[:t + 1], config.memory_depth)
      np.testing.assert_array_equal(state.memory.evidence[0], expected.evidence)
      np.testing.assert_array_equal(state.memory.frames[0], expected.frames)
  # Frozen at the second view (an unchanged grid is stable): the memory of two views stays.
  assert int(state.step) == (2 if freeze else BUDGET)


@pytest.mark.parametrize("planner", ["matisse-g", "no-exploration", "matisse-rh", "random"])
def test_the_choice_carries_every_candidates_gain_exploration_and_score(planner):
  arrays, config = _arrays(), _config(lam=0.5)
  state = mj.init_state(arrays, memory_depth=config.memory_depth, budget=BUDGET)
  first = _first(arrays)
  state = mj.observe(state, first, arrays.evidence[first],
                     mj.carve(state.occupancy, arrays.free_bits[first]),
                     pose=arrays.positions[first], tau_occ=0.0)
  choice = mj.select_view(state, arrays, config, jax.random.PRNGKey(0), planner=planner)
  np.testing.assert_allclose(choice.exploration, mj.exploration(state, arrays, config))
  if planner == "random":
    assert np.isnan(choice.gains).all() and np.isnan(choice.scores).all()
    return
  gains, _ = mj.candidate_gains(state, arrays, config, planner=planner)
  np.testing.assert_allclose(choice.gains, gains)
  explores = planner != "no-exploration"
  np.testing.assert_allclose(choice.scores, gains * choice.exploration if explores else gains)
  allowed = np.asarray(arrays.valid) & ~np.asarray(state.acquired)
  if planner != "matisse-rh":
    best = np.flatnonzero(allowed)[np.argmax(np.asarray(choice.scores)[allowed])]
    assert int(choice.view) == best
  assert float(choice.score) == pytest.approx(float(choice.scores[int(choice.view)]))


@hypothesis.settings(max_examples=20, deadline=None)
@hypothesis.given(seed=st.integers(0, 2 ** 16), taken=st.integers(0, 3))
def test_the_random_walk_draws_among_the_allowed_candidates_nearest_the_last_view(seed, taken):
  """``random_walk_candidates`` against a NumPy loop, and the planner's draws stay inside it."""
  arrays, config = _arrays(), _config()
  rng = np.random.default_rng(seed)
  valid = np.flatnonzero(np.asarray(arrays.valid))
  views = rng.choice(valid, size=taken, replace=False)
  state = mj.init_state(arrays, memory_depth=config.memory_depth, budget=BUDGET)
  acquired = np.zeros(arrays.num_candidates, bool)
  acquired[views] = True
  state = dataclasses.replace(
      state, acquired=jnp.asarray(acquired), step=jnp.int32(taken),
      views=jnp.asarray(np.concatenate([views, -np.ones(BUDGET - taken)]).astype(np.int32)))
  allowed = np.asarray(arrays.valid) & ~acquired
  near = np.asarray(mj.planning.random_walk_candidates(state, arrays, jnp.asarray(allowed)))
  if taken == 0:
    expected = allowed
  else:
    positions = np.asarray(arrays.positions, np.float64)
    distance = np.array([np.linalg.norm(positions[i] - positions[views[-1]]) if allowed[i]
                         else np.inf for i in range(len(allowed))])
    kth = np.sort(distance)[min(mj.planning.RANDOM_WALK_NEIGHBOURS, len(distance)) - 1]
    expected = allowed & (distance <= kth + 1e-6)
    assert expected.sum() >= min(mj.planning.RANDOM_WALK_NEIGHBOURS, allowed.sum())
  np.testing.assert_array_equal(near, expected)
  choice = mj.select_view(state, arrays, config, jax.random.PRNGKey(seed), planner="random-walk")
  assert near[int(choice.view)]
  with pytest.raises(ValueError, match="key is required"):
    mj.run_episode(arrays, config, initial_view=int(valid[0]), planner="random-walk")


def test_the_planner_takes_the_sliver_pass_through_its_visibility_options():
  """``visibility={"slivers": True}`` reaches Matisse's gain: it only adds visible tokens."""
  arrays, config = _arrays(), _config()
  state = mj.init_state(arrays, memory_depth=config.memory_depth, budget=BUDGET)
  first = _first(arrays)
  state = mj.observe(state, first, arrays.evidence[first],
                     mj.carve(state.occupancy, arrays.free_bits[first]),
                     pose=arrays.positions[first], tau_occ=0.0)
  default = mj.select_view(state, arrays, config, planner="matisse-g")
  with_slivers = mj.select_view(state, arrays, config, planner="matisse-g",
                                visibility={"slivers": True})
  assert np.all(np.asarray(with_slivers.gains) >= np.asarray(default.gains) - 1e-7)
  assert np.any(np.asarray(with_slivers.gains) > np.asarray(default.gains) + 1e-4)
