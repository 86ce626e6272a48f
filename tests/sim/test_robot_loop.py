"""The robot loop example: the velocity limit at every control step, distinct
valid views observed where the drone is, clearance kept, the first goal
against the travel-penalized score from the public API, and the compiled
scan against a step-by-step Python replay of the same pure step."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

import matisse_jax as mj
from examples import robot_loop
from matisse_jax import sim
from tests._fixtures import object_case

BUDGET = 4
CONTROL_STEPS = 90


def _arrays():
  return object_case()[1]  # the session's fork scene (tests/_fixtures.py)


def _config():
  return mj.planner_config(tau_occ=0.0, budget=BUDGET)


def _params(**overrides):
  options = dict(max_speed=0.6, dt=0.1, beta=0.5)
  options.update(overrides)
  return robot_loop.robot_params(**options)


def _first():
  return int(np.flatnonzero(np.asarray(_arrays().valid))[0])


@functools.lru_cache(maxsize=None)
def _loop():
  return robot_loop.run_robot_loop(_arrays(), _config(), _params(), _first(),
                                   control_steps=CONTROL_STEPS)


def test_every_control_step_respects_the_velocity_limit():
  arrays = _arrays()
  _, records = _loop()
  params = _params()
  path = np.concatenate([np.asarray(arrays.positions[_first()])[None],
                         np.asarray(records.position)])
  steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
  limit = float(params.max_speed) * float(params.dt)
  assert np.all(steps <= limit * (1 + 1e-5) + 1e-6)
  assert steps.max() > 0.9 * limit  # it does fly at full speed


def test_views_are_distinct_valid_and_observed_where_the_drone_is():
  arrays = _arrays()
  state, records = _loop()
  count = int(state.planner.step)
  views = np.asarray(state.planner.views)
  assert count == BUDGET and bool(state.done) and views[0] == _first()
  assert len(set(views.tolist())) == BUDGET and np.all(np.asarray(arrays.valid)[views])
  observed = np.asarray(records.observed)
  np.testing.assert_array_equal(observed[observed >= 0], views[1:])
  at = np.asarray(records.position)[observed >= 0]
  np.testing.assert_array_equal(at, np.asarray(arrays.positions)[views[1:]])
  np.testing.assert_array_equal(np.flatnonzero(np.asarray(state.planner.acquired)), np.sort(views))
  # Arrival steps increase, and the drone stops once done.
  arrival = np.asarray(state.arrival)
  assert np.all(np.diff(arrival) > 0)
  assert np.all(np.asarray(records.position)[arrival[-1] - 1:] == at[-1])


def test_the_drone_keeps_the_clearance_of_the_candidates():
  arrays = _arrays()
  state, records = _loop()
  target = np.asarray(arrays.target)
  radii = np.linalg.norm(np.asarray(arrays.positions)[np.asarray(state.planner.views)] - target, axis=1)
  flown = np.linalg.norm(np.asarray(records.position) - target, axis=1)
  assert flown.min() >= radii.min() * (1 - 1e-5)


def test_first_goal_maximizes_the_travel_penalized_score():
  arrays, config, params = _arrays(), _config(), _params(beta=3.0)
  first = _first()
  state = robot_loop.init_loop(arrays, config, params, first)
  memory = mj.memory_init(arrays.num_tokens, config.memory_depth)
  memory = jax.vmap(lambda e: mj.memory_update(memory, e[None], jnp.array([first])))(
      arrays.evidence[first])
  occupied = sim.reconstruction_tokens(
      sim.carve_view(sim.initial_reconstruction(arrays), arrays, first), arrays)
  occluders = mj.exposed_tokens(occupied.reshape(-1, 8, 8, 8)).reshape(occupied.shape)
  gains = np.asarray(mj.scene_gains(
      arrays.cameras, arrays.token_centers, occupied,
      mj.evidential_uncertainty(mj.accumulated_evidence(memory), config.alpha),
      jnp.ones(1, bool), token_size=arrays.token_size, occluders=occluders))
  acquired = np.zeros(arrays.num_candidates, bool)
  acquired[first] = True
  factor = np.asarray(mj.exploration_factor(arrays.positions, arrays.positions,
                                            jnp.asarray(acquired), lam=config.lam,
                                            ell=config.ell))
  # The path bound in NumPy: great-circle turn at the larger radius plus the radial change.
  target = np.asarray(arrays.target, np.float64)
  start = np.asarray(arrays.positions[first], np.float64) - target
  ends = np.asarray(arrays.positions, np.float64) - target
  r0, r1 = np.linalg.norm(start), np.linalg.norm(ends, axis=1)
  cosine = np.clip(ends @ start / np.maximum(r0 * r1, 1e-12), -1, 1)
  length = np.hypot(np.maximum(r0, r1) * np.arccos(cosine), r1 - r0)
  scores = gains * factor / (1 + 3.0 * length / float(params.max_speed))
  scores[~(np.asarray(arrays.valid) & ~acquired)] = -np.inf
  assert int(state.goal) == int(np.argmax(scores))
  plain = gains * factor
  plain[~(np.asarray(arrays.valid) & ~acquired)] = -np.inf
  # The penalty matters here: without it the first goal would be another, farther view.
  assert length[int(state.goal)] <= length[int(np.argmax(plain))]


def test_the_compiled_loop_equals_a_python_replay_of_its_step():
  arrays, config, params = _arrays(), _config(), _params()
  state = robot_loop.init_loop(arrays, config, params, _first())
  step = jax.jit(robot_loop.robot_step)
  positions, observed = [], []
  for _ in range(CONTROL_STEPS):
    state, record = step(state, arrays, config, params)
    positions.append(np.asarray(record.position))
    observed.append(int(record.observed))
  final, records = _loop()
  np.testing.assert_array_equal(np.asarray(records.observed), observed)
  np.testing.assert_allclose(np.asarray(records.position), np.stack(positions), atol=1e-5)
  np.testing.assert_array_equal(final.planner.views, state.planner.views)
  np.testing.assert_array_equal(final.arrival, state.arrival)
  np.testing.assert_array_equal(final.planner.occupancy, state.planner.occupancy)


@settings(max_examples=20)
@given(start=st.tuples(*[st.floats(-1.0, 1.0)] * 3), end=st.tuples(*[st.floats(-1.0, 1.0)] * 3),
       step=st.floats(0.01, 0.5))
def test_advance_flies_at_most_one_step_and_reaches_the_goal(start, end, step):
  start, end = np.asarray(start, np.float32), np.asarray(end, np.float32)
  target = np.zeros(3, np.float32)
  if min(np.linalg.norm(start), np.linalg.norm(end)) < 0.2:
    return
  bound = float(robot_loop.path_length(start, end, target))
  position = jnp.asarray(start)
  advance = jax.jit(robot_loop.advance)
  for _ in range(int(np.ceil(bound / step)) + 1):
    nxt = advance(position, jnp.asarray(end), target, step)
    assert float(jnp.linalg.norm(nxt - position)) <= step * (1 + 1e-5) + 1e-6
    assert float(jnp.linalg.norm(nxt)) >= min(np.linalg.norm(start), np.linalg.norm(end)) * (
        1 - 1e-5)
    position = nxt
  np.testing.assert_array_equal(np.asarray(position), end)


def test_the_example_script_runs_and_respects_its_speed_limit(capsys):
  # The script's main() in this process: no fresh interpreter to import JAX into.
  capsys.readouterr()
  robot_loop.main(["--object", "030_fork", "--resolution", "64", "--control-steps", "120"])
  out = capsys.readouterr().out
  assert "Stand-in" in out
  fastest = float(out.split("fastest step ")[1].split(" m/s")[0])
  assert 0 < fastest <= 0.5 + 1e-3
