"""Tests for matisse_jax.scoring: scene gain, pose distances, exploration, greedy."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from matisse_jax import scoring
from matisse_jax.camera import pinhole_intrinsics
from matisse_jax.candidates import cameras_looking_at
from matisse_jax.scoring import scene_gains
from matisse_jax.visibility import visible_tokens_batched

# ---------------------------------------------------------------- references


def reference_scene_gain(uncertainty, visible, occupied, active):
  """Plain loops over objects and tokens, in float64."""
  gains = []
  for i in range(len(active)):
    size = sum(bool(o) for o in occupied[i])
    if not active[i] or size == 0:
      continue
    seen = sum(float(u) for u, v, o in zip(uncertainty[i], visible[i], occupied[i]) if v and o)
    gains.append(seen / size)
  return sum(gains) / len(gains) if gains else 0.0


def reference_exploration(candidates, acquired, mask, lam, ell, metric, center=None):
  """A Python loop over candidates and acquired poses, in float64."""
  out = []
  for c in np.asarray(candidates, np.float64):
    rho = math.inf
    for a, m in zip(np.asarray(acquired, np.float64), mask):
      if not m:
        continue
      if metric == "euclidean":
        d = math.dist(c, a)
      else:
        u = c - np.asarray(center, np.float64)
        v = a - np.asarray(center, np.float64)
        cos = np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))
        d = math.acos(min(1.0, max(-1.0, cos)))
      rho = min(rho, d)
    out.append(1.0 if rho == math.inf else 1.0 - lam * math.exp(-rho ** 2 / (2 * ell ** 2)))
  return np.array(out)


def reference_greedy(scores, valid):
  best, best_key = -1, None
  for i, (s, v) in enumerate(zip(scores, valid)):
    if not v:
      continue
    key = -math.inf if math.isnan(s) else s
    if best_key is None or key > best_key:
      best, best_key = i, key
  return best


def _random_scene(rng, objects, tokens, *, p_occupied=0.5, p_visible=0.5, p_active=0.7):
  uncertainty = rng.uniform(1e-3, 1.0, (objects, tokens)).astype(np.float32)
  visible = rng.uniform(size=(objects, tokens)) < p_visible
  occupied = rng.uniform(size=(objects, tokens)) < p_occupied
  active = rng.uniform(size=objects) < p_active
  return uncertainty, visible, occupied, active


# ---------------------------------------------------------------- scene gain


# Object and token counts from small sets (one, a few, more): each new shape
# compiles every eager op again.
@given(seed=st.integers(0, 2 ** 32 - 1), objects=st.sampled_from([1, 2, 5]),
       tokens=st.sampled_from([1, 3, 8]), p_occupied=st.sampled_from([0.0, 0.2, 0.8, 1.0]))
def test_scene_gain_matches_loops_and_lies_in_unit_interval(seed, objects, tokens, p_occupied):
  rng = np.random.default_rng(seed)
  scene = _random_scene(rng, objects, tokens, p_occupied=p_occupied)
  got = float(scoring.scene_information_gain(*scene))
  assert not math.isnan(got)
  assert 0.0 <= got <= 1.0 + 1e-6
  np.testing.assert_allclose(got, reference_scene_gain(*scene), rtol=1e-5, atol=1e-7)


@given(seed=st.integers(0, 2 ** 32 - 1), objects=st.sampled_from([1, 2, 3, 5]))
def test_scene_gain_is_invariant_to_object_order(seed, objects):
  rng = np.random.default_rng(seed)
  scene = _random_scene(rng, objects, 8)  # 8 tokens: shapes of the test above
  order = rng.permutation(objects)
  permuted = (scene[0][order], scene[1][order], scene[2][order], scene[3][order])
  np.testing.assert_allclose(float(scoring.scene_information_gain(*permuted)),
                             float(scoring.scene_information_gain(*scene)), rtol=1e-6)


@given(seed=st.integers(0, 2 ** 32 - 1))
def test_scene_gain_of_one_object_is_its_normalized_gain(seed):
  rng = np.random.default_rng(seed)
  u, vis, occ, _ = _random_scene(rng, 1, 8)
  got = float(scoring.scene_information_gain(u, vis, occ, np.array([True])))
  size = occ[0].sum()
  expected = 0.0 if size == 0 else float(np.sum(u[0][vis[0] & occ[0]], dtype=np.float64)) / size
  np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7)


def test_scene_gain_balances_objects_of_different_size():
  # A large half-seen object and a small fully seen one count equally.
  u = np.ones((2, 8), np.float32)
  occ = np.array([[True] * 8, [True, True] + [False] * 6])
  vis = np.array([[True] * 4 + [False] * 4, [True] * 8])
  got = float(scoring.scene_information_gain(u, vis, occ, np.array([True, True])))
  np.testing.assert_allclose(got, 0.75, rtol=1e-6)  # mean of 4/8 and 2/2


def test_scene_gain_empty_and_inactive_objects_give_zero_not_nan():
  u = np.full((3, 4), 0.5, np.float32)
  vis = np.ones((3, 4), bool)
  empty = np.zeros((3, 4), bool)
  assert float(scoring.scene_information_gain(u, vis, empty, np.ones(3, bool))) == 0.0
  full = np.ones((3, 4), bool)
  assert float(scoring.scene_information_gain(u, vis, full, np.zeros(3, bool))) == 0.0
  # An empty active object is not counted: the score is the other object's gain.
  occ = np.array([[True] * 4, [False] * 4, [False] * 4])
  got = float(scoring.scene_information_gain(u, vis, occ, np.ones(3, bool)))
  np.testing.assert_allclose(got, 0.5, rtol=1e-6)
  # NaN uncertainty of unoccupied or unseen tokens cannot leak in under jit.
  u_nan = np.where(occ, u, np.nan).astype(np.float32)
  got = float(jax.jit(scoring.scene_information_gain)(u_nan, vis, occ, np.ones(3, bool)))
  np.testing.assert_allclose(got, 0.5, rtol=1e-6)


def test_scene_gain_leading_candidate_axis_equals_loop_and_vmap():
  rng = np.random.default_rng(0)
  u, _, occ, active = _random_scene(rng, 3, 16)
  visible = rng.uniform(size=(7, 3, 16)) < 0.5
  batched = np.asarray(scoring.scene_information_gain(u, visible, occ, active))
  assert batched.shape == (7,)
  looped = [reference_scene_gain(u, v, occ, active) for v in visible]
  np.testing.assert_allclose(batched, looped, rtol=1e-5, atol=1e-7)
  vmapped = jax.vmap(scoring.scene_information_gain, in_axes=(None, 0, None, None))(
      u, visible, occ, active)
  np.testing.assert_allclose(np.asarray(vmapped), batched, rtol=1e-6)
  jitted = jax.jit(scoring.scene_information_gain)(u, visible, occ, active)
  np.testing.assert_allclose(np.asarray(jitted), batched, rtol=1e-6)


@pytest.mark.parametrize("override,match", [
    (dict(uncertainty=np.ones((2, 4), np.int32)), "uncertainty"),
    (dict(visible=np.ones((2, 4), np.float32)), "visible"),
    (dict(occupied=np.ones((2, 4), np.int32)), "occupied"),
    (dict(active=np.ones(2, np.float32)), "active"),
    (dict(visible=np.ones((2, 5), bool)), "visible"),
    (dict(occupied=np.ones((3, 4), bool)), "occupied"),
    (dict(active=np.ones(3, bool)), "active"),
    (dict(uncertainty=np.ones(4, np.float32)), "uncertainty"),
    (dict(active=np.array(True)), "active"),
    (dict(visible=np.ones((3, 2, 4), bool), occupied=np.ones((2, 2, 4), bool)), "broadcast"),
    (dict(uncertainty=np.full((2, 4), np.nan, np.float32)), "uncertainty"),
])
def test_scene_gain_rejects_bad_input(override, match):
  args = dict(uncertainty=np.ones((2, 4), np.float32), visible=np.ones((2, 4), bool),
              occupied=np.ones((2, 4), bool), active=np.ones(2, bool))
  args.update(override)
  with pytest.raises(ValueError, match=match):
    scoring.scene_information_gain(**args)


# ---------------------------------------------------------------- pose distance


def test_pose_distance_euclidean_and_angular_match_numpy():
  rng = np.random.default_rng(0)
  a = rng.normal(size=(5, 1, 3)).astype(np.float32)
  b = rng.normal(size=(1, 4, 3)).astype(np.float32)
  center = np.array([0.1, -0.2, 0.3], np.float32)
  euclid = np.asarray(scoring.pose_distance(a, b, metric="euclidean"))
  assert euclid.shape == (5, 4)
  np.testing.assert_allclose(euclid, np.linalg.norm(a.astype(np.float64) - b, axis=-1),
                             rtol=1e-5)
  angle = np.asarray(scoring.pose_distance(a, b, metric="angular", center=center))
  u = a.astype(np.float64) - center
  v = b.astype(np.float64) - center
  cos = np.sum(u * v, -1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1))
  np.testing.assert_allclose(angle, np.arccos(np.clip(cos, -1, 1)), atol=1e-5)


def test_pose_distance_angular_is_accurate_near_zero_and_pi():
  center = np.zeros(3, np.float32)
  tiny = 1e-4
  a = np.array([[2.0, 0.0, 0.0]], np.float32)
  b = np.array([[3 * np.cos(tiny), 3 * np.sin(tiny), 0.0], [-1.0, 0.0, 0.0],
                [0.0, 0.0, 5.0]], np.float32)
  got = np.asarray(scoring.pose_distance(a, b, metric="angular", center=center))
  np.testing.assert_allclose(got, [tiny, np.pi, np.pi / 2], rtol=1e-3)
  # Scale invariance: only directions matter.
  np.testing.assert_allclose(
      np.asarray(scoring.pose_distance(a * 7, b, metric="angular", center=center)), got,
      rtol=1e-5)


def test_pose_distance_rejects_bad_input():
  a = np.zeros((2, 3), np.float32)
  with pytest.raises(ValueError, match="center"):
    scoring.pose_distance(a, a, metric="angular")
  with pytest.raises(ValueError, match="metric"):
    scoring.pose_distance(a, a, metric="cosine")
  with pytest.raises(ValueError, match="b"):
    scoring.pose_distance(a, np.zeros((2, 2), np.float32), metric="euclidean")
  with pytest.raises(ValueError, match="broadcast"):
    scoring.pose_distance(a, np.zeros((3, 3), np.float32), metric="euclidean")
  with pytest.raises(ValueError, match="center"):
    scoring.pose_distance(a, a, metric="angular", center=np.zeros(2, np.float32))


# ---------------------------------------------------------------- exploration factor


@given(seed=st.integers(0, 2 ** 32 - 1), acquired=st.sampled_from([0, 1, 2, 5]),
       lam=st.floats(0.0, 1.0), ell=st.floats(0.05, 2.0),
       metric=st.sampled_from(["euclidean", "angular"]))
def test_exploration_matches_loop_reference_and_bounds(seed, acquired, lam, ell, metric):
  rng = np.random.default_rng(seed)
  cands = rng.normal(size=(9, 3)).astype(np.float32)
  acq = rng.normal(size=(acquired, 3)).astype(np.float32)
  mask = rng.uniform(size=acquired) < 0.7
  center = np.array([0.05, 0.0, -0.05], np.float32)
  got = np.asarray(scoring.exploration_factor(cands, acq, mask, lam=lam, ell=ell,
                                              metric=metric, center=center))
  expected = reference_exploration(cands, acq, mask, lam, ell, metric, center)
  assert got.shape == (9,)
  np.testing.assert_allclose(got, expected, atol=2e-5)
  # The one kernel with the refinement's floored angular norm: the same factor.
  terms = scoring.ExplorationTerms(acquired=jnp.asarray(acq), acquired_mask=jnp.asarray(mask),
                                   lam=jnp.float32(lam), ell=jnp.float32(ell),
                                   center=jnp.asarray(center), metric=metric)
  safe = scoring.exploration_factor_unchecked(jnp.asarray(cands), terms, safe_norm=True)
  np.testing.assert_allclose(np.asarray(safe), expected, atol=2e-5)
  assert np.all(got >= 1 - lam - 1e-6) and np.all(got <= 1 + 1e-6)
  if not mask.any() or lam == 0.0:
    np.testing.assert_array_equal(got, np.ones(9, np.float32))


@given(lam=st.floats(0.0, 1.0), ell=st.floats(0.05, 2.0),
       metric=st.sampled_from(["euclidean", "angular"]))
def test_exploration_does_not_decrease_with_distance(lam, ell, metric):
  if metric == "euclidean":
    t = np.linspace(0.0, 5.0, 64)
    cands = np.stack([t, 0.5 * t, np.zeros_like(t)], -1).astype(np.float32)
  else:
    t = np.linspace(0.0, np.pi, 64)
    cands = np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], -1).astype(np.float32)
  acq = np.array([[0.0, 0.0, 0.0] if metric == "euclidean" else [1.0, 0.0, 0.0]], np.float32)
  got = np.asarray(scoring.exploration_factor(cands, acq, np.array([True]), lam=lam, ell=ell,
                                              metric=metric, center=np.zeros(3, np.float32)))
  assert np.all(np.diff(got) >= -1e-6)
  np.testing.assert_allclose(got[0], 1 - lam, atol=1e-6)  # zero distance


def test_exploration_without_acquired_poses_is_one():
  cands = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
  empty = scoring.exploration_factor(cands, np.zeros((0, 3), np.float32), np.zeros(0, bool),
                                     lam=0.9, ell=0.5)
  masked = scoring.exploration_factor(cands, cands, np.zeros(4, bool), lam=0.9, ell=0.5)
  np.testing.assert_array_equal(np.asarray(empty), np.ones(4))
  np.testing.assert_array_equal(np.asarray(masked), np.ones(4))


def test_exploration_vmaps_over_configurations_and_jits():
  rng = np.random.default_rng(3)
  cands = rng.normal(size=(6, 3)).astype(np.float32)
  acq = rng.normal(size=(3, 3)).astype(np.float32)
  mask = np.array([True, False, True])
  lams = np.array([0.0, 0.3, 1.0], np.float32)
  ells = np.array([0.2, 0.5, 1.5], np.float32)
  fn = lambda lam, ell: scoring.exploration_factor(cands, acq, mask, lam=lam, ell=ell)
  batched = np.asarray(jax.vmap(fn)(lams, ells))
  looped = np.stack([reference_exploration(cands, acq, mask, float(l), float(e), "euclidean")
                     for l, e in zip(lams, ells)])
  np.testing.assert_allclose(batched, looped, atol=2e-6)
  np.testing.assert_allclose(np.asarray(jax.jit(fn)(lams[1], ells[1])), looped[1], atol=2e-6)
  angular = jax.jit(lambda lam, ell, c: scoring.exploration_factor(
      cands, acq, mask, lam=lam, ell=ell, metric="angular", center=c))
  np.testing.assert_allclose(
      np.asarray(angular(0.5, 0.5, np.zeros(3, np.float32))),
      reference_exploration(cands, acq, mask, 0.5, 0.5, "angular", np.zeros(3)), atol=2e-5)


def test_the_floored_angular_norm_keeps_the_gradient_finite_at_zero_angle():
  """A candidate on the ray of an acquired pose: u x v = 0, where |u x v| has no gradient."""
  center = jnp.zeros(3, jnp.float32)
  terms = scoring.ExplorationTerms(acquired=jnp.array([[1.0, 0.0, 0.0]]),
                                   acquired_mask=jnp.array([True]), lam=jnp.float32(0.5),
                                   ell=jnp.float32(0.5), center=center, metric="angular")
  position = jnp.array([2.0, 0.0, 0.0])

  def factor(p, safe_norm):
    return scoring.exploration_factor_unchecked(p[None], terms, safe_norm=safe_norm)[0]

  safe = np.asarray(jax.grad(factor)(position, True))
  assert np.all(np.isfinite(safe))
  assert not np.all(np.isfinite(np.asarray(jax.grad(factor)(position, False))))
  np.testing.assert_allclose(float(factor(position, True)), 0.5, atol=1e-6)


def test_exploration_with_traced_zero_ell_is_not_nan():
  cands = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], np.float32)
  acq = np.zeros((1, 3), np.float32)
  got = jax.jit(lambda ell: scoring.exploration_factor(
      cands, acq, np.array([True]), lam=0.5, ell=ell))(0.0)
  np.testing.assert_allclose(np.asarray(got), [0.5, 1.0])


@pytest.mark.parametrize("override,match", [
    (dict(lam=-0.1), "lam"),
    (dict(lam=1.1), "lam"),
    (dict(lam=np.nan), "lam"),
    (dict(ell=0.0), "ell"),
    (dict(ell=-1.0), "ell"),
    (dict(lam=np.array([0.5, 0.5])), "lam"),
    (dict(metric="angular"), "center"),
    (dict(metric="manhattan"), "metric"),
    (dict(candidates=np.zeros((4,), np.float32)), "candidates"),
    (dict(candidates=np.zeros((4, 3), np.int32)), "candidates"),
    (dict(acquired=np.zeros((2, 2), np.float32)), "acquired"),
    (dict(acquired_mask=np.ones(3, bool)), "acquired_mask"),
    (dict(acquired_mask=np.ones(2, np.int32)), "acquired_mask"),
])
def test_exploration_rejects_bad_input(override, match):
  args = dict(candidates=np.zeros((4, 3), np.float32), acquired=np.ones((2, 3), np.float32),
              acquired_mask=np.ones(2, bool), lam=0.5, ell=0.5, metric="euclidean")
  args.update(override)
  with pytest.raises(ValueError, match=match):
    scoring.exploration_factor(args.pop("candidates"), args.pop("acquired"),
                               args.pop("acquired_mask"), **args)


# ---------------------------------------------------------------- greedy


_SCORE_VALUES = st.sampled_from([0.0, 0.5, 1.0, -2.0, math.inf, -math.inf, math.nan])


# XLA flushes float32 subnormals to zero on CPU, so they are left out here. The
# lengths come from a few sizes (each new one compiles the eager ops again).
@given(data=st.sampled_from([1, 2, 5, 12]).flatmap(lambda n: st.lists(
    st.tuples(_SCORE_VALUES | st.floats(-10, 10, width=32, allow_subnormal=False),
              st.booleans()),
    min_size=n, max_size=n)))
def test_greedy_matches_masked_argmax_reference(data):
  scores = np.array([s for s, _ in data], np.float32)
  valid = np.array([v for _, v in data])
  got = scoring.greedy_select(scores, valid)
  assert got.dtype == jnp.int32 and got.shape == ()
  assert int(got) == reference_greedy(scores.tolist(), valid.tolist())
  if valid.any():
    masked = np.where(valid & ~np.isnan(scores), scores, -np.inf)
    assert masked[int(got)] == masked.max() and valid[int(got)]


def test_greedy_edge_cases():
  nan = np.float32(np.nan)
  assert int(scoring.greedy_select(np.array([1.0, 2.0]), np.array([False, False]))) == -1
  assert int(scoring.greedy_select(np.array([nan, 0.1, nan]), np.ones(3, bool))) == 1
  assert int(scoring.greedy_select(np.array([5.0, nan, -np.inf]),
                                   np.array([False, True, True]))) == 1
  assert int(scoring.greedy_select(np.array([3.0, 1.0, 3.0, 3.0]),
                                   np.array([False, True, True, True]))) == 2


def test_greedy_batched_equals_loop_and_jit_equals_eager():
  rng = np.random.default_rng(5)
  scores = rng.normal(size=(6, 10)).astype(np.float32)
  valid = rng.uniform(size=(6, 10)) < 0.4
  batched = np.asarray(scoring.greedy_select(scores, valid))
  assert batched.shape == (6,)
  assert batched.tolist() == [reference_greedy(s.tolist(), v.tolist())
                              for s, v in zip(scores, valid)]
  np.testing.assert_array_equal(np.asarray(jax.vmap(scoring.greedy_select)(scores, valid)),
                                batched)
  np.testing.assert_array_equal(np.asarray(jax.jit(scoring.greedy_select)(scores, valid)),
                                batched)


@pytest.mark.parametrize("scores,valid,match", [
    (np.zeros(0, np.float32), np.zeros(0, bool), "empty"),
    (np.zeros(3, np.int32), np.ones(3, bool), "scores"),
    (np.zeros(3, np.float32), np.ones(3, np.int32), "valid"),
    (np.zeros(3, np.float32), np.ones(4, bool), "candidates"),
    (np.float32(1.0), np.array(True), "scores"),
])
def test_greedy_rejects_bad_input(scores, valid, match):
  with pytest.raises(ValueError, match=match):
    scoring.greedy_select(scores, valid)


def test_a_too_small_buffer_is_flagged_under_jit():
  centers = jnp.stack(jnp.meshgrid(*[jnp.arange(4.0) * 0.05] * 3, indexing="ij"), -1)
  centers = centers.reshape(1, -1, 3)
  occupied = jnp.ones((1, 64), bool)
  positions = jnp.array([[1.0, 0.2, 0.3], [0.1, 1.2, 0.1]])
  cameras = cameras_looking_at(positions, jnp.full(3, 0.075),
                               intrinsics=pinhole_intrinsics(32, 32, fov_x_deg=60.0),
                               width=32, height=32)

  @functools.partial(jax.jit, static_argnames="bound")
  def gains(bound):
    return scene_gains(cameras, centers, occupied, jnp.ones((1, 64)), jnp.ones(1, bool),
                       token_size=0.05, max_occupied=bound, return_overflow=True)

  full, fine = gains(64)
  small, overflow = gains(10)
  assert not bool(fine) and bool(overflow)
  assert np.all(np.asarray(small) <= np.asarray(full))
  visible, overflow = jax.jit(lambda o: visible_tokens_batched(
      cameras, centers[0], o, token_size=0.05, max_occupied=10, return_overflow=True))(
          occupied[0])
  assert bool(overflow) and visible.shape == (2, 64)
