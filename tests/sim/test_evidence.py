"""Geometric evidence against a NumPy reference, zero for unseen tokens, the
distance and incidence laws; observed surface samples against brute force."""

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from matisse_jax.camera import look_at, make_camera, pinhole_intrinsics
from matisse_jax.sim import evidence, render


def _camera(eye, target, width=64, height=48, fov=60.0):
  intrinsics = pinhole_intrinsics(width, height, fov_x_deg=fov)
  pose = look_at(jnp.asarray(eye, jnp.float32), jnp.asarray(target, jnp.float32))
  return make_camera(intrinsics, pose, width=width, height=height)


def _scene():
  translate = trimesh.transformations.translation_matrix
  meshes = [trimesh.creation.icosphere(subdivisions=3, radius=0.08),
            trimesh.creation.box(extents=(0.1, 0.1, 0.1), transform=translate((0.0, 0.2, 0.0)))]
  origins = np.array([[-0.1, -0.1, -0.1], [-0.06, 0.14, -0.06]], np.float32)
  token_sizes = np.array([0.2 / 4, 0.12 / 4], np.float32)
  return meshes, origins, token_sizes


def _reference(camera, obs, origins, token_sizes, token_grid, reference_distance):
  k = np.asarray(camera.intrinsics, np.float64)
  u = (np.arange(camera.width) + 0.5 - k[0, 2]) / k[0, 0]
  v = (np.arange(camera.height) + 0.5 - k[1, 2]) / k[1, 1]
  x, y = np.meshgrid(u, v)
  omega = (1 + x ** 2 + y ** 2) ** -1.5 / (k[0, 0] * k[1, 1])
  out = np.zeros((len(origins), token_grid ** 3))
  for (row, col) in zip(*np.nonzero(obs.object_id >= 0)):
    i = obs.object_id[row, col]
    if i >= len(origins):
      continue
    cell = np.floor((obs.points[row, col] - origins[i]) / token_sizes[i]).astype(int)
    if np.any(cell < 0) or np.any(cell >= token_grid):
      continue
    q = (cell[0] * token_grid + cell[1]) * token_grid + cell[2]
    out[i, q] += (obs.cos_incidence[row, col] * omega[row, col]
                  * (reference_distance / token_sizes[i]) ** 2)
  return out


@pytest.mark.parametrize("eye", [(0.5, 0.1, 0.3), (-0.2, -0.45, 0.1)])
def test_evidence_matches_the_numpy_reference(eye):
  meshes, origins, token_sizes = _scene()
  camera = _camera(eye, (0.0, 0.1, 0.0))
  obs = render.render_camera(render.Raycaster(meshes), camera)
  got = np.asarray(evidence.view_evidence(camera, np.nan_to_num(obs.points), obs.object_id,
                                          obs.cos_incidence, jnp.asarray(origins),
                                          jnp.asarray(token_sizes), token_grid=4, num_objects=2,
                                          reference_distance=0.5))
  want = _reference(camera, obs, origins, token_sizes, 4, 0.5)
  np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-9)
  # Zero exactly where no observed point of the object falls in the token.
  assert np.all(got >= 0)
  assert np.array_equal(got > 0, want > 0)
  assert (got > 0).any(axis=1).all()


def test_static_geometry_gives_no_evidence():
  meshes, origins, token_sizes = _scene()
  camera = _camera((0.5, 0.1, 0.3), (0.0, 0.1, 0.0))
  obs = render.render_camera(render.Raycaster(meshes), camera)
  # Declare only the first mesh an object: the box becomes static geometry.
  got = np.asarray(evidence.view_evidence(camera, np.nan_to_num(obs.points), obs.object_id,
                                          obs.cos_incidence, jnp.asarray(origins[:1]),
                                          jnp.asarray(token_sizes[:1]), token_grid=4,
                                          num_objects=1))
  assert got.shape == (1, 64)
  want = _reference(camera, obs, origins[:1], token_sizes[:1], 4, 1.0)
  np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-9)


def _plate_evidence(distance, tilt_deg, width=128):
  plate = trimesh.creation.box(extents=(0.1, 0.1, 0.001))
  plate.apply_transform(trimesh.transformations.rotation_matrix(np.deg2rad(tilt_deg), (1, 0, 0)))
  camera = _camera((0.0, 0.0, distance), (0.0, 0.0, 0.0), width=width, height=width, fov=40.0)
  obs = render.render_camera(render.Raycaster([plate]), camera)
  got = evidence.view_evidence(camera, np.nan_to_num(obs.points), obs.object_id,
                               obs.cos_incidence, jnp.array([[-0.1, -0.1, -0.1]]),
                               jnp.array([0.05]), token_grid=4, num_objects=1)
  return float(jnp.sum(got))


def test_evidence_falls_with_the_square_of_the_distance():
  near, far = _plate_evidence(0.4, 0.0), _plate_evidence(0.8, 0.0)
  np.testing.assert_allclose(near / far, 4.0, rtol=0.05)
  # A full face (0.1 m = two token faces wide: four token faces) seen
  # head-on from d has 4 * (d_ref / d)^2 in total.
  np.testing.assert_allclose(near, 4 * (1.0 / 0.4) ** 2, rtol=0.05)


def test_evidence_is_larger_head_on():
  head_on, oblique = _plate_evidence(0.5, 0.0), _plate_evidence(0.5, 60.0)
  assert oblique < head_on
  np.testing.assert_allclose(oblique / head_on, np.cos(np.deg2rad(60.0)) ** 2, rtol=0.1)


def test_evidence_does_not_depend_on_the_resolution():
  np.testing.assert_allclose(_plate_evidence(0.5, 30.0, width=64),
                             _plate_evidence(0.5, 30.0, width=160), rtol=0.05)


def test_observed_samples_match_brute_force_distances():
  meshes, origins, token_sizes = _scene()
  camera = _camera((0.5, 0.1, 0.3), (0.0, 0.1, 0.0))
  obs = render.render_camera(render.Raycaster(meshes), camera)
  rng = np.random.default_rng(0)
  samples = np.stack([trimesh.sample.sample_surface(m, 300, seed=i)[0]
                      for i, m in enumerate(meshes)]).astype(np.float32)
  samples[:, :5] += rng.normal(scale=0.01, size=(2, 5, 3))  # some off the surface
  radius = np.array([0.005, 0.01], np.float32)
  got = evidence.observed_samples(obs.points, obs.object_id, samples, radius)
  for i in range(2):
    points = obs.points[obs.object_id == i]
    distance = np.linalg.norm(samples[i][:, None] - points[None], axis=-1).min(axis=1)
    np.testing.assert_array_equal(got[i], distance <= radius[i])
  assert got.any(axis=1).all() and not got.all(axis=1).any()
  nothing = evidence.observed_samples(obs.points, np.full_like(obs.object_id, -1), samples, radius)
  assert not nothing.any()
