"""Grouping objects and the multi-group episode: the paper's greedy rule against a plain
loop (ties, collinear objects, padding, order), the budget shares, the compiled episode
against a replay with the public step functions, and the robot setting's geometry."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import matisse_jax as mj
from examples import robot_groups, robot_loop
from matisse_jax.app import cli
from matisse_jax.app import report
from matisse_jax.app import robot as robot_app
from matisse_jax.episode import observe_precomputed
from matisse_jax import sim
from matisse_jax.sim import robot
from tests._fixtures import tabletop_case
from tests.reference.grouping import reference_deadlines, reference_groups

OBJECTS = 8  # one compiled shape for every hypothesis case (smaller scenes are padded)
_group_objects = jax.jit(mj.group_objects)


def _grouped(centers, mask, radius=0.5):
  return np.asarray(_group_objects(jnp.asarray(centers, jnp.float32), jnp.asarray(mask),
                                   radius=jnp.float32(radius)))


# Centres on a 0.25 m grid: many pairs exactly 0.5 m apart (ties) and many collinear rows.
grid_centers = st.lists(st.tuples(*[st.integers(-4, 4).map(lambda v: 0.25 * v)] * 2,
                                  st.sampled_from([0.0, 0.25])),
                        min_size=OBJECTS, max_size=OBJECTS)
float_centers = st.lists(st.tuples(*[st.floats(-1.5, 1.5, width=32)] * 3),
                         min_size=OBJECTS, max_size=OBJECTS)
masks = st.lists(st.booleans(), min_size=OBJECTS, max_size=OBJECTS)


@settings(max_examples=60)
@given(centers=st.one_of(grid_centers, float_centers), mask=masks)
def test_grouping_equals_the_reference_loop(centers, mask):
  labels = _grouped(centers, mask)
  assert labels.tolist() == reference_groups(np.float32(centers).tolist(), mask, 0.5)
  assert np.all(labels[~np.asarray(mask)] == -1)  # padded objects never join a group
  real = labels[np.asarray(mask)]
  if real.size:  # ids are consecutive from 0, in the order of the objects that start them
    firsts = [int(np.flatnonzero(labels == g)[0]) for g in range(real.max() + 1)]
    assert firsts == sorted(firsts) and set(real.tolist()) == set(range(real.max() + 1))


@settings(max_examples=30)
@given(centers=grid_centers, order=st.permutations(range(OBJECTS)))
def test_every_group_fits_the_radius_and_the_order_is_the_rule(centers, order):
  centers = np.float32(centers)[list(order)]
  labels = _grouped(centers, np.ones(OBJECTS, bool))
  assert labels.tolist() == reference_groups(centers.tolist(), None, 0.5)
  for g in range(labels.max() + 1):
    members = centers[labels == g]
    assert np.all(np.sum((members[:, None] - members[None]) ** 2, -1) <= 0.25)
    # A later object could not have joined an earlier group (it failed some member).
  for i in range(OBJECTS):
    for g in range(labels[i]):
      first = int(np.flatnonzero(labels == g)[0])
      if first < i:
        earlier = centers[(labels == g) & (np.arange(OBJECTS) < i)]
        assert np.any(np.sum((earlier - centers[i]) ** 2, -1) > 0.25)


def test_the_groups_depend_on_the_order_exactly_as_specified():
  # a - b - c on a line, 0.4 m apart: the first object starts the group.
  a, b, c = (0.0, 0, 0), (0.4, 0, 0), (0.8, 0, 0)
  pad = [(9.0, 9, 9)] * (OBJECTS - 3)
  mask = [True] * 3 + [False] * (OBJECTS - 3)
  assert _grouped([a, b, c] + pad, mask)[:3].tolist() == [0, 0, 1]  # {a, b}, {c}
  assert _grouped([b, a, c] + pad, mask)[:3].tolist() == [0, 0, 1]  # {b, a}, {c}
  assert _grouped([b, c, a] + pad, mask)[:3].tolist() == [0, 0, 1]  # {b, c}, {a}
  assert _grouped([a, c, b] + pad, mask)[:3].tolist() == [0, 1, 0]  # {a, b}, {c}
  # Within the radius of every member, not of the first one only: c is 0.4 from b only.
  assert _grouped([a, b, c] + pad, mask, radius=0.6)[:3].tolist() == [0, 0, 1]
  assert _grouped([a, b, c] + pad, mask, radius=0.8)[:3].tolist() == [0, 0, 0]  # a tie joins


def test_two_clusters_two_metres_apart_are_split():
  rng = np.random.default_rng(0)
  near = rng.uniform(-0.15, 0.15, (4, 3))
  far = rng.uniform(-0.15, 0.15, (4, 3)) + (2.0, 0.0, 0.0)
  centers = np.concatenate([near[:2], far[:2], near[2:], far[2:]])  # interleaved
  labels = _grouped(centers, np.ones(OBJECTS, bool))
  assert labels.tolist() == [0, 0, 1, 1, 0, 0, 1, 1]
  assert _grouped(centers, np.ones(OBJECTS, bool), radius=math.inf).tolist() == [0] * OBJECTS
  # jit and vmap over scenes: the same labels.
  batched = jax.jit(jax.vmap(lambda c: mj.group_objects(c, radius=0.5)))(
      jnp.stack([jnp.asarray(centers, jnp.float32)] * 2))
  np.testing.assert_array_equal(batched, [labels, labels])


@settings(max_examples=30)
@given(labels=st.lists(st.integers(-1, 3), min_size=6, max_size=6), budget=st.integers(1, 30))
def test_the_deadlines_share_the_budget_by_group_size(labels, budget):
  deadlines = np.asarray(mj.group_deadlines(jnp.asarray(labels), budget))
  assert deadlines.tolist() == reference_deadlines(labels, budget)
  if max(labels) >= 0:
    assert deadlines[max(labels)] == budget and np.all(np.diff(deadlines) >= 0)


def test_bad_inputs_raise():
  with pytest.raises(ValueError, match="centers must have shape"):
    mj.group_objects(jnp.zeros((3, 2)))
  with pytest.raises(ValueError, match="radius must be > 0"):
    mj.group_objects(jnp.zeros((3, 3)), radius=0.0)
  _, arrays = tabletop_case()
  with pytest.raises(ValueError, match="object_groups must hold group ids"):
    mj.run_grouped_episode(arrays, mj.planner_config(), object_groups=jnp.array([0, 2]),
                           candidate_groups=jnp.zeros(10, jnp.int32), initial_view=0,
                           planner="matisse-g")


# --- The multi-group episode --------------------------------------------------------

# The tabletop fixture (2 objects, 10 candidates on the cap) as two groups: object 0 with
# candidates 0-4, object 1 with candidates 5-9.
OBJECT_GROUPS = jnp.array([0, 1], jnp.int32)
CANDIDATE_GROUPS = jnp.array([0] * 5 + [1] * 5, jnp.int32)
BUDGET = 5


@functools.lru_cache(maxsize=None)
def _episode(tau_occ):
  _, arrays = tabletop_case()
  config = mj.planner_config(budget=BUDGET, tau_occ=tau_occ, ell=float(arrays.ell))
  return config, mj.run_grouped_episode(arrays, config, object_groups=OBJECT_GROUPS,
                                        candidate_groups=CANDIDATE_GROUPS, initial_view=2,
                                        planner="matisse-g")


@jax.jit
def _replay_step(state, group, arrays, config):
  """One step from the public functions: the group, its view, the choice, the observation."""
  deadlines = mj.group_deadlines(OBJECT_GROUPS, BUDGET)
  group = mj.next_group(state, arrays, OBJECT_GROUPS, CANDIDATE_GROUPS, group,
                        deadlines=deadlines)
  view_state, view_scene = mj.group_view(state, arrays, OBJECT_GROUPS, CANDIDATE_GROUPS, group)
  view = mj.select_view(view_state, view_scene, config, planner="matisse-g").view
  view = jnp.where(group < 2, view, -1)
  return observe_precomputed(state, arrays, view, tau_occ=config.tau_occ,
                             freezable=OBJECT_GROUPS == group), group


@jax.jit
def _replay_start(arrays, config):
  """The initial view 2, taken for group 0 (jitted: eager, its many small ops cost more)."""
  state = mj.init_state(arrays, memory_depth=config.memory_depth, budget=BUDGET)
  return observe_precomputed(state, arrays, 2, tau_occ=config.tau_occ,
                             freezable=OBJECT_GROUPS == 0)


@pytest.mark.parametrize("tau_occ", [0.0, 0.1])
def test_the_grouped_episode_equals_a_replay_of_the_public_step(tau_occ):
  _, arrays = tabletop_case()
  config, result = _episode(tau_occ)
  state = _replay_start(arrays, config)
  groups = [0]
  group = jnp.int32(0)
  for _ in range(BUDGET - 1):
    taken = int(state.step)
    state, group = _replay_step(state, group, arrays, config)
    if int(state.step) > taken:
      groups.append(int(group))
  episode = result.episode
  np.testing.assert_array_equal(episode.views, state.views)
  np.testing.assert_array_equal(episode.active, state.active)
  np.testing.assert_array_equal(episode.occupancy, state.occupancy)
  np.testing.assert_array_equal(episode.memory.evidence, state.memory.evidence)
  np.testing.assert_allclose(episode.deltas, state.deltas, atol=1e-6)
  count = int(episode.num_views)
  assert np.asarray(result.view_groups)[:count].tolist() == groups
  assert np.all(np.asarray(result.view_groups)[count:] == -1)
  # Each view comes from its group's own candidates, and the groups come in sequence.
  views = np.asarray(episode.views)[:count]
  assert np.asarray(CANDIDATE_GROUPS)[views].tolist() == groups and groups == sorted(groups)
  if tau_occ == 0.0:  # nothing freezes: the shares are spent, 3 views then 2 (round(5/2) = 3)
    assert groups == [0, 0, 0, 1, 1]


def test_views_of_one_group_reach_the_objects_of_later_groups():
  _, result = _episode(0.0)
  updated = np.asarray(result.episode.updated)
  # Object 1 (group 1) takes evidence from group 0's views, and only object 0 can freeze then.
  assert updated[:3, 1].all()
  assert np.asarray(result.episode.memory.evidence)[1].sum() > 0


# --- The mobile base of examples/robot_groups.py ------------------------------------------

CONTROL_STEPS = 160


@functools.lru_cache(maxsize=None)
def _base_loop(beta):
  _, arrays = tabletop_case()
  config = mj.planner_config(budget=BUDGET, tau_occ=0.0, ell=float(arrays.ell))
  params = robot_loop.robot_params(max_speed=0.6, dt=0.1, beta=beta)
  groups = robot_groups.Groups(OBJECT_GROUPS, CANDIDATE_GROUPS)
  state, records = robot_groups.run_base_loop(arrays, config, params, groups, 2,
                                              control_steps=CONTROL_STEPS)
  return params, state, records


def test_the_base_respects_its_velocity_limit_and_visits_the_groups_in_sequence():
  _, arrays = tabletop_case()
  params, state, records = _base_loop(0.5)
  path = np.concatenate([np.asarray(arrays.positions[2])[None], np.asarray(records.position)])
  steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
  limit = float(params.max_speed) * float(params.dt)
  assert np.all(steps <= limit * (1 + 1e-5) + 1e-6) and steps.max() > 0.9 * limit
  count = int(state.planner.step)
  views = np.asarray(state.planner.views)[:count]
  view_groups = np.asarray(state.view_groups)[:count]
  assert count == BUDGET and bool(state.done) and len(set(views.tolist())) == BUDGET
  assert view_groups.tolist() == [0, 0, 0, 1, 1]  # the shares, groups in sequence
  np.testing.assert_array_equal(np.asarray(CANDIDATE_GROUPS)[views], view_groups)
  observed = np.asarray(records.observed)
  np.testing.assert_array_equal(observed[observed >= 0], views[1:])
  np.testing.assert_array_equal(np.asarray(records.position)[observed >= 0],
                                np.asarray(arrays.positions)[views[1:]])


def test_without_a_travel_penalty_the_base_takes_the_grouped_episodes_views():
  _, result = _episode(0.0)
  _, state, _ = _base_loop(0.0)
  np.testing.assert_array_equal(state.planner.views, result.episode.views)
  np.testing.assert_array_equal(state.view_groups, result.view_groups)
  np.testing.assert_array_equal(state.planner.occupancy, result.episode.occupancy)


# --- The robot setting -----------------------------------------------------------------

TINY = dict(names=("025_mug", "011_banana", "061_foam_brick", "005_tomato_soup_can"),
            tables=2, width=32, height=24, grid_size=16, token_grid=4, per_ring=4,
            ring_offsets=(0.5, 1.0), heights=(1.0, 1.4), furniture=2)


@functools.lru_cache(maxsize=None)
def _tiny_robot(radius):
  options = dict(TINY)
  if not math.isfinite(radius):  # one group: twice the positions a ring, the grouped N
    options["per_ring"] *= 2
  return robot.robot_scene(options.pop("names"), seed=3, group_radius=radius, **options)


def test_the_robot_scene_groups_by_table_and_centres_every_candidate_set_on_its_group():
  rs = _tiny_robot(0.5)
  scene = rs.scene
  assert scene.setting == "robot" and rs.num_groups == 2
  # The tables stand 3 m apart: the groups are the tables.
  np.testing.assert_array_equal(rs.object_groups, rs.table_of_object)
  positions, valid = np.asarray(scene.positions), np.asarray(scene.valid)
  np.testing.assert_allclose(np.unique(positions[:, 2]), [1.0, 1.4])  # the mast's height band
  assert valid.sum() >= 8
  # Valid cameras stand outside every box (walls, tables, furniture) by the clearance.
  lo, hi = scene.static_boxes[None, :, 0], scene.static_boxes[None, :, 1]
  excess = np.maximum(np.maximum(lo - positions[valid][:, None], positions[valid][:, None] - hi),
                      0)
  assert np.linalg.norm(excess, axis=-1).min() >= scene.min_distance - 1e-6
  # Their bases stand clear of the tables' and furniture's footprints (the room shell is
  # the boxes 3 m high and the floor).
  boxes = scene.static_boxes
  standing = boxes[(boxes[:, 0, 2] == 0) & (boxes[:, 1, 2] < 2.5)]
  assert len(standing) == 2 + 2
  assert robot.base_clear(positions[valid], standing[:, :, :2], 0.25).all()
  unit = np.array([[[-0.5, -0.5], [0.5, 0.5]]])
  assert robot.base_clear(np.array([[0.0, 0, 1], [0.7, 0, 1], [0.8, 0, 1]]), unit,
                          0.25).tolist() == [False, False, True]
  centers = np.stack([obj.center for obj in scene.objects])
  forward = np.asarray(scene.cameras.world_from_camera)[:, :3, 2]
  for g in range(rs.num_groups):
    members = rs.candidate_groups == g
    center = centers[rs.object_groups == g].mean(axis=0)
    to_center = center - positions[members]
    to_center /= np.linalg.norm(to_center, axis=1, keepdims=True)
    np.testing.assert_allclose(forward[members], to_center, atol=1e-5)
    np.testing.assert_allclose(center, np.asarray(mj.group_center(
        _planning_stub(scene), jnp.asarray(rs.object_groups), g)), atol=1e-5)
  off = _tiny_robot(math.inf)
  assert off.num_groups == 1 and np.all(off.candidate_groups == 0)
  pooled = robot.one_group(rs)
  assert pooled.num_groups == 1 and pooled.candidate_groups.shape == rs.candidate_groups.shape


def test_the_robot_evaluation_plays_every_arm_and_reports_it():
  built = [(rs, sim.precompute(rs.scene, num_samples=256, progress=False))
           for rs in (_tiny_robot(0.5), _tiny_robot(math.inf))]
  payload = robot_app.evaluate(["random"], [0, 1], budget=4, progress=False,
                               layout_arms=lambda layout: robot_app.arms_of(*built))
  runs = {(r["grouping"], r["seed"]): r for r in payload["runs"]}
  assert sorted({arm for arm, _ in runs}) == sorted(robot_app.GROUPINGS)
  for run in payload["runs"]:
    assert sum(run["frames_per_group"]) == len(run["views"]) <= 4
    assert len(run["per_object"]["iou"]) == 4
    assert np.isclose(run["metrics"]["iou"], np.mean(run["per_object"]["iou"]))
  for seed in (0, 1):  # pooled starts where on starts, among group 0's candidates
    assert runs[("pooled", seed)]["views"][0] == runs[("on", seed)]["views"][0]
  payload.update(setting="robot", budget=4, tau_occ=0.1)
  table = report.robot_table(payload)
  assert table.count("| random |") == 3 and "| 025_mug | 0 |" in table
  # An empty reconstruction is counted, left out of the CD mean and of the CD difference.
  run = payload["runs"][0]
  run["per_object"]["chamfer_mm"][0] = run["metrics"]["chamfer_mm"] = math.inf
  row = next(line for line in report.robot_table(payload).splitlines()
             if line.startswith(f"| random | {run['grouping']} |"))
  mean = np.mean([v for r in payload["runs"] if r["grouping"] == run["grouping"]
                  for v in r["per_object"]["chamfer_mm"] if np.isfinite(v)])
  assert f"| {mean:.2f} (1 empty) |" in row


def _planning_stub(scene):
  """The token layout of a Scene as the planning functions read it."""
  return mj.PlanningScene(
      positions=jnp.asarray(scene.positions), cameras=scene.cameras,
      valid=jnp.asarray(scene.valid),
      token_centers=jnp.asarray(np.stack([obj.token_centers for obj in scene.objects])),
      token_size=jnp.asarray([obj.token_size for obj in scene.objects], jnp.float32),
      target=jnp.asarray(scene.target), metric=scene.metric, grid_size=scene.grid_size,
      token_grid=scene.token_grid)


@pytest.mark.parametrize("argv, message", [
    (["--objects-per-scene", "2"], "does not apply to --setting robot"),
    (["--planners", "matisse-g+refine"], "compiled planners only"),
    (["--budget", "0"], "--budget must be >= 1"),
])
def test_bad_robot_arguments_exit_with_code_2(argv, message, tmp_path, capsys):
  with pytest.raises(SystemExit) as exit_info:
    cli.main(["evaluate", "--setting", "robot", "--json", str(tmp_path / "out.json"), *argv])
  assert exit_info.value.code == 2
  assert message in capsys.readouterr().err
  assert not (tmp_path / "out.json").exists()
