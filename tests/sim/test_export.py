"""GLB export: the file loads back with the scene's meshes and boxes where they
are, one frustum per chosen view with its apex at the camera centre, its axis
towards the target and its corners on the image corners (checked by
projecting them with the camera), for any camera; bad inputs write nothing."""

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from matisse_jax.camera import Camera, project
from matisse_jax.sim.export import FRUSTUM_DEPTH_FRACTION, Y_UP_FROM_Z_UP, scene_glb
from matisse_jax.sim.scene import tabletop_scene

VIEWS = {"matisse": [0, 2, 5], "random": [1]}


@functools.lru_cache(maxsize=None)
def _scene():
  meshes = [trimesh.creation.box(extents=(0.1, 0.15, 0.2)),
            trimesh.creation.icosphere(subdivisions=1, radius=0.05)]
  return tabletop_scene(meshes, seed=0, count=6, width=32, height=24, grid_size=16,
                        token_grid=4)


def _nodes(loaded, prefix):
  return sorted(name for name in loaded.graph.nodes_geometry if name.startswith(prefix))


def _frustum(loaded, node):
  """[5, 3] world vertices of a loaded frustum: the apex first, then the other four."""
  vertices = np.asarray(loaded.geometry[loaded.graph[node][1]].vertices, np.float64)
  faces = np.asarray(loaded.geometry[loaded.graph[node][1]].faces)
  assert vertices.shape == (5, 3) and faces.shape == (6, 3)
  apex = np.argmax(np.bincount(faces.ravel(), minlength=5))  # on the four side faces
  return np.concatenate([vertices[apex:apex + 1], np.delete(vertices, apex, axis=0)])


def _camera(scene, view):
  return Camera(intrinsics=jnp.asarray(scene.cameras.intrinsics[view]),
                world_from_camera=jnp.asarray(scene.cameras.world_from_camera[view]),
                width=scene.width, height=scene.height)


def _check_frustum(frustum, camera, depth, target=None):
  center = np.asarray(camera.center, np.float64)
  np.testing.assert_allclose(frustum[0], center, atol=1e-5)
  pixels, depths = project(camera, jnp.asarray(frustum[1:], jnp.float32))
  np.testing.assert_allclose(np.asarray(depths), depth, rtol=1e-4)
  width, height = camera.width, camera.height
  corners = {(0.0, 0.0), (width, 0.0), (width, height), (0.0, height)}
  got = {tuple(np.round(np.asarray(p, np.float64), 2)) for p in pixels}
  assert got == corners
  if target is not None:
    axis = frustum[1:].mean(axis=0) - frustum[0]
    to_target = np.asarray(target, np.float64) - center
    cosine = axis @ to_target / (np.linalg.norm(axis) * np.linalg.norm(to_target))
    assert cosine > 1 - 1e-5


def test_glb_loads_back_with_the_meshes_and_boxes_and_no_temp_file(tmp_path):
  scene = _scene()
  directory = tmp_path / "matisse-out"
  path = scene_glb(directory / "scene.glb", scene, VIEWS)
  assert path == directory / "scene.glb"
  assert sorted(p.name for p in directory.iterdir()) == ["scene.glb"]
  assert path.read_bytes()[:4] == b"glTF"
  loaded = trimesh.load(path)
  objects, statics = _nodes(loaded, "object/"), _nodes(loaded, "static/")
  assert len(objects) == scene.num_objects and len(statics) == len(scene.static_boxes) == 1
  for node, mesh in zip(objects, scene.meshes):
    geometry = loaded.geometry[loaded.graph[node][1]]
    np.testing.assert_allclose(geometry.bounds, mesh.bounds, atol=1e-5)
    assert len(geometry.vertices) == len(mesh.vertices)
  for node, box in zip(statics, scene.static_boxes):
    np.testing.assert_allclose(loaded.geometry[loaded.graph[node][1]].bounds, box, atol=1e-5)
  # Viewers get y up: every node carries the rotation, which maps z to y.
  for node in loaded.graph.nodes_geometry:
    np.testing.assert_allclose(loaded.graph[node][0], Y_UP_FROM_Z_UP, atol=1e-6)
  for node, mesh in zip(objects, scene.meshes):
    transform, name = loaded.graph[node]
    viewer = trimesh.transform_points(loaded.geometry[name].vertices, transform)
    np.testing.assert_allclose(viewer[:, 1].max(), mesh.bounds[1, 2], atol=1e-5)
    np.testing.assert_allclose(viewer[:, 2].min(), -mesh.bounds[1, 1], atol=1e-5)


