"""Episodes: the greedy first choice against the public API, view validity and
budget, carving and per-object freezing, termination, the ground-truth
firewall, random and oracle baselines, no retracing and vmap over
configurations, keys and initial views."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import matisse_jax as mj
from matisse_jax import episode as episode_lib
from matisse_jax.episode import EpisodeResult, PLANNERS, run_episode
from matisse_jax.sim.metrics import episode_metrics
from matisse_jax.sim import (carve_view, initial_reconstruction, object_scene, precompute,
                             reconstruction_tokens, tabletop_scene)
from tests._fixtures import object_case, tabletop_case

BUDGET = 4


def _arrays():
  return object_case()[1]  # the session's fork scene (tests/_fixtures.py)


def _config(**overrides):
  options = dict(tau_occ=0.0, horizon=2, budget=BUDGET)
  options.update(overrides)
  return mj.planner_config(**options)


def _initial():
  return int(np.flatnonzero(np.asarray(_arrays().valid))[0])


@functools.lru_cache(maxsize=None)
def _episode(planner, seed=0):
  return run_episode(_arrays(), _config(), initial_view=_initial(), planner=planner,
                     key=jax.random.PRNGKey(seed))


def test_greedy_first_choice_matches_the_public_api():
  arrays, config, first = _arrays(), _config(), _initial()
  expected = int(_greedy_choice_after(arrays, config, jnp.int32(first)))
  result = _episode("matisse-g")
  assert int(result.views[1]) == expected


@jax.jit
def _greedy_choice_after(arrays, config, first):
  """The public functions' greedy choice after ``first``, as one compiled program."""
  memory = mj.memory_init(arrays.num_tokens, config.memory_depth)
  memory = jax.vmap(lambda e: mj.memory_update(memory, e[None], first[None]))(
      arrays.evidence[first])
  carved = carve_view(initial_reconstruction(arrays), arrays, first)
  occupied = reconstruction_tokens(carved, arrays)
  uncertainty = mj.evidential_uncertainty(mj.accumulated_evidence(memory), config.alpha)
  t = arrays.token_grid
  occluders = mj.exposed_tokens(occupied.reshape(-1, t, t, t)).reshape(occupied.shape)
  active = jnp.ones(arrays.num_objects, bool)
  gains = mj.scene_gains(arrays.cameras, arrays.token_centers, occupied, uncertainty, active,
                         token_size=arrays.token_size, occluders=occluders)
  acquired = jnp.zeros(arrays.num_candidates, bool).at[first].set(True)
  factor = mj.exploration_factor(arrays.positions, arrays.positions, acquired, lam=config.lam,
                                 ell=config.ell, metric=arrays.metric, center=arrays.target)
  return mj.greedy_select(gains * factor, arrays.valid & ~acquired)


@pytest.mark.parametrize("planner", PLANNERS)
def test_views_are_distinct_valid_and_respect_the_budget(planner):
  arrays = _arrays()
  result = _episode(planner)
  assert isinstance(result, EpisodeResult)
  views = np.asarray(result.views)
  assert views.shape == (BUDGET,) and views.dtype == np.int32
  count = int(result.num_views)
  assert 1 <= count <= BUDGET and int(views[0]) == _initial()
  taken = views[:count]
  assert np.all(views[count:] == -1) and len(set(taken.tolist())) == count
  assert np.all(np.asarray(arrays.valid)[taken])
  np.testing.assert_array_equal(np.flatnonzero(np.asarray(result.acquired)), np.sort(taken))
  # tau_occ = 0 never freezes: the whole budget is used.
  assert count == BUDGET and bool(jnp.all(result.active))
  assert result.deltas.shape == (BUDGET, arrays.num_objects)
  assert result.memory.evidence.shape == (arrays.num_objects, arrays.num_tokens, 5)
  metrics = episode_metrics(arrays, result, masks=False)
  assert metrics.coverage.shape == (arrays.num_objects,)


