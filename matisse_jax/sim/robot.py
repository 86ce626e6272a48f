"""The robot setting: many objects on a few tables in a room, seen from a mobile base.

In the spirit of the paper's real-world demonstration (a mobile robot with a
depth camera reconstructing 11 objects with 19 frames; docs/robot.md):

* geometry: the furnished 6 m x 6 m x 3 m room of the room setting (floor,
  ceiling, walls, ``furniture`` boxes) with ``tables`` tables 0.75 m high;
  the objects, split among the tables in order, rest on them in a seeded
  compact layout (random yaw, cube footprints 2 cm apart, as on a tabletop).
* groups: :func:`matisse_jax.group_objects` of the canonical cubes' centres
  with ``group_radius`` (the paper's 0.5 m); ``inf`` gives one group of all
  objects (grouping off).
* candidates: every group gets its own set, centred on the group, as the
  single-group settings build theirs: rings around the group's centre (its
  objects' mean cube centre) at radii ``r_g + ring_offsets`` (``r_g`` the
  horizontal reach of the group's cubes from the centre) and at the heights
  of the base's camera mast (``heights``, a fixed band), ``per_ring``
  positions a ring, every camera looking at the group's centre. A camera
  outside the room, or within ``min_distance`` of a wall, table, furniture
  box or object token, is invalid, and so is one whose base (a disc of
  ``base_radius`` on the floor below the camera) overlaps the footprint of
  a table or furniture box (a base cannot stand in the furniture).
* Euclidean pose distance, ell = 0.5 m, 640x480 (the D455's depth stream).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from matisse_jax import _checks
from matisse_jax.grouping import DEFAULT_GROUP_RADIUS
from matisse_jax.grouping import group_objects
from matisse_jax.sim import scene as scene_lib

SETTING = "robot"
ROBOT_OBJECTS = (
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
    "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
    "010_potted_meat_can", "011_banana", "025_mug")
"""The robot setting's 11 YCB-V objects (the demonstration's object count)."""
ROBOT_BUDGET = 19
"""The demonstration's frames for its 11 objects."""
TABLE_HEIGHT = 0.75
TABLE_MARGIN = 0.1
"""Table top beyond the objects' footprints on every side (metres)."""


@dataclasses.dataclass(frozen=True, eq=False)
class RobotScene:
  """A robot-setting :class:`~matisse_jax.sim.Scene` and its groups (host side).

  Attributes:
    scene: the :class:`~matisse_jax.sim.Scene` (``setting == "robot"``); its
      candidates are the groups' sets one after the other.
    object_groups: [O] int32 group of every object.
    candidate_groups: [N] int32 the group whose set holds each candidate.
    table_of_object: [O] int32 the table each object rests on.
    group_radius: the grouping radius (metres; ``inf``: grouping off).
  """

  scene: scene_lib.Scene
  object_groups: np.ndarray  # [O]
  candidate_groups: np.ndarray  # [N]
  table_of_object: np.ndarray  # [O]
  group_radius: float

  @property
  def num_groups(self) -> int:
    return int(self.object_groups.max()) + 1


def one_group(robot: RobotScene) -> RobotScene:
  """``robot`` with grouping off but its candidates kept: one group of every object whose
  candidate set is the union of the groups' sets (the control that changes the grouping
  alone, not the candidates)."""
  return dataclasses.replace(robot, object_groups=np.zeros_like(robot.object_groups),
                             candidate_groups=np.zeros_like(robot.candidate_groups),
                             group_radius=float("inf"))


def _table_centers(tables: int, rng: np.random.Generator, distance: float) -> np.ndarray:
  """[tables, 2] table centres on a circle of radius ``distance`` about the room centre."""
  turn = rng.uniform(0.0, 2 * np.pi)
  angles = turn + 2 * np.pi * np.arange(tables) / tables
  jitter = rng.uniform(-0.15, 0.15, size=(tables, 2))
  return distance * np.stack([np.cos(angles), np.sin(angles)], axis=1) + jitter


def _furniture(count, rng, tables, interior):
  """Seeded furniture boxes on the floor, 1 m clear of the tables and 0.4 m of each other."""
  placed, clearance, boxes = [t[:, :2] for t in tables], [1.0] * len(tables), []
  for _ in range(count):
    for _ in range(1000):
      extent = np.array([rng.uniform(0.4, 1.0), rng.uniform(0.4, 1.0)])
      center = rng.uniform(interior[0, :2] + extent / 2, interior[1, :2] - extent / 2)
      lo, hi = center - extent / 2, center + extent / 2
      if all(scene_lib.footprints_clear(lo, hi, [p], gap) for p, gap in zip(placed, clearance)):
        placed.append(np.array([lo, hi]))
        clearance.append(0.4)
        boxes.append([[*lo, 0.0], [*hi, rng.uniform(0.4, 2.0)]])
        break
  return boxes


