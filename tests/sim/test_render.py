"""Rendering: depth of box/plane scenes against analytic ray-box intersection,
a brute-force ray-triangle reference, geometry ids, windows."""

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from matisse_jax.camera import look_at, make_camera, pinhole_intrinsics
from matisse_jax.sim import render, scene as scene_lib


def _camera(eye, target, width=40, height=30, fov=60.0):
  intrinsics = pinhole_intrinsics(width, height, fov_x_deg=fov)
  pose = look_at(jnp.asarray(eye, jnp.float32), jnp.asarray(target, jnp.float32))
  return make_camera(intrinsics, pose, width=width, height=height)


def _world_rays(camera):
  pose = np.asarray(camera.world_from_camera, np.float64)
  local = render.pixel_rays(camera).reshape(-1, 3)
  return pose[:3, 3], local @ pose[:3, :3].T  # z-depth = ray parameter for these


def _analytic_boxes(camera, boxes):
  """z-depth [H, W] and box index of the first hit of each pixel ray (slab test)."""
  origin, directions = _world_rays(camera)
  with np.errstate(divide="ignore", invalid="ignore"):
    inverse = 1.0 / directions
  best = np.full(len(directions), np.inf)
  index = np.full(len(directions), -1)
  for k, (lo, hi) in enumerate(boxes):
    t0 = (lo - origin) * inverse
    t1 = (hi - origin) * inverse
    enter = np.nanmax(np.minimum(t0, t1), axis=1)
    leave = np.nanmin(np.maximum(t0, t1), axis=1)
    hit = (enter <= leave) & (enter > 0) & (enter < best)
    best[hit] = enter[hit]
    index[hit] = k
  shape = (camera.height, camera.width)
  return best.reshape(shape), index.reshape(shape)


def _box_scene():
  boxes = np.array([[[-0.05, -0.04, 0.0], [0.07, 0.05, 0.12]],  # an object on the table
                    [[-0.6, -0.5, -0.05], [0.6, 0.5, 0.0]]])  # the table
  return boxes, render.Raycaster([scene_lib.box_mesh(*b) for b in boxes])


@pytest.mark.parametrize("eye", [(0.4, -0.3, 0.5), (0.0, 0.01, 0.8), (-0.5, 0.2, 0.15)])
def test_depth_of_a_box_on_a_plane_matches_the_analytic_depth(eye):
  boxes, raycaster = _box_scene()
  camera = _camera(eye, (0.0, 0.0, 0.05))
  obs = render.render_camera(raycaster, camera)
  depth, index = _analytic_boxes(camera, boxes)
  same = obs.object_id == np.where(np.isfinite(depth), index, render.NO_HIT)
  # Ids only differ for rays that graze an edge (none at this resolution).
  assert same.mean() > 0.995
  hit = same & np.isfinite(depth)
  assert hit.sum() > 100
  np.testing.assert_allclose(obs.depth[hit], depth[hit], rtol=1e-5, atol=1e-6)
  assert np.all(np.isinf(obs.depth[same & ~np.isfinite(depth)]))


def test_points_back_project_onto_the_hit_surfaces():
  boxes, raycaster = _box_scene()
  camera = _camera((0.3, 0.4, 0.6), (0.0, 0.0, 0.0))
  obs = render.render_camera(raycaster, camera)
  table = obs.object_id == 1
  assert table.any()
  np.testing.assert_allclose(obs.points[table][:, 2], 0.0, atol=1e-5)
  pose = np.asarray(camera.world_from_camera, np.float64)
  local = (obs.points[obs.hit] - pose[:3, 3]) @ pose[:3, :3]
  np.testing.assert_allclose(local[:, 2], obs.depth[obs.hit], rtol=1e-5)
  assert np.all(np.isnan(obs.points[~obs.hit]))
  # The table top is seen under the angle between the ray and the vertical.
  _, directions = _world_rays(camera)
  directions = directions.reshape(obs.depth.shape + (3,))
  cosine = np.abs(directions[..., 2]) / np.linalg.norm(directions, axis=-1)
  np.testing.assert_allclose(obs.cos_incidence[table], cosine[table], atol=1e-5)


