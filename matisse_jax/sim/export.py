"""GLB export of a scene and the views the planners chose (host side).

The file holds, as named nodes:

* ``object/<i>_<name>``: the placed object meshes, opaque, one colour each;
* ``static/<k>``: the static boxes (table, walls, furniture), semi-transparent
  grey;
* ``frustum/<planner>/<step>_view<index>``: for every chosen view, a closed
  pyramid from the camera centre to the four image corners at
  ``frustum_depth`` along the optical axis, built from the candidate's
  intrinsics and extrinsics (so it is right for any camera, not only look-at
  ones); semi-transparent, one colour per planner;
* ``frustum/<planner>/refined_<step>``: the same for continuous positions
  that are not candidates (cameras looking at the scene target);
* ``path/<planner>``: a polyline through the camera centres in order.

Geometry is stored in the scene's world frame (metres, z up). glTF viewers
take +y as up, so with ``y_up=True`` (default) every node carries the
rotation :data:`Y_UP_FROM_Z_UP`; ``trimesh.load(path).geometry`` gives the
world coordinates back, ``.dump()`` the viewer's.
"""

from __future__ import annotations

import pathlib
import re
from collections.abc import Mapping

import numpy as np
import trimesh
from trimesh.visual import TextureVisuals
from trimesh.visual.material import PBRMaterial

from matisse_jax import _checks
from matisse_jax.sim.io import atomic_write
from matisse_jax.candidates import cameras_looking_at
from matisse_jax.sim.scene import Scene

FRUSTUM_DEPTH_FRACTION = 0.25
"""Default frustum depth as a fraction of the camera's distance to the target."""

Y_UP_FROM_Z_UP = np.array([[1.0, 0.0, 0.0, 0.0],
                           [0.0, 0.0, 1.0, 0.0],
                           [0.0, -1.0, 0.0, 0.0],
                           [0.0, 0.0, 0.0, 1.0]])
"""[4, 4] rotation taking world z up to glTF's y up: (x, y, z) -> (x, z, -y)."""

_OBJECT_COLORS = ((102, 194, 165), (252, 141, 98), (141, 160, 203), (231, 138, 195),
                  (166, 216, 84), (255, 217, 47), (229, 196, 148), (179, 179, 179))
_PLANNER_COLORS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40),
                   (148, 103, 189), (140, 86, 75), (227, 119, 194), (127, 127, 127),
                   (188, 189, 34), (23, 190, 207))
_STATIC_RGBA = (150, 150, 150, 70)
_FRUSTUM_ALPHA = 110
# Apex 0, then the image corners (0, 0), (W, 0), (W, H), (0, H): four sides
# and the image-plane rectangle, wound outwards.
_FRUSTUM_FACES = np.array([[0, 2, 1], [0, 3, 2], [0, 4, 3], [0, 1, 4], [1, 2, 3], [1, 3, 4]])


def frustum_vertices(intrinsics, world_from_camera, *, width: int, height: int,
                     depth: float) -> np.ndarray:
  """The apex and image-corner points of one camera's viewing pyramid.

  Args:
    intrinsics: [3, 3] pinhole intrinsics (pixels).
    world_from_camera: [4, 4] camera-to-world rigid transform (OpenCV axes).
    width: image width in pixels.
    height: image height in pixels.
    depth: distance of the corners along the optical axis (metres, > 0).

  Returns:
    [5, 3] float64: the camera centre, then the points of pixel corners
    ``(0, 0)``, ``(W, 0)``, ``(W, H)``, ``(0, H)`` at ``depth``.
  """
  intrinsics = np.asarray(intrinsics, np.float64)
  world_from_camera = np.asarray(world_from_camera, np.float64)
  pixels = np.array([[0.0, 0.0, 1.0], [width, 0.0, 1.0], [width, height, 1.0],
                     [0.0, height, 1.0]])
  corners_camera = depth * np.linalg.solve(intrinsics, pixels.T).T
  corners_world = corners_camera @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
  return np.concatenate([world_from_camera[None, :3, 3], corners_world])


