"""View refinement: the surrogate's gradient against finite differences
(float64), its sharp limit against the hard scene gain, its soft visibility
against a NumPy loop, the constraints after refinement (cube and cap),
refinement never lowering the true score, vmap over starts, bad input."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, example, given, settings, strategies as st


import matisse_jax as mj
from matisse_jax import action_spaces, refine, visibility
from matisse_jax.sim import (carve_view, initial_reconstruction, object_scene, precompute,
                             reconstruction_tokens, tabletop_scene)
from tests._fixtures import object_case, tabletop_case

STEPS = 8  # few Adam steps keep the tests fast; the constraints hold after any number


def _object():
  return object_case()  # the session's scenes (tests/_fixtures.py)


def _tabletop():
  return tabletop_case()


def _config(arrays, lam=0.5):
  # horizon 2, budget 4: the static sizes of sim/test_live's episodes (the config's static
  # fields key the compiled refinement program, so both modules share it).
  return mj.planner_config(ell=float(arrays.ell), lam=lam, horizon=2, budget=4)


@jax.jit
def _first_view_state(arrays, first):
  """One compiled program per scene shape (the eager operations compiled one by one)."""
  memory = mj.memory_init(arrays.num_tokens, 5)
  memory = jax.vmap(lambda e: mj.memory_update(memory, e[None], first[None]))(
      arrays.evidence[first])
  occupied = reconstruction_tokens(carve_view(initial_reconstruction(arrays), arrays, first),
                                   arrays)
  return occupied, mj.evidential_uncertainty(mj.accumulated_evidence(memory), 1.0)


def _state(arrays, first, uncertainty_seed=None):
  """Occupied tokens [O, Q] and U [O, Q] after acquiring candidate ``first``."""
  occupied, uncertainty = _first_view_state(arrays, jnp.int32(first))
  if uncertainty_seed is not None:
    rng = np.random.default_rng(uncertainty_seed)
    uncertainty = jnp.asarray(rng.uniform(0.05, 1.0, uncertainty.shape), jnp.float32)
  return occupied, uncertainty


def _acquired(arrays, first):
  """[4, 3] acquired poses (only ``first`` real) and their mask: the shapes of a
  4-view episode, so that the refined episode of test_sim_live reuses the program."""
  acquired = np.zeros((4, 3), np.float32)
  acquired[0] = np.asarray(arrays.positions[first])
  return jnp.asarray(acquired), jnp.zeros(4, bool).at[0].set(True)


def _valid(arrays):
  return np.flatnonzero(np.asarray(arrays.valid))


def _camera(arrays, view):
  return jax.tree_util.tree_map(lambda leaf: leaf[view:view + 1], arrays.cameras)


def _hard_gain(arrays, cameras, occupied, uncertainty, active):
  """The true gain as refine computes it: all O * Q tokens bound the buffer, boxes occlude."""
  t = arrays.token_grid
  occluders = mj.exposed_tokens(occupied.reshape(-1, t, t, t)).reshape(occupied.shape)
  return mj.scene_gains(cameras, arrays.token_centers, occupied, uncertainty, active,
                        token_size=arrays.token_size, occluders=occluders,
                        occluder_boxes=arrays.occluder_boxes,
                        max_occupied=arrays.num_objects * arrays.num_tokens)


@settings(max_examples=2)
@given(view_index=st.integers(1, 20), offset=st.tuples(*[st.floats(-0.05, 0.05)] * 3))
def test_surrogate_gradient_matches_finite_differences(view_index, offset):
  _, arrays = _object()
  valid = _valid(arrays)
  occupied, uncertainty = _state(arrays, int(valid[0]))
  active = jnp.ones(1, bool)
  acquired = np.asarray(arrays.positions)[valid[:1]].astype(np.float64)
  with jax.enable_x64(True):
    position = jnp.asarray(np.asarray(arrays.positions[valid[view_index % len(valid)]],
                                      np.float64) + np.asarray(offset))

    def score(p):
      return refine.surrogate_gain(p, arrays, occupied, uncertainty, active,
                                   acquired=jnp.asarray(acquired), acquired_mask=jnp.ones(1, bool),
                                   lam=0.5, ell=0.5)

    steps = np.array([1e-6, 2.5e-7])
    shifts = (steps[:, None, None, None] * np.array([1.0, -1.0])[None, :, None, None]
              * np.eye(3)[None, None])  # [h, sign, axis, 3]
    # One compiled program: the gradient at the position and the values at the shifts.
    points = jnp.concatenate([position[None], position + jnp.asarray(shifts.reshape(-1, 3))])
    values, gradients = jax.vmap(jax.value_and_grad(score))(points)
    gradient = np.asarray(gradients[0])
    assert gradient.dtype == np.float64
    here, values = float(values[0]), np.asarray(values[1:]).reshape(2, 2, 3)
    estimates = (values[:, 0] - values[:, 1]) / (2 * steps[:, None])  # [h, axis]
  # The buffer's cell layout is piecewise constant, so the surrogate is
  # piecewise smooth: a difference that straddles a jump shows as a
  # disagreement of the two step sizes and is no test of the gradient. A point
  # on a jump itself (both sides equal, the point apart: central differences
  # agree there) shows as a second difference far above its smooth h^2 size.
  assume(np.all(np.abs(estimates[0] - estimates[1]) <= 1e-6 + 1e-4 * np.abs(estimates[0])))
  assume(np.all(np.abs(values[1, 0] + values[1, 1] - 2 * here) <= 1e-9))
  # float64 central differences at h = 1e-6 are accurate to ~1e-9 here.
  np.testing.assert_allclose(gradient, estimates[0], rtol=1e-4, atol=1e-7)
  assert np.any(np.abs(gradient) > 1e-5)  # not a trivially flat point


@settings(max_examples=2)
@given(seed=st.integers(0, 2 ** 16))
@example(seed=1)
def test_sharp_surrogate_equals_the_hard_gain(seed):
  for case in (_object, _tabletop):
    _, arrays = case()
    valid = _valid(arrays)
    occupied, uncertainty = _state(arrays, int(valid[0]), uncertainty_seed=seed)
    active = jnp.ones(arrays.num_objects, bool)
    hard = np.asarray(_hard_gain(arrays, arrays.cameras, occupied, uncertainty, active))
    views = valid[::max(1, len(valid) // 8)]

    def surrogate(view, **temperatures):
      return float(refine.surrogate_gain(arrays.positions[view], arrays, occupied, uncertainty,
                                         active, **temperatures))

    # The offset must stay below the depth gap between two cubes entered one
    # after the other near their shared edge (exact ray entries, float32).
    sharp = [surrogate(v, depth_temperature=1e-7, depth_offset=1e-5, pixel_temperature=1e-3)
             for v in views]
    np.testing.assert_allclose(sharp, hard[views], rtol=1e-3, atol=1e-5)
    # At the default temperatures it is a different (smooth) function: some view differs
    # (one given view may land where the two agree to 1e-4, as seed 1 showed).
    smooth = np.array([surrogate(v) for v in views])
    assert np.max(np.abs(smooth - hard[views])) > 1e-4


def _sigmoid(x):
  return 1.0 / (1.0 + np.exp(-x))


def test_soft_visibility_matches_a_numpy_loop():
  _, arrays = _object()
  valid = _valid(arrays)
  occupied, uncertainty = _state(arrays, int(valid[0]), uncertainty_seed=3)
  active = jnp.ones(1, bool)
  view = int(valid[5])
  temperature, offset, pixel = 0.3, 0.4, 2.0
  surrogate = float(refine.surrogate_gain(arrays.positions[view], arrays, occupied, uncertainty,
                                          active, depth_temperature=temperature,
                                          depth_offset=offset, pixel_temperature=pixel))
  camera = jax.tree_util.tree_map(lambda leaf: leaf[view], arrays.cameras)
  occluders = np.asarray(mj.exposed_tokens(occupied.reshape(1, 8, 8, 8)).reshape(1, -1))
  slots = np.flatnonzero(np.asarray(occupied)[0] & occluders[0])
  points = np.asarray(arrays.token_centers)[0, slots]
  half = 0.5 * float(arrays.token_size[0])
  # The samples (cells, exact ray entries, hits) are the hard kernel's;
  # the buffer, the soft depth test and the frustum are redone here.
  ray_samples = jax.jit(visibility.ray_samples, static_argnames=("buffer_size", "splats"))
  samples = ray_samples(  # one compiled program, not one per operation
      camera, jnp.asarray(points), jnp.ones(len(slots), bool),
      jnp.full((len(slots), 3), half, jnp.float32), buffer_size=64,
      splats=visibility.resolve_splats(None, int(np.asarray(occupied).size)))
  cell, entry, hit = (np.asarray(a) for a in (samples.cell, samples.entry, samples.hit))
  nearest = {}
  for c, e in zip(cell[hit], entry[hit]):
    nearest[c] = max(nearest.get(c, 0.0), e)
  tie = 1.0 + visibility.TIE_TOLERANCE
  edge = 2 * half
  soft = []
  for m in range(len(slots)):
    margins = [(tie / nearest[c] - 1 / e + offset * edge) / (temperature * edge)
               for c, e in zip(cell[m][hit[m]], entry[m][hit[m]])]
    soft.append(max([_sigmoid(x) for x in margins], default=0.0))
  u_min, u_max = (np.asarray(a) for a in samples.u_range)
  v_min, v_max = (np.asarray(a) for a in samples.v_range)
  width, height = camera.width, camera.height
  frustum = (_sigmoid(u_max / pixel) * _sigmoid((width - u_min) / pixel)
             * _sigmoid(v_max / pixel) * _sigmoid((height - v_min) / pixel))
  soft = np.array(soft) * frustum
  weight = np.asarray(uncertainty)[0, slots] / np.asarray(occupied)[0].sum()
  np.testing.assert_allclose(surrogate, float(soft @ weight), rtol=1e-4)


def _feasible_numpy(space, position, arrays, obstacles):
  """Exact constraint check in float64: in the space, clear of every occupied cube."""
  position = np.asarray(position, np.float64)
  center = np.asarray(space.center, np.float64)
  if space.kind == "cube":
    inside = np.all(position >= np.asarray(space.lower) - 1e-5) and np.all(
        position <= np.asarray(space.upper) + 1e-5)
  else:
    offset = position - center
    radius = np.linalg.norm(offset)
    inside = (abs(radius - float(space.radius)) < 1e-4
              and offset[2] / radius >= float(space.cos_max) - 1e-5)
  half = 0.5 * np.asarray(arrays.token_size, np.float64)[:, None, None]
  centers = np.asarray(arrays.token_centers, np.float64)
  excess = np.maximum(np.abs(position - centers) - half, 0.0)
  distance = np.linalg.norm(excess, axis=-1)[np.asarray(obstacles)]
  lower, upper = np.asarray(space.static_lower), np.asarray(space.static_upper)
  static = np.linalg.norm(np.maximum(np.maximum(lower - position, position - upper), 0.0), axis=-1)
  clearance = float(space.min_distance) * (1 - 1e-4)
  return inside and np.all(distance >= clearance) and np.all(static >= clearance)


def _random_start(scene, rng):
  space = action_spaces.action_space(scene)
  for _ in range(1000):
    if space.kind == "cube":
      start = rng.uniform(np.asarray(space.lower), np.asarray(space.upper))
    else:
      cos = rng.uniform(float(space.cos_max), 1.0)
      azimuth = rng.uniform(0, 2 * np.pi)
      sin = np.sqrt(1 - cos * cos)
      start = (np.asarray(space.center)
               + float(space.radius) * np.array([sin * np.cos(azimuth), sin * np.sin(azimuth),
                                                 cos]))
    yield start.astype(np.float32)


@settings(max_examples=4)
@given(case=st.sampled_from(["object", "tabletop"]), seed=st.integers(0, 2 ** 16),
       lam=st.floats(0.0, 1.0))
def test_refinement_keeps_the_constraints_and_never_lowers_the_true_score(case, seed, lam):
  scene, arrays = _object() if case == "object" else _tabletop()
  rng = np.random.default_rng(seed)
  space = action_spaces.action_space(scene)
  valid = _valid(arrays)
  first = int(rng.choice(valid))
  occupied, uncertainty = _state(arrays, first, uncertainty_seed=seed)
  active = jnp.asarray(rng.uniform(size=arrays.num_objects) < 0.8).at[0].set(True)
  start = next(s for s in _random_start(scene, rng) if _feasible_numpy(space, s, arrays, occupied))
  acquired, mask = _acquired(arrays, first)
  config = _config(arrays, lam)
  result = refine.refine_view(arrays, occupied=occupied, uncertainty=uncertainty, active=active,
                              acquired=acquired, acquired_mask=mask, start=start,
                              config=config, space=space, steps=STEPS)
  position = np.asarray(result.position)
  assert _feasible_numpy(space, position, arrays, occupied)
  # The camera sits at the position and looks at the target.
  pose = np.asarray(result.camera.world_from_camera)
  np.testing.assert_allclose(pose[:3, 3], position, atol=1e-6)
  toward = np.asarray(arrays.target) - position
  np.testing.assert_allclose(pose[:3, 2], toward / np.linalg.norm(toward), atol=1e-5)
  # True scores, recomputed with the public API.
  def true_score(camera, where):
    batched = jax.tree_util.tree_map(lambda leaf: leaf[None], camera)
    gain = _hard_gain(arrays, batched, occupied, uncertainty, active)[0]
    factor = mj.exploration_factor(jnp.asarray(where)[None], acquired, mask,
                                   lam=lam, ell=config.ell, metric=arrays.metric,
                                   center=arrays.target)[0]
    return float(gain * factor)
  start_camera = mj.cameras_looking_at(jnp.asarray(start)[None], arrays.target,
                                       intrinsics=arrays.cameras.intrinsics[0], width=scene.width,
                                       height=scene.height)
  start_camera = jax.tree_util.tree_map(lambda leaf: leaf[0], start_camera)
  np.testing.assert_allclose(float(result.discrete_gain), true_score(start_camera, start),
                             rtol=1e-5, atol=1e-7)
  np.testing.assert_allclose(float(result.gain), true_score(result.camera, position),
                             rtol=1e-5, atol=1e-7)
  assert float(result.gain) >= float(result.discrete_gain)
  if bool(result.kept):
    assert float(result.refined_gain) > float(result.discrete_gain)
    assert int(result.iterate) >= 1
  else:
    np.testing.assert_array_equal(position, start)
    assert int(result.iterate) == 0


def test_refinement_improves_some_views_of_a_simple_scene():
  # Not a property (refinement may find nothing better), but on this scene
  # the surrogate's ascent beats the candidate grid from most starts.
  scene, arrays = _object()
  valid = _valid(arrays)
  occupied, uncertainty = _state(arrays, int(valid[0]))
  acquired, mask = _acquired(arrays, int(valid[0]))
  kept = [bool(refine.refine_view(arrays, occupied=occupied, uncertainty=uncertainty,
                                  active=jnp.ones(1, bool), acquired=acquired,
                                  acquired_mask=mask, start=arrays.positions[v],
                                  config=_config(arrays), space=action_spaces.action_space(scene),
                                  steps=STEPS).kept)
          for v in valid[1:6]]
  assert any(kept)


def test_vmap_over_starts_equals_a_loop():
  scene, arrays = _object()
  valid = _valid(arrays)
  occupied, uncertainty = _state(arrays, int(valid[0]))
  acquired, mask = _acquired(arrays, int(valid[0]))
  space, config = action_spaces.action_space(scene), _config(arrays)
  starts = arrays.positions[valid[1:3]]
  def run(start):
    return refine.refine_view(arrays, occupied=occupied, uncertainty=uncertainty,
                              active=jnp.ones(1, bool), acquired=acquired, acquired_mask=mask,
                              start=start, config=config, space=space, steps=STEPS)

  batched = jax.vmap(run)(starts)
  for i in range(2):
    single = run(starts[i])
    # The vmapped program rounds differently; 40 Adam steps on a piecewise
    # smooth surrogate can amplify that to millimetres (and a few tokens of
    # the piecewise constant true gain).
    np.testing.assert_allclose(batched.position[i], single.position, atol=1e-2)
    np.testing.assert_array_equal(batched.kept[i], single.kept)
    np.testing.assert_allclose(batched.gain[i], single.gain, rtol=5e-2)
    # Each vmapped result is the true score of its own pose.
    camera = jax.tree_util.tree_map(lambda leaf, i=i: leaf[i:i + 1], batched.camera)
    hard = _hard_gain(arrays, camera, occupied, uncertainty, jnp.ones(1, bool))[0]
    factor = mj.exploration_factor(batched.position[i][None], acquired, mask, lam=config.lam,
                                   ell=config.ell, metric=arrays.metric,
                                   center=arrays.target)[0]
    np.testing.assert_allclose(batched.gain[i], hard * factor, rtol=1e-5)


def test_action_spaces_of_the_settings():
  scene, arrays = _object()
  space = action_spaces.action_space(scene)
  assert space.kind == "cube"
  np.testing.assert_allclose(np.asarray(space.upper) - np.asarray(space.lower), 1.0, atol=1e-6)
  scene, arrays = _tabletop()
  space = action_spaces.action_space(scene)
  assert space.kind == "cap" and space.static_lower.shape == (1, 3)
  offsets = np.asarray(arrays.positions) - np.asarray(arrays.target)
  np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), float(space.radius), rtol=1e-5)
  # Projection onto the cap lands on the sphere inside the cap.
  far = np.asarray(space.center) + np.array([3.0, 0.0, -1.0])
  projected = np.asarray(action_spaces.project_to_space(space, jnp.asarray(far, jnp.float32)))
  offset = projected - np.asarray(space.center)
  np.testing.assert_allclose(np.linalg.norm(offset), float(space.radius), rtol=1e-5)
  np.testing.assert_allclose(offset[2] / np.linalg.norm(offset), float(space.cos_max), atol=1e-5)


def test_bad_arguments_raise():
  scene, arrays = _object()
  valid = _valid(arrays)
  occupied, uncertainty = _state(arrays, int(valid[0]))
  active = jnp.ones(1, bool)
  space, config = action_spaces.action_space(scene), _config(arrays)
  kwargs = dict(occupied=occupied, uncertainty=uncertainty, active=active,
                acquired=jnp.zeros((1, 3)), acquired_mask=jnp.zeros(1, bool), config=config)
  with pytest.raises(ValueError, match="start"):
    refine.refine_view(arrays, start=jnp.zeros(2), space=space, **kwargs)
  with pytest.raises(ValueError, match="steps"):
    refine.refine_view(arrays, start=arrays.positions[1], space=space, steps=0, **kwargs)
  with pytest.raises(ValueError, match="space"):
    refine.refine_view(arrays, start=arrays.positions[1], space=None, **kwargs)
  with pytest.raises(ValueError, match="occupied"):
    refine.refine_view(arrays, start=arrays.positions[1], space=space,
                       **dict(kwargs, occupied=occupied[0]))
  with pytest.raises(ValueError, match="either state"):
    refine.refine_view(arrays, start=arrays.positions[1], space=space,
                       state=mj.init_state(arrays, memory_depth=2, budget=2), **kwargs)
  with pytest.raises(ValueError, match="depth_temperature"):
    refine.surrogate_gain(arrays.positions[1], arrays, occupied, uncertainty, active,
                          depth_temperature=0.0)
  with pytest.raises(ValueError, match="learning_rate"):
    refine.refine_view(arrays, start=arrays.positions[1], space=space, learning_rate=-1.0,
                       **kwargs)
  with pytest.warns(DeprecationWarning, match="positional|deprecated"):
    refine.refine_view(arrays, occupied, uncertainty, active, jnp.zeros((1, 3)),
                       jnp.zeros(1, bool), arrays.positions[int(valid[1])], config=config,
                       space=space, steps=1)


def test_a_sphere_action_space_keeps_the_radius():
  space = mj.sphere_action_space(jnp.zeros(3), 1.2)
  rng = np.random.default_rng(0)
  for point in rng.normal(size=(20, 3)) * 2:
    projected = np.asarray(action_spaces.project_to_space(space, jnp.asarray(point, jnp.float32)))
    assert abs(np.linalg.norm(projected) - 1.2) < 1e-5
  box = mj.box_action_space(-np.ones(3), np.ones(3), center=np.zeros(3))
  np.testing.assert_allclose(action_spaces.project_to_space(box, jnp.array([2.0, 0.5, -3.0])),
                             [1.0, 0.5, -1.0])
  with pytest.raises(ValueError, match="radius"):
    mj.sphere_action_space(jnp.zeros(3), 0.0)