def _moller_trumbore(origin, directions, triangles):
  """Nearest hit parameter of each ray over all triangles (brute force)."""
  a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
  e1, e2 = b - a, c - a
  p = np.cross(directions[:, None, :], e2[None])
  det = np.sum(e1[None] * p, axis=-1)
  with np.errstate(divide="ignore", invalid="ignore"):
    inverse = 1.0 / det
    s = origin - a
    u = np.sum(s[None] * p, axis=-1) * inverse
    q = np.cross(s, e1)
    v = np.sum(directions[:, None, :] * q[None], axis=-1) * inverse
    t = np.sum(e2 * q, axis=-1)[None] * inverse
  hit = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
  return np.where(hit, t, np.inf).min(axis=1)


def test_depth_of_a_curved_mesh_matches_brute_force_ray_triangle():
  mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
  camera = _camera((0.25, 0.1, 0.2), (0.0, 0.0, 0.0), width=24, height=20)
  obs = render.render_camera(render.Raycaster([mesh]), camera)
  origin, directions = _world_rays(camera)
  want = _moller_trumbore(origin, directions, mesh.triangles).reshape(obs.depth.shape)
  agree = np.isfinite(want) == obs.hit
  assert agree.mean() > 0.99
  both = agree & obs.hit
  np.testing.assert_allclose(obs.depth[both], want[both], rtol=1e-5)


def test_window_renders_only_inside_and_agrees_with_the_full_image():
  boxes, raycaster = _box_scene()
  camera = _camera((0.4, -0.3, 0.5), (0.0, 0.0, 0.05))
  full = render.render_camera(raycaster, camera)
  window = (5, 20, 10, 33)
  part = render.render_camera(raycaster, camera, window=window)
  inside = np.zeros(full.depth.shape, bool)
  inside[5:20, 10:33] = True
  np.testing.assert_array_equal(part.object_id[inside], full.object_id[inside])
  np.testing.assert_array_equal(part.depth[inside], full.depth[inside])
  assert np.all(part.object_id[~inside] == render.NOT_CAST)
  assert np.all(np.isnan(part.depth[~inside]))
  with pytest.raises(ValueError, match="window"):
    render.render_camera(raycaster, camera, window=(0, 31, 0, 10))


def test_cube_window_covers_the_projection():
  camera = _camera((0.5, 0.0, 0.0), (0.0, 0.0, 0.0))
  corners = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05)
                      for z in (-0.05, 0.05)])
  r0, r1, c0, c1 = render.cube_window(camera, corners, pad=0)
  assert 0 < r0 < r1 < camera.height and 0 < c0 < c1 < camera.width
  behind = render.cube_window(_camera((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)), corners)
  assert behind == (0, camera.height, 0, camera.width)


def test_geometry_ids_follow_scene_order():
  translate = trimesh.transformations.translation_matrix
  meshes = [trimesh.creation.box(extents=(0.1, 0.1, 0.1), transform=translate((0, y, 0)))
            for y in (-0.15, 0.15)]
  camera = _camera((0.6, 0.0, 0.0), (0.0, 0.0, 0.0))
  obs = render.render_camera(render.Raycaster(meshes), camera)
  ids = set(np.unique(obs.object_id).tolist())
  assert ids == {render.NO_HIT, 0, 1}
  # Looking along -x with z up, the image's x axis is world +y: object 0
  # (at y < 0) is on the left.
  assert np.nonzero(obs.object_id == 0)[1].mean() < camera.width / 2 < np.nonzero(
      obs.object_id == 1)[1].mean()


def test_render_rejects_bad_cameras():
  _, raycaster = _box_scene()
  intrinsics = pinhole_intrinsics(8, 8, fov_x_deg=60.0)
  batched = make_camera(intrinsics, jnp.broadcast_to(jnp.eye(4), (2, 4, 4)), width=8, height=8)
  with pytest.raises(ValueError, match="unbatched"):
    render.render_camera(raycaster, batched)
  with pytest.raises(ValueError, match="at least one mesh"):
    render.Raycaster([])