def test_carving_follows_the_views():
  arrays = _arrays()
  result = _episode("matisse-g")
  carved = initial_reconstruction(arrays)
  deltas = []
  for view in np.asarray(result.views):
    new = carve_view(carved, arrays, int(view))
    deltas.append(mj.occupancy_change(carved, new, batch_dims=1))
    carved = new
  np.testing.assert_array_equal(result.occupancy, carved)
  np.testing.assert_allclose(result.deltas[1:], jnp.stack(deltas[1:]), rtol=1e-6)
  np.testing.assert_array_equal(result.deltas[0], 0.0)


def test_a_stable_reconstruction_stops_the_episode():
  # Delta < 1 at the second view (any view leaves most cells unchanged).
  result = run_episode(_arrays(), _config(tau_occ=1.0), initial_view=_initial(),
                       planner="matisse-g")
  assert int(result.num_views) == 2 and not bool(jnp.any(result.active))
  assert np.all(np.asarray(result.views)[2:] == -1)


def test_greedy_reads_no_ground_truth():
  arrays = _arrays()
  scrambled = dataclasses.replace(arrays, observed=~arrays.observed,
                                  true_occupancy=~arrays.true_occupancy,
                                  samples=arrays.samples[:, ::-1] + 1.0)
  result = run_episode(scrambled, _config(), initial_view=_initial(), planner="matisse-g")
  np.testing.assert_array_equal(result.views, _episode("matisse-g").views)


def test_random_is_reproducible_and_depends_on_the_key():
  again = run_episode(_arrays(), _config(), initial_view=_initial(), planner="random",
                      key=jax.random.PRNGKey(0))
  np.testing.assert_array_equal(again.views, _episode("random", 0).views)
  others = [tuple(np.asarray(_episode("random", seed).views)) for seed in range(1, 5)]
  assert any(views != tuple(np.asarray(again.views)) for views in others)
  with pytest.raises(ValueError, match="key"):
    run_episode(_arrays(), _config(), initial_view=_initial(), planner="random")


def test_oracle_first_choice_maximizes_its_coverage_gain():
  arrays, first = _arrays(), _initial()
  seen = arrays.observed[first]  # [O, S]
  gains = np.asarray(jnp.sum(arrays.observed & ~seen[None], axis=(1, 2)))
  allowed = np.asarray(arrays.valid).copy()
  allowed[first] = False
  choice = int(_episode("oracle").views[1])
  assert allowed[choice] and gains[choice] == gains[allowed].max()


def test_no_ig_follows_the_exploration_factor():
  arrays, config, first = _arrays(), _config(), _initial()
  acquired = jnp.zeros(arrays.num_candidates, bool).at[first].set(True)
  factor = mj.exploration_factor(arrays.positions, arrays.positions, acquired, lam=config.lam,
                                 ell=config.ell, metric=arrays.metric, center=arrays.target)
  expected = int(mj.greedy_select(factor, arrays.valid & ~acquired))
  assert int(_episode("no-ig").views[1]) == expected


def test_occupancy_rh_searches_the_unobserved_gains():
  arrays, config, first = _arrays(), _config(), _initial()
  occupied = reconstruction_tokens(carve_view(initial_reconstruction(arrays), arrays, first),
                                   arrays)
  # Unobserved: what the first camera does not see of the reconstruction (not "no evidence").
  seen = mj.visible_tokens_batched(
      arrays.cameras[np.array([first])], np.asarray(arrays.token_centers).reshape(-1, 3),
      np.asarray(occupied).reshape(-1),
      token_size=np.repeat(np.asarray(arrays.token_size), arrays.num_tokens),
      occluder_boxes=arrays.occluder_boxes, max_occupied=arrays.num_objects * arrays.num_tokens)
  never_observed = (~np.asarray(seen[0]).reshape(occupied.shape)).astype(np.float32)
  t = arrays.token_grid
  occluders = mj.exposed_tokens(occupied.reshape(-1, t, t, t)).reshape(occupied.shape)
  gains = mj.scene_gains(arrays.cameras, arrays.token_centers, occupied, never_observed,
                         jnp.ones(arrays.num_objects, bool), token_size=arrays.token_size,
                         occluders=occluders)
  acquired = jnp.zeros(arrays.num_candidates, bool).at[first].set(True)
  search = mj.receding_horizon(gains, arrays.positions, arrays.positions, acquired,
                               arrays.valid & ~acquired, horizon=config.horizon,
                               gamma=config.gamma, lam=config.lam, ell=config.ell,
                               metric=arrays.metric, center=arrays.target)
  assert int(_episode("coverage-rh").views[1]) == int(search.first)


