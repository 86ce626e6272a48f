"""The torch-in-the-loop planner: generator calls in torch, planning in JAX, step by step."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import jax.numpy as jnp  # noqa: E402

import matisse_jax as mj  # noqa: E402

import bridges  # noqa: E402
from bridges import planner  # noqa: E402
from bridges.scenes import (NUM_CANDIDATES, candidate_cameras, candidate_images,  # noqa: E402
                            render)


pytestmark = pytest.mark.usefixtures("one_torch_thread")

CUBE_EDGE = 0.3
IMAGES = candidate_images()


@pytest.fixture(scope="module")
def cameras():
  return candidate_cameras()


@pytest.fixture(scope="module")
def generator():
  return bridges.ReferenceGenerator()


def plan(generator, cameras, **kwargs):
  # One budget everywhere: the compiled scoring step is shaped by it.
  settings = dict(budget=4, ell=0.3, tau_occ=0.0)
  settings.update({name: kwargs.pop(name) for name in list(kwargs) if name in settings})
  options = dict(cube_center=np.zeros(3), cube_edge=CUBE_EDGE,
                 config=mj.planner_config(**settings))
  options.update(kwargs)
  return bridges.plan_with_generator(generator, options.pop("render", render), cameras,
                                     **options)


@pytest.fixture(scope="module")
def result(generator, cameras):
  bridges.reset_transfer_stats()
  out = plan(generator, cameras)
  return out, bridges.transfer_stats()


def test_it_acquires_the_budget_without_repeats(result):
  out, _ = result
  assert out.stop_reason == "budget"
  assert len(out.selected) == 4 and len(set(out.selected)) == 4 and out.selected[0] == 0
  assert [len(step.views) for step in out.steps] == [1, 2, 3, 4]
  assert out.steps[-1].choice == -1
  assert out.evidence.shape == (4, 4096) and out.fused_features.shape == (4096, 8)


def test_each_choice_is_the_best_available_score(result):
  out, _ = result
  for step in out.steps[:-1]:
    np.testing.assert_allclose(step.scores, step.gains * step.exploration, rtol=1e-6)
    available = np.ones(NUM_CANDIDATES, bool)
    available[list(step.views)] = False
    masked = np.where(available, step.scores, -np.inf)
    assert step.choice == int(np.argmax(masked))
    assert np.all((step.gains >= 0) & (step.gains <= 1))


def test_memory_and_uncertainty_come_from_the_final_evidence(result):
  out, _ = result
  memory = mj.memory_update(mj.memory_init(4096, 5), out.evidence,
                            jnp.asarray(out.selected, jnp.int32))
  np.testing.assert_array_equal(np.asarray(memory.frames), np.asarray(out.memory.frames))
  np.testing.assert_allclose(np.asarray(memory.evidence), np.asarray(out.memory.evidence))
  expected = 1.0 / (1.0 + np.asarray(out.evidence).sum(axis=0))
  np.testing.assert_allclose(np.asarray(out.uncertainty), expected, rtol=1e-5)
  np.testing.assert_array_equal(
      np.asarray(out.token_occupancy),
      np.asarray(out.occupancy).reshape(16, 4, 16, 4, 16, 4).any(axis=(1, 3, 5)).reshape(-1))


def test_every_transfer_is_zero_copy(result):
  out, stats = result
  assert stats.copies == 0 and stats.transfers > 0
  assert all(step.copies == 0 for step in out.steps)
  assert all(set(step.timings) == {"render", "generator", "transfer", "plan"}
             for step in out.steps)


def test_logits_give_the_same_plan_in_jax_and_torch(result, cameras):
  out, _ = result
  raw = bridges.ReferenceGenerator(return_logits=True)
  runs = [plan(raw, cameras, evidence_backend=backend, tau_occ=1.0)  # stops at two views
          for backend in ("jax", "torch")]
  for other in runs:
    assert other.selected == out.selected[:2]
    np.testing.assert_allclose(np.asarray(other.evidence), np.asarray(runs[0].evidence),
                               rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(runs[0].steps[0].scores, out.steps[0].scores, rtol=1e-5)


def test_the_scoring_step_compiles_once(result, generator, cameras):
  before = planner._step._cache_size()
  plan(generator, cameras, first=3)
  assert planner._step._cache_size() == before


def test_invalid_candidates_are_never_chosen(generator, cameras):
  valid = np.ones(NUM_CANDIDATES, bool)
  valid[[1, 2, 5, 7]] = False
  out = plan(generator, cameras, valid=valid)
  assert not set(out.selected[1:]) & {1, 2, 5, 7}
  only_first = np.zeros(NUM_CANDIDATES, bool)
  out = plan(generator, cameras, valid=only_first)
  assert out.selected == (0,) and out.stop_reason == "no_candidates"


def test_a_stable_occupancy_stops_the_run(generator, cameras):
  out = plan(generator, cameras, tau_occ=1.0)
  assert out.stop_reason == "stable" and len(out.selected) == 2
  assert out.steps[0].occupancy_change is None and out.steps[1].stable


class FakeGenerator:
  """Evidence from a seeded RNG per frame, float64 outputs, optional masks seen."""

  token_grid = 16
  grid_size = 64

  def __init__(self, *, wrong=None):
    self.wrong = wrong
    self.saw_masks = []

  def __call__(self, views):
    self.saw_masks.append(views.masks is not None)
    num_views = views.num_views
    rows = [torch.rand(4096, generator=torch.Generator().manual_seed(int(f)),
                       dtype=torch.float64) for f in views.frames]
    evidence = torch.stack(rows)
    if self.wrong == "evidence":
      evidence = evidence[:, :100]
    occupancy = -torch.ones(64, 64, 64, dtype=torch.float64)
    occupancy[24:40, 24:40, 24:40] = 1.0
    return bridges.GeneratorOutput(token_features=torch.ones(num_views, 4096, 8),
                                   occupancy_logits=occupancy, evidence=evidence)


def test_float64_outputs_are_cast_explicitly_and_masks_are_passed(cameras):
  bridges.reset_transfer_stats()
  fake = FakeGenerator()
  mask = np.ones((64, 64), bool)
  out = plan(fake, cameras, render=lambda i: (IMAGES[i], mask))
  assert out.evidence.dtype == jnp.float32 and len(out.selected) == 4
  assert all(fake.saw_masks)
  stats = bridges.transfer_stats()
  # Evidence and occupancy logits are float64: two explicit casts per step.
  assert stats.reasons.get("dtype", 0) == 2 * 4 and stats.warnings == 0


def test_wrong_outputs_and_arguments_are_named(cameras, generator):
  with pytest.raises(ValueError, match="output.evidence"):
    plan(FakeGenerator(wrong="evidence"), cameras)
  with pytest.raises(ValueError, match="first"):
    plan(generator, cameras, first=NUM_CANDIDATES)
  with pytest.raises(ValueError, match="cube_edge"):
    plan(generator, cameras, cube_edge=0.0)
  with pytest.raises(ValueError, match="evidence_backend"):
    plan(generator, cameras, evidence_backend="numpy")
  with pytest.raises(ValueError, match="generator"):
    plan(object(), cameras)
  with pytest.raises(ValueError, match="render_view"):
    plan(generator, cameras, render=lambda i: torch.zeros(64, 64))


def test_loose_planner_arguments_are_deprecated_and_agree_with_a_config(generator, cameras):
  with pytest.warns(DeprecationWarning, match="config="):
    loose = bridges.plan_with_generator(generator, render, cameras, cube_center=np.zeros(3),
                                        cube_edge=CUBE_EDGE, budget=4, ell=0.3, tau_occ=0.0)
  assert loose.selected == plan(generator, cameras).selected
  with pytest.raises(ValueError, match="either config"):
    bridges.plan_with_generator(generator, render, cameras, cube_center=np.zeros(3),
                                cube_edge=CUBE_EDGE, config=mj.planner_config(), ell=0.3)


def test_static_boxes_hide_the_object_from_the_views_behind_them(generator, cameras):
  free = plan(generator, cameras)
  # A box that encloses the object's cube hides every token from every view.
  wall = np.array([[[-0.2, -0.2, -0.2], [0.2, 0.2, 0.2]]], np.float32)
  hidden = plan(generator, cameras, occluder_boxes=wall)
  scored = lambda out: [s.gains for s in out.steps if np.any(np.isfinite(s.gains))]  # noqa: E731
  assert scored(free) and all(np.nanmax(g) > 0 for g in scored(free))
  assert scored(hidden) and all(np.nanmax(g) == 0 for g in scored(hidden))


def test_every_registry_planner_plays_through_the_planning_step(generator, cameras):
  # The greedy planners pick the best score; the others follow their registry entry.
  occupancy = plan(generator, cameras, planner="occupancy-f")
  step = occupancy.steps[0]
  assert step.choice == int(np.nanargmax(np.where(np.arange(NUM_CANDIDATES) == 0, -np.inf,
                                                  step.scores)))
  assert step.occupancy.shape == (64, 64, 64) and step.occupancy.dtype == bool
  first = plan(generator, cameras, planner="random", key=jax_key(0)).selected
  assert first == plan(generator, cameras, planner="random", key=jax_key(0)).selected
  assert len(set(first)) == 4
  horizon = plan(generator, cameras, planner="matisse-rh")
  assert len(set(horizon.selected)) == 4
  no_gain = plan(generator, cameras, planner="no-ig")
  np.testing.assert_array_equal(no_gain.steps[1].gains[1:], 1.0)


def jax_key(seed):
  import jax  # pylint: disable=import-outside-toplevel
  return jax.random.PRNGKey(seed)


def test_planner_arguments_are_checked(generator, cameras):
  with pytest.raises(ValueError, match="needs a key"):
    plan(generator, cameras, planner="random")
  with pytest.raises(ValueError, match="ground truth"):
    plan(generator, cameras, planner="oracle")
  with pytest.raises(ValueError, match="planner"):
    plan(generator, cameras, planner="nope")
  with pytest.raises(ValueError, match="Matisse's gain only"):
    plan(generator, cameras, planner="occupancy-f", visibility=dict(splats=3))
  with pytest.raises(ValueError, match="PlanningScene"):
    plan(generator, cameras, scene=object())