def base_clear(positions, footprints, base_radius: float) -> np.ndarray:
  """[N] bool: the base below each camera stands clear of every footprint.

  Args:
    positions: [N, 3] camera positions (the base is below, on the floor).
    footprints: [K, 2, 2] floor rectangles ``(lo_xy, hi_xy)`` of the tables and furniture.
    base_radius: the base's radius (metres); a base closer than this to a
      rectangle in the plane overlaps it.
  """
  planar = np.asarray(positions, np.float64)[:, None, :2]  # [N, 1, 2]
  footprints = np.asarray(footprints, np.float64).reshape(-1, 2, 2)
  outside = np.maximum(np.maximum(footprints[None, :, 0] - planar, planar - footprints[None, :, 1]),
                       0.0)  # [N, K, 2]
  return np.all(np.linalg.norm(outside, axis=-1) >= base_radius, axis=1)


def _ring_positions(center, reach, *, ring_offsets, heights, per_ring) -> np.ndarray:
  """[R * H * per_ring, 3] positions on rings about ``center``'s vertical (each ring staggered)."""
  positions = []
  for r, offset in enumerate(ring_offsets):
    angles = 2 * np.pi * (np.arange(per_ring) + 0.5 * (r % 2)) / per_ring
    for z in heights:
      ring = np.stack([center[0] + (reach + offset) * np.cos(angles),
                       center[1] + (reach + offset) * np.sin(angles),
                       np.full(per_ring, z)], axis=1)
      positions.append(ring)
  return np.concatenate(positions)


