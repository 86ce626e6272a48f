"""Scenes: the three settings' candidates and validity, tabletop layouts (no
overlap, resting on the table, seeded), the room (walls, furniture), the
development set, and bad inputs."""

import functools

import numpy as np
import pytest
import trimesh

from matisse_jax.sim import scene as scene_lib
from matisse_jax.sim.scene import (TABLETOP_DEV_SPECS, YCB_V_OBJECTS, object_scene, room_scene,
                                   tabletop_dev_scenes, tabletop_scene)

SMALL = dict(width=32, height=24, grid_size=16, token_grid=4)


@functools.lru_cache(maxsize=None)
def _dev_scenes():
  return tabletop_dev_scenes(count=8, **SMALL)


@functools.lru_cache(maxsize=None)
def _room(seed):
  return room_scene("006_mustard_bottle", seed=seed, **SMALL)


def _looks_at(scene):
  forward = np.asarray(scene.cameras.forward, np.float64)
  direction = scene.target - scene.positions
  norm = np.linalg.norm(direction, axis=1)
  ok = norm > 1e-6
  cosine = np.sum(forward[ok] * direction[ok], axis=1) / norm[ok]
  return np.allclose(cosine, 1.0, atol=1e-5)


def test_object_scene_is_the_cube_grid_around_the_object():
  scene = object_scene("006_mustard_bottle", width=32, height=32, grid_size=16, token_grid=4)
  assert scene.setting == "object" and scene.metric == "euclidean" and scene.ell == 0.5
  assert scene.num_candidates == 27 and scene.num_objects == 1
  # The centre of the grid lies inside the object; the other 26 are clear.
  assert not scene.valid[13] and scene.valid.sum() == 26
  np.testing.assert_allclose(scene.positions[13], scene.target, atol=1e-6)
  np.testing.assert_allclose(np.ptp(scene.positions, axis=0), [1.0, 1.0, 1.0], atol=1e-6)
  assert _looks_at(scene)
  assert (scene.width, scene.height) == (32, 32)
  assert scene.static_boxes.shape == (0, 2, 3) and scene.bounds is None
  # An estimated centre moves the grid and where it looks, not the object's cube.
  shift = np.array([0.03, -0.02, 0.01], np.float32)
  moved = object_scene("006_mustard_bottle", width=32, height=32, grid_size=16, token_grid=4,
                       target=scene.target + shift)
  np.testing.assert_allclose(moved.positions, scene.positions + shift, atol=1e-6)
  np.testing.assert_allclose(moved.target, scene.target + shift, atol=1e-6)
  assert _looks_at(moved)
  np.testing.assert_array_equal(moved.objects[0].token_centers, scene.objects[0].token_centers)
  with pytest.raises(ValueError, match="target"):
    object_scene("006_mustard_bottle", width=32, height=32, target=(0.0, np.nan, 0.0))


def test_object_scene_accepts_paths_and_meshes(tmp_path):
  box = trimesh.creation.box(extents=(0.1, 0.15, 0.2))
  path = tmp_path / "box.stl"
  box.export(str(path))
  by_path = object_scene(str(path), **SMALL)
  by_mesh = object_scene(box, **SMALL)
  assert by_path.object_names == (str(path),) and by_mesh.object_names == ("mesh",)
  np.testing.assert_allclose(by_path.meshes[0].bounds, by_mesh.meshes[0].bounds, atol=1e-6)
  np.testing.assert_array_equal(by_path.objects[0].occupancy, by_mesh.objects[0].occupancy)


def test_tabletop_objects_do_not_overlap_and_rest_on_the_table():
  for scene, (names, seed) in zip(_dev_scenes(), TABLETOP_DEV_SPECS):
    assert scene.object_names == names and scene.seed == seed
    table_lo, table_hi = scene.static_boxes[0]
    assert table_hi[2] == 0.0
    squares = []
    for mesh, obj in zip(scene.meshes, scene.objects):
      lo, hi = mesh.bounds
      np.testing.assert_allclose(lo[2], 0.0, atol=1e-9)  # resting on the table top
      assert np.all(lo[:2] > table_lo[:2]) and np.all(hi[:2] < table_hi[:2])
      # The canonical cube stands on the table and holds the whole mesh.
      cube_lo = np.asarray(obj.center) - obj.edge / 2
      np.testing.assert_allclose(cube_lo[2], 0.0, atol=1e-6)
      assert np.all(lo >= cube_lo - 1e-6) and np.all(hi <= cube_lo + obj.edge + 1e-6)
      squares.append((cube_lo[:2], cube_lo[:2] + obj.edge))
    for i in range(len(squares)):
      for j in range(i):
        apart = np.any(squares[i][0] >= squares[j][1]) or np.any(squares[j][0] >= squares[i][1])
        assert apart, f"cubes {i} and {j} of scene {seed} overlap"
    # The meshes themselves never intersect: their cubes are disjoint.