def test_second_call_does_not_retrace():
  arrays = _arrays()
  valid = np.flatnonzero(np.asarray(arrays.valid))
  run_episode(arrays, _config(lam=0.3), initial_view=int(valid[1]), planner="no-exploration")
  size = episode_lib._run_episode._cache_size()
  run_episode(arrays, _config(lam=0.7, alpha=2.0), initial_view=int(valid[2]),
              planner="no-exploration")
  assert episode_lib._run_episode._cache_size() == size


def test_vmap_over_configurations_equals_a_loop():
  arrays = _arrays()
  lams, alphas = (0.0, 0.9), (1.0, 0.05)
  batch = _config(lam=jnp.array(lams), alpha=jnp.array(alphas), ell=jnp.full(2, 0.5),
                  gamma=jnp.full(2, 0.9), tau_occ=jnp.zeros(2))
  batched = jax.vmap(lambda c: run_episode(arrays, c, initial_view=_initial(),
                                           planner="matisse-g"))(batch)
  for i, (lam, alpha) in enumerate(zip(lams, alphas)):
    single = run_episode(arrays, _config(lam=lam, alpha=alpha), initial_view=_initial(),
                         planner="matisse-g")
    np.testing.assert_array_equal(batched.views[i], single.views)
    np.testing.assert_array_equal(batched.occupancy[i], single.occupancy)
    np.testing.assert_allclose(batched.deltas[i], single.deltas, rtol=1e-6)


def test_bad_arguments_raise():
  arrays = _arrays()
  with pytest.raises(ValueError, match="planner"):
    run_episode(arrays, _config(), initial_view=_initial(), planner="greedy")
  with pytest.raises(ValueError, match="initial_view"):
    run_episode(arrays, _config(), initial_view=arrays.num_candidates, planner="matisse-g")
  invalid = np.flatnonzero(~np.asarray(arrays.valid))
  if invalid.size:
    with pytest.raises(ValueError, match="initial_view"):
      run_episode(arrays, _config(), initial_view=int(invalid[0]), planner="matisse-g")


def _tabletop():
  return tabletop_case()[1]


def test_frozen_objects_keep_their_reconstruction():
  arrays = _tabletop()
  # budget 4, horizon 2: the program of sim/test_batch's tabletop episodes (compiled once).
  options = dict(ell=float(arrays.ell), budget=4)
  first = int(np.flatnonzero(np.asarray(arrays.valid))[0])
  # tau_occ between the two objects' first Deltas: one object freezes, one goes on.
  probe = run_episode(arrays, _config(tau_occ=0.0, **options), initial_view=first,
                      planner="matisse-g")
  tau = float(np.mean(np.asarray(probe.deltas[1])))
  config = _config(tau_occ=tau, **options)
  result = run_episode(arrays, config, initial_view=first, planner="matisse-g")
  assert int(np.sum(np.asarray(result.deltas[1]) < tau)) == 1
  count = int(result.num_views)
  views = np.asarray(result.views)[:count]
  deltas = np.asarray(result.deltas)
  # Replay: an object is carved by each view until its Delta drops below tau_occ.
  carved = carve_view(initial_reconstruction(arrays), arrays, int(views[0]))
  active = np.ones(arrays.num_objects, bool)
  updated = np.asarray(result.updated)
  assert updated[0].all() and not updated[count:].any()
  for step, view in enumerate(views[1:], start=1):
    np.testing.assert_array_equal(updated[step], active)
    new = np.where(active[:, None], np.asarray(carve_view(carved, arrays, int(view))), carved)
    delta = np.asarray(mj.occupancy_change(jnp.asarray(carved), jnp.asarray(new), batch_dims=1))
    np.testing.assert_allclose(deltas[step], np.where(active, delta, 0.0), rtol=1e-6)
    active &= ~(delta < tau)
    carved = new
  np.testing.assert_array_equal(result.occupancy, carved)
  np.testing.assert_array_equal(result.active, active)
  assert count == config.budget or not active.any()