def robot_scene(names=ROBOT_OBJECTS, *, seed: int = 0, tables: int = 3,
                group_radius: float = DEFAULT_GROUP_RADIUS, furniture: int = 2,
                table_distance: float = 1.5, ring_offsets=(0.5, 1.0), heights=(1.0, 1.4),
                per_ring: int = 8, width: int = 640, height: int = 480,
                fov_x_deg: float = scene_lib.DEFAULT_FOV_X_DEG, grid_size: int = 64,
                token_grid: int = 16, min_distance: float = 0.2, base_radius: float = 0.25,
                ell: float = 0.5) -> RobotScene:
  """The robot setting: objects on ``tables`` tables in a furnished room, candidates per group.

  Args:
    names: YCB object names, mesh paths or ``trimesh.Trimesh`` objects (at
      least ``tables``); table ``k`` holds the ``k``-th of ``tables`` nearly
      equal consecutive runs of them.
    seed: layout seed (also seeds the surface samples).
    tables: number of tables (2 or 3 for the demonstration), on a circle of
      radius ``table_distance`` about the room centre, seeded turn and jitter.
    group_radius: the grouping radius (metres); ``inf`` turns grouping off.
    furniture: furniture boxes besides the tables.
    table_distance: distance of the table centres from the room centre.
    ring_offsets: ring radii beyond each group's horizontal reach (metres).
    heights: camera heights of the mobile base (metres above the floor).
    per_ring: positions per ring and height.
    width: image width.
    height: image height.
    fov_x_deg: horizontal field of view.
    grid_size: cells per axis of the canonical cubes.
    token_grid: tokens per axis.
    min_distance: camera clearance (metres).
    base_radius: the mobile base's radius: its disc on the floor must stay clear of the
      tables' and furniture's footprints (metres).
    ell: exploration length scale (metres).

  Returns:
    A :class:`RobotScene`.
  """
  seed = scene_lib.check_scene_arguments(seed, min_distance, grid_size, token_grid)
  names = scene_lib.check_names(names)
  tables = _checks.check_static_int("tables", tables, minimum=1)
  per_ring = _checks.check_static_int("per_ring", per_ring, minimum=1)
  _checks.check_static_int("furniture", furniture, minimum=0)
  if len(names) < tables:
    raise ValueError(f"{tables} tables need at least {tables} objects, got {len(names)}")
  if not base_radius >= 0:
    raise ValueError(f"base_radius must be >= 0, got {base_radius}")
  if not group_radius > 0:
    raise ValueError(f"group_radius must be > 0, got {group_radius}")
  heights = np.asarray(heights, np.float64)
  ring_offsets = np.asarray(ring_offsets, np.float64)
  if heights.ndim != 1 or not heights.size or not np.all((heights > 0) &
                                                          (heights < scene_lib.ROOM_SIZE[2])):
    raise ValueError(f"heights must lie inside the room (0, {scene_lib.ROOM_SIZE[2]}) m, "
                     f"got {heights.tolist()}")
  if ring_offsets.ndim != 1 or not ring_offsets.size or not np.all(ring_offsets > 0):
    raise ValueError(f"ring_offsets must be positive, got {ring_offsets.tolist()}")
  rng = np.random.default_rng(seed)
  size = np.array(scene_lib.ROOM_SIZE)
  interior = np.array([[-size[0] / 2, -size[1] / 2, 0.0], [size[0] / 2, size[1] / 2, size[2]]])
  boxes = scene_lib.room_boxes(size, scene_lib.WALL_THICKNESS)

  loaded = [scene_lib.as_mesh(name) for name in names]
  runs = np.array_split(np.arange(len(loaded)), tables)
  table_centers = _table_centers(tables, rng, table_distance)
  meshes, table_of_object, table_boxes = [None] * len(loaded), np.zeros(len(loaded), np.int32), []
  for k, (run, center) in enumerate(zip(runs, table_centers)):
    upright = [scene_lib.stand_upright(loaded[i][0], rng.uniform(0.0, 2 * np.pi)) for i in run]
    halves = [scene_lib.cube_edge(m) / 2 for m in upright]
    layout = scene_lib.place_squares(halves, rng, 0.02)
    layout -= (layout.min(axis=0) + layout.max(axis=0)) / 2
    for i, mesh, offset, half in zip(run, upright, layout, halves):
      mesh.apply_translation([center[0] + offset[0], center[1] + offset[1], TABLE_HEIGHT])
      meshes[i], table_of_object[i] = mesh, k
    reach = np.max(np.abs(layout) + np.asarray(halves)[:, None], axis=0) + TABLE_MARGIN
    table_boxes.append(np.array([[*(center - reach), 0.0], [*(center + reach), TABLE_HEIGHT]]))
  furniture_boxes = _furniture(furniture, rng, table_boxes, interior)
  boxes += [t.tolist() for t in table_boxes] + furniture_boxes
  footprints = np.array([np.asarray(b)[:, :2] for b in [*table_boxes, *furniture_boxes]])
  objects = tuple(scene_lib.resting_cube(m, TABLE_HEIGHT, grid_size=grid_size,
                                         token_grid=token_grid) for m in meshes)

  cube_centers = np.stack([np.asarray(obj.center, np.float64) for obj in objects])
  object_groups = np.asarray(group_objects(jnp.asarray(cube_centers, jnp.float32),
                                           radius=float(group_radius)), np.int32)
  # The cubes' horizontal corners: an object's reach is that of its cube's footprint.
  signs = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]], np.float64)
  corners = np.stack([obj.center[:2] + 0.5 * obj.edge * signs for obj in objects])  # [O, 4, 2]
  positions, targets, candidate_groups = [], [], []
  for g in range(int(object_groups.max()) + 1):
    members = object_groups == g
    center = cube_centers[members].mean(axis=0)
    reach = float(np.max(np.linalg.norm(corners[members] - center[:2], axis=-1)))
    ring = _ring_positions(center, reach, ring_offsets=ring_offsets, heights=heights,
                           per_ring=per_ring)
    positions.append(ring)
    targets.append(np.broadcast_to(center, ring.shape))
    candidate_groups.append(np.full(len(ring), g, np.int32))
  positions = np.concatenate(positions).astype(np.float32)
  targets = np.concatenate(targets).astype(np.float32)
  static_boxes = np.array(boxes, np.float64)
  valid = (scene_lib.candidate_validity(positions, objects, static_boxes, interior, min_distance)
           & base_clear(positions, footprints, base_radius))
  cameras = scene_lib.cameras_at(positions, targets, width=width, height=height,
                                 fov_x_deg=fov_x_deg)
  scene = scene_lib.Scene(
      setting=SETTING, object_names=tuple(name for _, name in loaded), meshes=tuple(meshes),
      objects=objects, static_boxes=static_boxes, bounds=interior, positions=positions,
      cameras=cameras, valid=valid, target=cube_centers.mean(axis=0).astype(np.float32),
      metric="euclidean", ell=float(ell), min_distance=float(min_distance), seed=seed)
  return RobotScene(scene=scene, object_groups=object_groups,
                    candidate_groups=np.concatenate(candidate_groups),
                    table_of_object=table_of_object, group_radius=float(group_radius))