def scene_glb(path, scene: Scene, views_by_planner=None, *, positions=None,
              frustum_depth: float | None = None, y_up: bool = True) -> pathlib.Path:
  """Writes the scene, its static geometry and the chosen views' frusta as a GLB.

  Args:
    path: output file, ending in ``.glb``; parents are created; written
      atomically (temporary file, then ``os.replace``).
    scene: the :class:`~matisse_jax.sim.scene.Scene`.
    views_by_planner: optional planner name -> chosen candidate indices in
      acquisition order (1-D ints in ``[0, N)``).
    positions: optional continuous camera centres that are not candidates
      (e.g. refined poses): a [K, 3] array (drawn as planner ``"refined"``)
      or a dict planner name -> [K, 3]; each camera looks at
      ``scene.target`` with the scene's intrinsics.
    frustum_depth: pyramid depth along the optical axis (metres, > 0);
      default :data:`FRUSTUM_DEPTH_FRACTION` of each camera's distance to
      the target.
    y_up: rotate every node by :data:`Y_UP_FROM_Z_UP` for glTF viewers.

  Returns:
    The path written.
  """
  path = pathlib.Path(path)
  if path.suffix.lower() != ".glb":
    raise ValueError(f"path must end with .glb, got {str(path)!r}")
  _checks.check_type("scene", scene, Scene)
  views = _check_views(views_by_planner, scene.num_candidates)
  refined = _check_positions(positions)
  if frustum_depth is not None:
    if (isinstance(frustum_depth, bool) or not isinstance(frustum_depth, (int, float, np.number))
        or not np.isfinite(frustum_depth) or frustum_depth <= 0):
      raise ValueError(f"frustum_depth must be a finite number > 0, got {frustum_depth!r}")
    frustum_depth = float(frustum_depth)
  transform = Y_UP_FROM_Z_UP if y_up else np.eye(4)

  glb = trimesh.Scene()
  for index, (mesh, name) in enumerate(zip(scene.meshes, scene.object_names)):
    color = _OBJECT_COLORS[index % len(_OBJECT_COLORS)] + (255,)
    _add(glb, f"object/{index}_{_slug(name)}", _colored(mesh, color, name=f"object{index}"),
         transform)
  for index, box in enumerate(scene.static_meshes):
    _add(glb, f"static/{index}", _colored(box, _STATIC_RGBA, name="static", blend=True),
         transform)

  fallback_depth = 0.1 * float(np.linalg.norm(np.ptp(_scene_points(scene), axis=0)))
  target = np.asarray(scene.target, np.float64)
  intrinsics = np.asarray(scene.cameras.intrinsics, np.float64)
  world_from_camera = np.asarray(scene.cameras.world_from_camera, np.float64)
  planners = list(dict.fromkeys(list(views) + list(refined)))
  color_of = {planner: _PLANNER_COLORS[i % len(_PLANNER_COLORS)]
              for i, planner in enumerate(planners)}
  for planner, chosen in views.items():
    frusta = [(f"{step:02d}_view{index:03d}", intrinsics[index], world_from_camera[index])
              for step, index in enumerate(chosen, start=1)]
    _add_frusta(glb, planner, frusta, color_of[planner], scene, target, frustum_depth,
                fallback_depth, transform)
  if refined:
    shared_intrinsics = scene.cameras.intrinsics[0]
    for planner, centers in refined.items():
      cameras = cameras_looking_at(centers.astype(np.float32),
                                   np.asarray(scene.target, np.float32),
                                   intrinsics=shared_intrinsics, width=scene.width,
                                   height=scene.height)
      poses = np.asarray(cameras.world_from_camera, np.float64)
      frusta = [(f"refined_{step:02d}", intrinsics[0], pose)
                for step, pose in enumerate(poses, start=1)]
      _add_frusta(glb, planner, frusta, color_of[planner], scene, target, frustum_depth,
                  fallback_depth, transform)

  data = glb.export(file_type="glb")
  return atomic_write(path, lambda stream: stream.write(data))