def test_vmap_over_keys_and_initial_views_equals_a_loop():
  arrays, config = _arrays(), _config()
  keys = jax.random.split(jax.random.PRNGKey(3), 2)
  starts = np.flatnonzero(np.asarray(arrays.valid))[:2]
  batched = jax.vmap(lambda k, v: run_episode(arrays, config, initial_view=v,
                                              planner="random", key=k).views)(keys, starts)
  for i in range(2):
    single = run_episode(arrays, config, initial_view=int(starts[i]), planner="random",
                         key=keys[i])
    np.testing.assert_array_equal(batched[i], single.views)


@pytest.mark.parametrize("planner", ["matisse-g", "random"])
def test_max_occluders_is_the_largest_buffer_of_the_planning_steps(planner):
  arrays = _arrays()
  result = _episode(planner)
  views = np.asarray(result.views)[:int(result.num_views)]
  carved, counts = initial_reconstruction(arrays), []
  t = arrays.token_grid
  for view in views[:-1]:  # the reconstruction each planning step saw
    carved = carve_view(carved, arrays, int(view))
    occupied = reconstruction_tokens(carved, arrays)
    counts.append(int(mj.exposed_tokens(occupied.reshape(-1, t, t, t)).sum()))
  expected = max(counts) if planner == "matisse-g" else 0  # random builds no buffer
  assert int(result.max_occluders) == expected


def test_seen_objects_is_the_visibility_of_the_taken_views():
  arrays = _tabletop()
  valid = np.flatnonzero(np.asarray(arrays.valid))
  state = mj.init_state(arrays, memory_depth=4, budget=4)
  state = episode_lib.observe_precomputed(state, arrays, jnp.int32(valid[0]), tau_occ=0.0)
  occupied = np.asarray(mj.planning.token_occupancy(state, arrays))
  ids = np.repeat(np.arange(arrays.num_objects), occupied.shape[1])
  sizes = np.repeat(np.asarray(arrays.token_size), occupied.shape[1])
  for view in valid[1:4]:
    seen = np.asarray(mj.seen_objects(state, arrays, jnp.int32(view)))
    cameras = arrays.cameras[jnp.asarray([valid[0], view])]
    visible = np.asarray(mj.visible_tokens_batched(
        cameras, arrays.token_centers.reshape(-1, 3), occupied.reshape(-1), token_size=sizes,
        occluder_boxes=arrays.occluder_boxes, object_ids=ids)).any(axis=0)
    np.testing.assert_array_equal(seen, [visible[ids == o].any()
                                         for o in range(arrays.num_objects)])


def test_an_object_no_view_sees_never_freezes():
  arrays = _tabletop()
  # Object 1 moved far below the table: no camera sees it, and no view carves it.
  hidden = dict(token_centers=arrays.token_centers.at[1].add(jnp.array([0.0, 0.0, -50.0])),
                free_bits=arrays.free_bits.at[:, 1].set(0),
                evidence=arrays.evidence.at[:, 1].set(0.0))
  arrays = dataclasses.replace(arrays, **hidden)
  first = int(np.flatnonzero(np.asarray(arrays.valid))[0])
  result = run_episode(arrays, _config(tau_occ=0.05, ell=float(arrays.ell), budget=4),
                       initial_view=first, planner="matisse-g")
  deltas = np.asarray(result.deltas)
  assert (deltas[1:, 1] == 0).all()  # it never changes, so Delta < tau_occ at every step
  assert bool(result.active[1]) and int(result.num_views) == 4


def test_the_result_names_the_reconstruction_like_the_state():
  result = _episode("matisse-g")
  with pytest.warns(DeprecationWarning, match="EpisodeResult.carved"):
    np.testing.assert_array_equal(result.carved, result.occupancy)