def test_tabletop_cameras_lie_on_the_cap_and_look_at_the_scene_centre():
  scene = _dev_scenes()[3]
  offset = scene.positions - scene.target
  radius = np.linalg.norm(offset, axis=1)
  np.testing.assert_allclose(radius, radius[0], rtol=1e-5)
  polar = np.degrees(np.arccos(offset[:, 2] / radius))
  assert polar.max() <= 30.0 + 1e-4
  assert _looks_at(scene)
  assert scene.metric == "angular"
  np.testing.assert_allclose(scene.ell, np.deg2rad(30.0))
  centre = (np.min([m.bounds[0] for m in scene.meshes], 0)
            + np.max([m.bounds[1] for m in scene.meshes], 0)) / 2
  np.testing.assert_allclose(scene.target, centre, atol=1e-6)


def test_tabletop_layout_is_seeded():
  names = ("004_sugar_box", "025_mug", "061_foam_brick")
  a = tabletop_scene(names, seed=5, count=4, **SMALL)
  b = tabletop_scene(names, seed=5, count=4, **SMALL)
  c = tabletop_scene(names, seed=6, count=4, **SMALL)
  for x, y in zip(a.meshes, b.meshes):
    np.testing.assert_array_equal(x.vertices, y.vertices)
  assert not all(np.allclose(x.bounds, y.bounds) for x, y in zip(a.meshes, c.meshes))


def test_tabletop_defaults_follow_the_paper():
  scene = tabletop_scene(("061_foam_brick",), seed=0, grid_size=16, token_grid=4)
  assert scene.num_candidates == 30 and (scene.width, scene.height) == (640, 480)


def test_room_positions_inside_walls_or_furniture_are_invalid():
  for seed in (0, 1):
    scene = _room(seed)
    assert scene.num_candidates == 512 and scene.setting == "room"
    lo, hi = scene.bounds
    np.testing.assert_allclose(hi - lo, scene_lib.ROOM_SIZE)
    positions = scene.positions.astype(np.float64)
    inside_room = np.all((positions > lo) & (positions < hi), axis=1)
    distance = scene_lib._box_distance(positions, scene.static_boxes)
    in_box = np.any(distance == 0, axis=1)
    furniture = scene.static_boxes[6:]
    in_furniture = np.any(scene_lib._box_distance(positions, furniture) == 0, axis=1)
    assert in_furniture.any() and (~inside_room).any()
    assert not np.any(scene.valid & (in_box | ~inside_room))
    assert not np.any(scene.valid & (distance.min(axis=1) < scene.min_distance))
    assert np.all(np.all((positions[scene.valid] >= lo + scene.min_distance)
                         & (positions[scene.valid] <= hi - scene.min_distance), axis=1))
    assert 50 < scene.valid.sum() < 200
    assert _looks_at(scene)


def test_room_object_rests_on_the_table():
  scene = _room(0)
  table_lo, table_hi = scene.static_boxes[6]
  lo, hi = scene.meshes[0].bounds
  np.testing.assert_allclose(lo[2], table_hi[2], atol=1e-9)
  assert np.all(lo[:2] >= table_lo[:2]) and np.all(hi[:2] <= table_hi[:2])
  np.testing.assert_allclose(scene.target, scene.objects[0].center, atol=1e-6)
  # Furniture stands on the floor inside the room, clear of the table.
  for box in scene.static_boxes[7:]:
    assert box[0, 2] == 0.0 and np.all(box[0, :2] >= scene.bounds[0, :2])
    assert np.all(box[1, :2] <= scene.bounds[1, :2])


def test_static_geometry_renders_with_ids_after_the_objects():
  scene = _room(0)
  view = int(np.flatnonzero(scene.valid)[0])
  obs = scene.render(view)
  ids = np.unique(obs.object_id)
  assert ids.min() >= 0 and ids.max() < scene.num_objects + len(scene.static_boxes)
  assert len(scene.static_meshes) == len(scene.static_boxes)


def test_development_specs():
  assert len(TABLETOP_DEV_SPECS) == 12
  counts = [len(names) for names, _ in TABLETOP_DEV_SPECS]
  assert min(counts) == 3 and max(counts) == 6
  used = {name for names, _ in TABLETOP_DEV_SPECS for name in names}
  assert used == set(YCB_V_OBJECTS) and len(YCB_V_OBJECTS) == 21
  assert len({seed for _, seed in TABLETOP_DEV_SPECS}) == 12
  with pytest.raises(ValueError, match="seed"):
    tabletop_dev_scenes(seed=1)


def test_scene_builders_reject_bad_inputs():
  with pytest.raises(ValueError, match="names must be a sequence"):
    tabletop_scene("006_mustard_bottle", seed=0)
  with pytest.raises(ValueError, match="at least one object"):
    tabletop_scene([], seed=0)
  with pytest.raises(ValueError, match="no mesh file or YCB object"):
    tabletop_scene(["999_nothing"], seed=0, **SMALL)
  with pytest.raises(ValueError, match="seed must be"):
    tabletop_scene(["025_mug"], seed=-1, **SMALL)
  with pytest.raises(ValueError, match="seed must be a Python int"):
    room_scene("025_mug", seed=1.5, **SMALL)
  with pytest.raises(ValueError, match="multiple of token_grid"):
    object_scene("025_mug", grid_size=20, token_grid=8)
  with pytest.raises(ValueError, match="mesh must be"):
    object_scene(3.0)
  with pytest.raises(ValueError, match="min_distance"):
    object_scene("025_mug", min_distance=-1.0, **SMALL)
  scene = object_scene("025_mug", **SMALL)
  with pytest.raises(ValueError, match="view must be <"):
    scene.camera(27)