def _add_frusta(glb, planner, frusta, color, scene, target, frustum_depth, fallback_depth,
                transform) -> None:
  """Adds one pyramid per ``(label, intrinsics, world_from_camera)`` and the path of centres."""
  centers = []
  for label, intrinsics, pose in frusta:
    center = pose[:3, 3]
    depth = frustum_depth
    if depth is None:
      distance = float(np.linalg.norm(target - center))
      depth = FRUSTUM_DEPTH_FRACTION * distance if distance > 1e-6 else fallback_depth
    vertices = frustum_vertices(intrinsics, pose, width=scene.width, height=scene.height,
                                depth=max(depth, 1e-6))
    pyramid = trimesh.Trimesh(vertices=vertices, faces=_FRUSTUM_FACES, process=False)
    _add(glb, f"frustum/{planner}/{label}",
         _colored(pyramid, color + (_FRUSTUM_ALPHA,), name=f"frustum_{planner}", blend=True),
         transform)
    centers.append(center)
  if len(centers) >= 2:
    polyline = trimesh.path.entities.Line(points=np.arange(len(centers)))
    path = trimesh.path.Path3D(entities=[polyline], vertices=np.asarray(centers), process=False)
    _add(glb, f"path/{planner}", path, transform)


def _add(glb: trimesh.Scene, name: str, geometry, transform) -> None:
  glb.add_geometry(geometry, node_name=name, geom_name=name, transform=transform)


def _colored(mesh: trimesh.Trimesh, rgba, *, name: str, blend: bool = False) -> trimesh.Trimesh:
  """A copy of ``mesh`` with one PBR material (alpha-blended when ``blend``)."""
  material = PBRMaterial(name=name, baseColorFactor=list(rgba), metallicFactor=0.0,
                         roughnessFactor=0.8, alphaMode="BLEND" if blend else "OPAQUE",
                         doubleSided=blend)
  return trimesh.Trimesh(vertices=np.asarray(mesh.vertices, np.float64),
                         faces=np.asarray(mesh.faces), process=False,
                         visual=TextureVisuals(material=material))


def _scene_points(scene: Scene) -> np.ndarray:
  points = [np.asarray(mesh.vertices, np.float64) for mesh in scene.meshes]
  points.append(np.asarray(scene.positions, np.float64))
  return np.concatenate(points)


def _slug(name: str) -> str:
  stem = pathlib.Path(name).stem or name
  return re.sub(r"[^A-Za-z0-9_.-]+", "_", stem)


def _check_views(views_by_planner, num_candidates: int) -> dict[str, np.ndarray]:
  if views_by_planner is None:
    return {}
  _checks.check_type("views_by_planner", views_by_planner, Mapping)
  checked = {}
  for planner, views in views_by_planner.items():
    if not isinstance(planner, str) or not planner or "/" in planner:
      raise ValueError(f"views_by_planner keys must be non-empty strings without '/', "
                       f"got {planner!r}")
    array = np.asarray(views)
    if array.size == 0:
      array = np.zeros((0,), np.int64)
    if array.ndim != 1 or not np.issubdtype(array.dtype, np.integer) or array.dtype == np.bool_:
      raise ValueError(f"views_by_planner[{planner!r}] must be a 1-D sequence of ints, "
                       f"got {views!r}")
    if np.any(array < 0) or np.any(array >= num_candidates):
      raise ValueError(f"views_by_planner[{planner!r}] must index [0, {num_candidates}), "
                       f"got {views!r}")
    checked[planner] = array.astype(np.int64)
  return checked


def _check_positions(positions) -> dict[str, np.ndarray]:
  if positions is None:
    return {}
  if not isinstance(positions, Mapping):
    positions = {"refined": positions}
  checked = {}
  for planner, centers in positions.items():
    if not isinstance(planner, str) or not planner or "/" in planner:
      raise ValueError(f"positions keys must be non-empty strings without '/', got {planner!r}")
    try:
      array = np.asarray(centers, np.float64)
    except (TypeError, ValueError) as error:
      raise ValueError(f"positions[{planner!r}] must be a real [K, 3] array") from error
    if array.ndim != 2 or array.shape[1] != 3:
      raise ValueError(f"positions[{planner!r}] must have shape (*, 3), got {array.shape}")
    if not np.all(np.isfinite(array)):
      raise ValueError(f"positions[{planner!r}] must be finite")
    checked[planner] = array
  return checked