def test_one_frustum_per_view_apex_at_centre_axis_to_target(tmp_path):
  scene = _scene()
  loaded = trimesh.load(scene_glb(tmp_path / "scene.glb", scene, VIEWS, y_up=False))
  for planner, views in VIEWS.items():
    nodes = _nodes(loaded, f"frustum/{planner}/")
    assert [node.rsplit("view", 1)[1] for node in nodes] == [f"{v:03d}" for v in views]
    for node, view in zip(nodes, views):
      distance = np.linalg.norm(scene.target - scene.positions[view])
      _check_frustum(_frustum(loaded, node), _camera(scene, view),
                     FRUSTUM_DEPTH_FRACTION * distance, target=scene.target)
  assert _nodes(loaded, "path/") == ["path/matisse"]
  # glTF stores the polyline as segments (GL_LINES): c0 c1, c1 c2, ...
  segments = np.asarray(loaded.geometry["path/matisse"].vertices).reshape(-1, 2, 3)
  centers = scene.positions[VIEWS["matisse"]]
  np.testing.assert_allclose(segments[:, 0], centers[:-1], atol=1e-5)
  np.testing.assert_allclose(segments[:, 1], centers[1:], atol=1e-5)
  for node in loaded.graph.nodes_geometry:
    np.testing.assert_allclose(loaded.graph[node][0], np.eye(4), atol=1e-7)


def test_frusta_follow_any_camera_not_only_look_at(tmp_path):
  scene = _scene()
  angle = 0.7  # roll about the optical axis, and an off-centre principal point
  roll = np.array([[np.cos(angle), -np.sin(angle), 0, 0], [np.sin(angle), np.cos(angle), 0, 0],
                   [0, 0, 1, 0], [0, 0, 0, 1]])
  poses = np.asarray(scene.cameras.world_from_camera, np.float64) @ roll
  intrinsics = np.asarray(scene.cameras.intrinsics, np.float64).copy()
  intrinsics[:, 0, 2] += 5.0
  intrinsics[:, 1, 1] *= 1.5
  cameras = Camera(intrinsics=jnp.asarray(intrinsics, jnp.float32),
                   world_from_camera=jnp.asarray(poses, jnp.float32), width=scene.width,
                   height=scene.height)
  rolled = dataclasses.replace(scene, cameras=cameras)
  loaded = trimesh.load(scene_glb(tmp_path / "s.glb", rolled, {"p": [3]}, frustum_depth=0.2))
  (node,) = _nodes(loaded, "frustum/p/")
  frustum = _frustum(loaded, node)
  _check_frustum(frustum, _camera(rolled, 3), 0.2)
  plain = _frustum(trimesh.load(scene_glb(tmp_path / "t.glb", scene, {"p": [3]},
                                          frustum_depth=0.2)), node)
  assert np.abs(frustum[1:] - plain[1:]).max() > 1e-2


def test_refined_positions_get_frusta_looking_at_the_target(tmp_path):
  scene = _scene()
  refined = scene.target + np.array([[0.3, 0.1, 0.4], [-0.2, 0.25, 0.35]])
  loaded = trimesh.load(scene_glb(tmp_path / "s.glb", scene, {"matisse": [0]},
                                  positions={"matisse": refined}, y_up=False))
  nodes = _nodes(loaded, "frustum/matisse/refined_")
  assert len(nodes) == 2 and len(_nodes(loaded, "frustum/matisse/")) == 3
  for node, center in zip(nodes, refined):
    frustum = _frustum(loaded, node)
    np.testing.assert_allclose(frustum[0], center, atol=1e-5)
    axis = frustum[1:].mean(axis=0) - center
    to_target = scene.target - center
    cosine = axis @ to_target / (np.linalg.norm(axis) * np.linalg.norm(to_target))
    assert cosine > 1 - 1e-5
    np.testing.assert_allclose(np.linalg.norm(axis),
                               FRUSTUM_DEPTH_FRACTION * np.linalg.norm(to_target), rtol=1e-4)
  bare = trimesh.load(scene_glb(tmp_path / "b.glb", scene, positions=refined))
  assert len(_nodes(bare, "frustum/refined/")) == 2


def test_without_views_only_the_geometry_is_written(tmp_path):
  loaded = trimesh.load(scene_glb(tmp_path / "s.glb", _scene()))
  assert _nodes(loaded, "frustum/") == [] and len(_nodes(loaded, "object/")) == 2


@pytest.mark.parametrize("kwargs, argument", [
    (dict(views_by_planner={"m": [6]}), "views_by_planner"),
    (dict(views_by_planner={"m": [0.5]}), "views_by_planner"),
    (dict(views_by_planner=[0, 1]), "views_by_planner"),
    (dict(positions=np.zeros((2, 2))), "positions"),
    (dict(positions=np.full((1, 3), np.nan)), "positions"),
    (dict(frustum_depth=-1.0), "frustum_depth"),
    (dict(frustum_depth=float("inf")), "frustum_depth"),
])
def test_bad_inputs_raise_naming_the_argument_and_write_nothing(kwargs, argument, tmp_path):
  with pytest.raises(ValueError, match=argument):
    scene_glb(tmp_path / "out" / "scene.glb", _scene(), **kwargs)
  assert not (tmp_path / "out").exists()


def test_bad_path_or_scene_is_refused(tmp_path):
  with pytest.raises(ValueError, match="path"):
    scene_glb(tmp_path / "scene.gltf", _scene())
  with pytest.raises(ValueError, match="scene"):
    scene_glb(tmp_path / "scene.glb", object())
  assert list(tmp_path.iterdir()) == []
