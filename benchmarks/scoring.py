"""Candidate scoring: token visibility + information gain, JAX vs torch, and its accuracy.

Timing: one object (006_mustard_bottle, Q = 16^3 = 4096 tokens), cameras on
the Cartesian grid of the 1 m cube around it looking at its centre (N = 27
and N = 512), 256x256 images, 60 degree field of view. The JAX figures are
the default calls a new user writes, with NumPy arrays closed over (the
default compaction drops the interior tokens at trace time):

* ``jax.jit(jax.vmap(lambda cam: visible_tokens(cam, centers, occupied,
  token_size=...)))(cameras)``;
* ``jax.jit(lambda cams: scene_gains(cams, centers[None], occupied[None],
  U[None], active, token_size=...))(cameras)``.

Compile time is reported apart from the steady state. The baseline is the
same algorithm (sampled ray z-buffer) in vectorized torch
(``benchmarks/_torch_scoring.py``), timed in the same run, on the same
exposed tokens; its agreement with the JAX visibility is reported.

Accuracy: per-view F1 of the default call's visibility against the exact
rendering (one ray per pixel centre, Embree, ``benchmarks/_exact_render.py``,
validated here against ``tests/reference/visibility.exact_visible_tokens``)
on four sets: ``object`` (the 30 development meshes, valid positions of the
3x3x3 grid), ``tabletop`` (the 12 development scenes, valid cap positions,
the table as an occluder box), ``room`` (the room development scenes, valid
positions of the 8x8x8 grid, furniture/table/walls as occluder boxes) and
``primitives`` (a sphere and boxes seen from random directions). Then a
trade-off table of F1 and time for several (buffer_size, splats).

Also runs the evidence-memory benchmark (``benchmarks.memory``).
``docs/benchmarks.md`` explains every figure.

Run: ``python -m benchmarks.scoring [--quick] [--skip-f1] [--skip-memory]``.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import time
from pathlib import Path

import jax
import numpy as np

from benchmarks import memory as memory_benchmark
from benchmarks._common import report, time_compile, time_steady, write_results
from benchmarks._exact_render import ExactRenderer, TokenGroup
from tests.reference.visibility import exact_visible_tokens, f1_score
from matisse_jax import (cameras_looking_at, cube_grid_positions, evidential_uncertainty,
                         pinhole_intrinsics, scene_gains, visible_tokens, visible_tokens_batched)
from matisse_jax import visibility as visibility_lib
from matisse_jax.visibility import lattice_exposed
from matisse_jax.sim.voxelize import load_mesh, voxelize

WIDTH = HEIGHT = 256
FOV_DEG = 60.0
TIMING_OBJECT = "006_mustard_bottle"
TARGET_US = {27: 100.0, 512: 50.0}  # the targets, us per candidate
TARGET_TORCH_RATIO = 2.0
# (buffer_size, splats, slivers) of the single-object trade-off.
TRADE_OFF = ((64, 2, False), (64, 3, False), (64, 4, False), (96, 4, False), (128, 6, False),
             (64, 3, True), (64, 4, True))
F1_MEAN_FLAG, F1_MIN_FLAG = 0.97, 0.90


# --------------------------------------------------------------------------- timing


def default_options(points, occupied, token_size) -> dict:
  """The (buffer_size, splats) the library's default call resolves to for these tokens."""
  # The default splats follow the compacted token count.
  _, bound = visibility_lib.default_compaction(points, occupied, token_size, None)
  splats = visibility_lib.resolve_splats(None, bound or np.shape(points)[0])
  return dict(buffer_size=visibility_lib.DEFAULT_BUFFER_SIZE, splats=int(splats))


def _torch_options(options: dict) -> dict:
  """``options`` plus the kernel's cell rounding."""
  return dict(options, cell_steps=int(visibility_lib.CELL_STEPS))


def _interleaved(functions: dict, rounds: int, repeats: int, setup: dict | None = None) -> dict:
  """Seconds per call of each function: the best over ``rounds`` of the median of ``repeats``.

  The functions take turns round by round, so a burst of load on the shared
  machine hits all of them alike and the best round of each is kept.
  ``setup[name]``, when given, runs before each of that function's rounds.
  """
  best = {name: np.inf for name in functions}
  for _ in range(rounds):
    for name, fn in functions.items():
      if setup and name in setup:
        setup[name]()
      best[name] = min(best[name], time_steady(fn, repeats=repeats, warmup=1))
  return best


def load_average() -> float:
  try:
    return round(os.getloadavg()[0], 2)
  except OSError:  # pragma: no cover - not on every platform
    return float("nan")


def _timing(per_axis: int, *, rounds: int, repeats: int) -> list[dict]:
  obj = voxelize(load_mesh(TIMING_OBJECT))
  intrinsics = pinhole_intrinsics(WIDTH, HEIGHT, fov_x_deg=FOV_DEG)
  positions = cube_grid_positions(center=obj.center, size=1.0, per_axis=per_axis)
  cameras = cameras_looking_at(positions, obj.center, intrinsics=intrinsics, width=WIDTH,
                               height=HEIGHT)
  num_cameras = per_axis ** 3
  centers, occupied, token_size = obj.token_centers, obj.occupied_tokens, obj.token_size
  exposed = lattice_exposed(centers, occupied, token_size)
  # Uncertainty after one view: evidence 1 on the tokens the first camera sees exactly.
  seen = exact_visible_tokens(np.asarray(intrinsics), np.asarray(cameras.world_from_camera[0]),
                              WIDTH, HEIGHT, centers, occupied, token_size)
  uncertainty = np.asarray(evidential_uncertainty(seen.astype(np.float32), 1.0))
  active = np.ones(1, bool)
  options = default_options(centers, occupied, token_size)
  common = dict(N=num_cameras, Q=occupied.size, occupied=int(occupied.sum()),
                exposed=int(exposed.sum()), image=f"{WIDTH}x{HEIGHT}", object=TIMING_OBJECT,
                **options)

  # The default calls, as a new user writes them (NumPy arrays closed over).
  visibility = jax.jit(jax.vmap(lambda cam: visible_tokens(cam, centers, occupied,
                                                           token_size=token_size)))
  gains = jax.jit(lambda cams: scene_gains(cams, centers[None], occupied[None],
                                           uncertainty[None], active, token_size=token_size))
  compile_visibility = time_compile(visibility, cameras)
  visible_jax = np.asarray(visibility(cameras))
  functions = dict(jax_visibility=lambda: visibility(cameras))
  try:
    compile_gains = time_compile(gains, cameras)
    gains_jax = np.asarray(gains(cameras))
    functions["jax_gains"] = lambda: gains(cameras)
  except Exception as error:  # pylint: disable=broad-except
    # Reported, not hidden: the default call itself failed in the library.
    gains_error = f"{type(error).__name__}: {str(error).splitlines()[0]}"
    print(f"scoring.jax.scene_gains: the default call FAILED: {gains_error}")
    gains_jax = None

  torch = None
  try:
    import torch  # pylint: disable=import-outside-toplevel,redefined-outer-name
    from benchmarks._torch_scoring import sampled_visible_torch  # pylint: disable=import-outside-toplevel
  except ImportError:
    pass
  if torch is not None:
    k_t = torch.from_numpy(np.array(cameras.intrinsics))
    poses_t = torch.from_numpy(np.array(cameras.world_from_camera))
    centers_t = torch.from_numpy(np.array(centers))
    exposed_t = torch.from_numpy(exposed.copy())
    occupied_t = torch.from_numpy(occupied.copy())
    weight_t = torch.from_numpy(uncertainty.copy()) / max(int(occupied.sum()), 1)

    def torch_visibility():
      return sampled_visible_torch(k_t, poses_t, WIDTH, HEIGHT, centers_t, exposed_t,
                                   float(token_size), **_torch_options(options))

    def torch_gains():
      visible = torch_visibility()
      return (visible & occupied_t).float() @ weight_t

    # Timed with torch's default intra-op threads and with one thread: on a
    # loaded shared machine spinning OpenMP threads can make the default
    # several times slower, so the baseline is the faster of the two.
    default_threads = torch.get_num_threads()
    thread_counts = sorted({default_threads, 1}, reverse=True)
    setup = {}
    for threads in thread_counts:
      functions[f"torch_visibility_{threads}"] = torch_visibility
      functions[f"torch_gains_{threads}"] = torch_gains
      for kind in ("visibility", "gains"):
        setup[f"torch_{kind}_{threads}"] = lambda n=threads: torch.set_num_threads(n)
  load_before = load_average()
  seconds = _interleaved(functions, rounds, repeats, setup if torch is not None else None)
  common["load_avg"] = [load_before, load_average()]
  if torch is not None:
    torch.set_num_threads(default_threads)
    per_threads = {}
    for kind in ("visibility", "gains"):
      times = {n: seconds[f"torch_{kind}_{n}"] for n in thread_counts}
      best_threads = min(times, key=times.get)
      seconds[f"torch_{kind}"] = times[best_threads]
      per_threads[kind] = ({f"us_threads{n}": round(t / num_cameras * 1e6, 1)
                            for n, t in times.items()} | dict(threads=best_threads))

  records = [
      report("scoring.jax.visible_tokens.compile", compile_visibility, "s", **common),
      report("scoring.jax.visible_tokens.per_candidate",
             seconds["jax_visibility"] / num_cameras * 1e6, "us",
             total_ms=round(seconds["jax_visibility"] * 1e3, 3),
             target_us=TARGET_US[num_cameras],
             met=bool(seconds["jax_visibility"] / num_cameras * 1e6 <= TARGET_US[num_cameras]),
             **common),
  ]
  if gains_jax is not None:
    records += [
        report("scoring.jax.scene_gains.compile", compile_gains, "s", **common),
        report("scoring.jax.scene_gains.per_candidate",
               seconds["jax_gains"] / num_cameras * 1e6, "us",
               total_ms=round(seconds["jax_gains"] * 1e3, 3), **common),
    ]
  else:
    records.append(dict(name="scoring.jax.scene_gains.error", value=gains_error, unit="",
                        **common))
  if torch is not None:
    visible_torch = torch_visibility().numpy()
    gains_torch = torch_gains().numpy()
    records += [
        report("scoring.torch.visible_tokens.per_candidate",
               seconds["torch_visibility"] / num_cameras * 1e6, "us",
               total_ms=round(seconds["torch_visibility"] * 1e3, 3),
               **per_threads["visibility"], **common),
        report("scoring.torch.scene_gains.per_candidate",
               seconds["torch_gains"] / num_cameras * 1e6, "us",
               total_ms=round(seconds["torch_gains"] * 1e3, 3), **per_threads["gains"],
               **common),
        report("scoring.ratio.torch_over_jax.visible_tokens",
               seconds["torch_visibility"] / seconds["jax_visibility"], "x",
               target=TARGET_TORCH_RATIO,
               met=bool(seconds["torch_visibility"] / seconds["jax_visibility"]
                        >= TARGET_TORCH_RATIO), **common),
        report("scoring.agreement.torch_vs_jax", float(np.mean(visible_torch == visible_jax)),
               "fraction", differing=int(np.count_nonzero(visible_torch != visible_jax)),
               **common),
    ]
    if gains_jax is not None:
      records += [
          report("scoring.ratio.torch_over_jax.scene_gains",
                 seconds["torch_gains"] / seconds["jax_gains"], "x",
                 max_gain_diff=float(np.max(np.abs(gains_torch - gains_jax))), **common),
      ]
  return records


def tradeoff_timing(per_axis: int, settings, *, rounds: int, repeats: int) -> dict:
  """Seconds per candidate of the default visibility call per (buffer_size, splats, slivers)."""
  obj = voxelize(load_mesh(TIMING_OBJECT))
  intrinsics = pinhole_intrinsics(WIDTH, HEIGHT, fov_x_deg=FOV_DEG)
  positions = cube_grid_positions(center=obj.center, size=1.0, per_axis=per_axis)
  cameras = cameras_looking_at(positions, obj.center, intrinsics=intrinsics, width=WIDTH,
                               height=HEIGHT)
  centers, occupied, token_size = obj.token_centers, obj.occupied_tokens, obj.token_size
  functions = {}
  for buffer_size, splats, slivers in settings:
    fn = jax.jit(jax.vmap(lambda cam, b=buffer_size, s=splats, f=slivers: visible_tokens(
        cam, centers, occupied, token_size=token_size, buffer_size=b, splats=s, slivers=f)))
    fn(cameras).block_until_ready()
    functions[(buffer_size, splats, slivers)] = lambda fn=fn: fn(cameras)
  seconds = _interleaved(functions, rounds, repeats)
  return {key: value / per_axis ** 3 for key, value in seconds.items()}


def scene_timing(view_set, settings, *, rounds: int, repeats: int) -> dict:
  """Per (buffer_size, splats, per_object, slivers): (seconds per candidate, compile seconds)
  of the jitted default call on one scene with all its candidates (arrays closed over)."""
  functions, compile_s = {}, {}
  cameras = view_set.cameras
  for buffer_size, splats, per_object, slivers in settings:
    ids = view_set.object_ids if per_object else None
    fn = jax.jit(lambda cams, b=buffer_size, s=splats, ids=ids, f=slivers: visible_tokens_batched(
        cams, view_set.points, view_set.occupied, token_size=view_set.token_size,
        occluder_boxes=view_set.boxes, object_ids=ids, buffer_size=b, splats=s, slivers=f))
    key = (buffer_size, splats, per_object, slivers)
    compile_s[key] = time_compile(fn, cameras)
    functions[key] = lambda fn=fn: fn(cameras)
  seconds = _interleaved(functions, rounds, repeats)
  count = cameras.world_from_camera.shape[0]
  return {key: (value / count, compile_s[key]) for key, value in seconds.items()}


# The trade-off on the tabletops: (buffer_size, splats, per_object, slivers).
SCENE_TRADE_OFF = ((64, 3, False, False), (64, 3, True, False), (64, 4, True, False),
                   (64, 5, True, False), (64, 6, True, False), (64, 3, True, True),
                   (64, 4, True, True))


# --------------------------------------------------------------------------- F1 sets


class ViewSet:
  """The views of one scene: its tokens, occluder boxes, cameras and exact visibility.

  Attributes:
    label: scene name.
    points, occupied, token_size: the tokens of all objects together ([P, 3],
      [P], scalar or [P]).
    boxes: [K, 2, 3] occluder boxes or ``None``.
    cameras: the batched cameras the prediction runs on (all candidates).
    views: indices of the scored (valid) cameras.
    exact: [len(views), P] bool exact visibility.
  """

  def __init__(self, label, groups, boxes, cameras, views, scene=None):
    self.label = label
    self.scene = scene
    self.points = np.concatenate([g.points for g in groups]).astype(np.float32)
    self.object_ids = np.repeat(np.arange(len(groups)), [g.points.shape[0] for g in groups])
    self.occupied = np.concatenate([g.occupied for g in groups])
    sizes = [g.token_size for g in groups]
    self.token_size = (np.float32(sizes[0]) if len(set(sizes)) == 1 else np.concatenate(
        [np.full(g.points.shape[0], g.token_size, np.float32) for g in groups]))
    self.boxes = None if boxes is None or len(boxes) == 0 else np.asarray(boxes, np.float32)
    self.cameras = cameras
    self.views = np.asarray(views, np.int64)
    self.renderer = ExactRenderer(groups, self.boxes)
    k = np.asarray(cameras.intrinsics)
    poses = np.asarray(cameras.world_from_camera)
    self.exact = np.stack([self.renderer.visible(k[i], poses[i], cameras.width, cameras.height)
                           for i in self.views]) if len(self.views) else np.zeros(
                               (0, self.points.shape[0]), bool)

  def predict(self, buffer_size=None, splats=None, per_object=True, slivers=False) -> np.ndarray:
    """[len(views), P] the library's batched call (default options unless given).

    ``per_object``: one buffer per object (``object_ids``, what
    :func:`~matisse_jax.scene_gains` and the planner use); ``False``: all
    objects in one buffer (the kernel before, the flat call's default).
    ``slivers``: the face-centre rays of the kernel's sliver pass.
    It runs on all the scene's candidates and the valid rows are kept (each
    row depends on its own camera only), so that scenes of one shape share
    one compiled kernel.
    """
    options = {} if buffer_size is None else dict(buffer_size=buffer_size)
    if splats is not None:
      options["splats"] = splats
    ids = self.object_ids if per_object and self.object_ids.max() > 0 else None
    visible = visible_tokens_batched(self.cameras, self.points, self.occupied,
                                     token_size=self.token_size, occluder_boxes=self.boxes,
                                     object_ids=ids, slivers=slivers, **options)
    return np.asarray(visible)[self.views]


def _scene_views(label, scene) -> ViewSet:
  groups = [TokenGroup(o.token_centers, o.occupied_tokens, o.token_size) for o in scene.objects]
  return ViewSet(label, groups, scene.static_boxes, scene.cameras, np.flatnonzero(scene.valid),
                 scene)


def _object_set(names):
  from matisse_jax.sim.scene import object_scene  # pylint: disable=import-outside-toplevel
  return [_scene_views(name, object_scene(name)) for name in names]


def tabletop_set(count):
  from matisse_jax.sim.scene import TABLETOP_DEV_SPECS, tabletop_scene  # pylint: disable=import-outside-toplevel
  return [_scene_views(f"tabletop{seed}:" + "+".join(names), tabletop_scene(names, seed=seed))
          for names, seed in TABLETOP_DEV_SPECS[:count]]


def _room_set(count, stride):
  from matisse_jax.app.evaluation import ROOM_DEV_SCENES  # pylint: disable=import-outside-toplevel
  from matisse_jax.sim.scene import room_scene  # pylint: disable=import-outside-toplevel
  sets = []
  for name, seed in ROOM_DEV_SCENES[:count]:
    scene = room_scene(name, seed=seed)
    groups = [TokenGroup(o.token_centers, o.occupied_tokens, o.token_size)
              for o in scene.objects]
    views = np.flatnonzero(scene.valid)[::stride]
    sets.append(ViewSet(f"room{seed}:{name}", groups, scene.static_boxes, scene.cameras, views,
                        scene))
  return sets


def _robot_set(count, stride):
  from matisse_jax.sim.robot import robot_scene  # pylint: disable=import-outside-toplevel
  sets = []
  for seed in range(count):
    scene = robot_scene(seed=seed).scene
    groups = [TokenGroup(o.token_centers, o.occupied_tokens, o.token_size)
              for o in scene.objects]
    views = np.flatnonzero(scene.valid)[::stride]
    sets.append(ViewSet(f"robot{seed}", groups, scene.static_boxes, scene.cameras, views, scene))
  return sets


REQUIRED_DIRECTIONS = ((1.0, 0.0, 0.0), (0.3, 0.8, 0.5), (-0.5, -0.5, 0.7))


def _primitive_grids():
  """Solid voxelized primitives on 16^3 tokens of 6.25 cm in the 1 m cube at the origin."""
  edge, count = 1.0, 16
  size = edge / count
  axis = -edge / 2 + (np.arange(count) + 0.5) * size
  grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
  rotation = _rotation((0.3, 0.2, 1.0), np.deg2rad(35.0))
  return {
      "sphere_r0.4": (grid, np.linalg.norm(grid, axis=1) <= 0.4, size),
      "box_0.6x0.4x0.3": (grid, np.all(np.abs(grid) <= (0.3, 0.2, 0.15), axis=1), size),
      "box_rotated": (grid, np.all(np.abs(grid @ rotation) <= (0.35, 0.2, 0.12), axis=1), size),
  }


def _rotation(axis, angle):
  axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
  cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
  return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def _primitive_set(num_directions, seed=0):
  rng = np.random.default_rng(seed)
  random = rng.normal(size=(max(num_directions - len(REQUIRED_DIRECTIONS), 0), 3))
  directions = np.concatenate([np.asarray(REQUIRED_DIRECTIONS), random])
  directions /= np.linalg.norm(directions, axis=1, keepdims=True)
  intrinsics = pinhole_intrinsics(WIDTH, HEIGHT, fov_x_deg=FOV_DEG)
  cameras = cameras_looking_at(np.float32(1.5) * directions.astype(np.float32),
                               np.zeros(3, np.float32), intrinsics=intrinsics, width=WIDTH,
                               height=HEIGHT)
  return [ViewSet(name, [TokenGroup(points, occupied, size)], None, cameras,
                  np.arange(len(directions)))
          for name, (points, occupied, size) in _primitive_grids().items()]


def _validate_renderer(view_sets, per_set: int) -> dict:
  """The Embree exact rendering against the NumPy exact reference on a few views."""
  views = differing = tokens = 0
  worst = []
  for view_set in view_sets:
    k = np.asarray(view_set.cameras.intrinsics)
    poses = np.asarray(view_set.cameras.world_from_camera)
    for row in range(min(per_set, len(view_set.views))):
      i = view_set.views[row]
      exact = exact_visible_tokens(k[i], poses[i], view_set.cameras.width,
                                   view_set.cameras.height, view_set.points, view_set.occupied,
                                   view_set.token_size, occluder_boxes=view_set.boxes)
      diff = int(np.count_nonzero(exact != view_set.exact[row]))
      views += 1
      differing += diff
      tokens += int(exact.sum())
      if diff:
        worst.append((view_set.label, int(i), diff))
  return dict(views=views, visible_tokens=tokens, differing=differing, differing_views=worst)


def _f1_rows(view_sets, predictions):
  """Per-view F1 and the views' identities; views where both are empty are set apart."""
  rows = []
  for view_set, predicted in zip(view_sets, predictions):
    for row, view in enumerate(view_set.views):
      p, t = predicted[row], view_set.exact[row]
      rows.append(dict(scene=view_set.label, camera=int(view), f1=float(f1_score(p, t)),
                       truth=int(t.sum()), predicted=int(p.sum()),
                       false_positive=int(np.count_nonzero(p & ~t)),
                       false_negative=int(np.count_nonzero(~p & t))))
  return rows


def _f1_summary(rows) -> dict:
  scored = [r for r in rows if r["truth"] or r["predicted"]]
  f1 = np.array([r["f1"] for r in scored]) if scored else np.ones(1)
  tp = sum(r["predicted"] - r["false_positive"] for r in scored)
  fp = sum(r["false_positive"] for r in scored)
  fn = sum(r["false_negative"] for r in scored)
  return dict(mean=float(f1.mean()), min=float(f1.min()), p5=float(np.percentile(f1, 5)),
              p50=float(np.percentile(f1, 50)), views=len(scored),
              empty_views=len(rows) - len(scored),
              pooled=float(2 * tp / max(2 * tp + fp + fn, 1)))


def _fmt(summary) -> dict:
  return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in summary.items()}


def _torch_agreement(sets) -> list[dict]:
  """The torch baseline against the JAX default call on the first scene of each set
  (occluder boxes and per-token sizes included)."""
  try:
    import torch  # pylint: disable=import-outside-toplevel
    from benchmarks._torch_scoring import sampled_visible_torch  # pylint: disable=import-outside-toplevel
  except ImportError:
    return []
  records = []
  for name, view_sets in sets.items():
    view_set = view_sets[0]
    options = default_options(view_set.points, view_set.occupied, view_set.token_size)
    exposed = lattice_exposed(view_set.points, view_set.occupied, view_set.token_size)
    size = view_set.token_size
    size = torch.from_numpy(np.array(size)) if np.ndim(size) else float(size)
    boxes = None if view_set.boxes is None else torch.from_numpy(view_set.boxes.copy())
    cameras = view_set.cameras
    visible_torch = sampled_visible_torch(
        torch.from_numpy(np.array(cameras.intrinsics)),
        torch.from_numpy(np.array(cameras.world_from_camera)), cameras.width, cameras.height,
        torch.from_numpy(view_set.points.copy()), torch.from_numpy(exposed), size,
        occluder_boxes=boxes, **_torch_options(options)).numpy()
    visible_jax = np.asarray(visible_tokens_batched(
        cameras, view_set.points, view_set.occupied, token_size=view_set.token_size,
        occluder_boxes=view_set.boxes))
    records.append(report(f"scoring.agreement.torch_vs_jax.{name}",
                          float(np.mean(visible_torch == visible_jax)), "fraction",
                          differing=int(np.count_nonzero(visible_torch != visible_jax)),
                          scene=view_set.label, N=int(visible_jax.shape[0]),
                          P=int(visible_jax.shape[1]),
                          boxes=0 if view_set.boxes is None else len(view_set.boxes), **options))
  return records


# --------------------------------------------------------------------------- regret


REGRET_FIELDS = 20  # uncertainty fields per scene and kind
REGRET_WITHIN = 0.01


def _token_weights(view_set, uncertainty) -> np.ndarray:
  """[P] each token's share of the object-balanced scene gain (``scoring.token_weights``)."""
  weight = np.zeros(view_set.points.shape[0])
  counted = [o for o in range(view_set.object_ids.max() + 1)
             if view_set.occupied[view_set.object_ids == o].any()]
  for o in counted:
    mine = (view_set.object_ids == o) & view_set.occupied
    weight[mine] = uncertainty[mine] / (mine.sum() * len(counted))
  return weight


def _evidence_pool(view_set, count, rng):
  """``(views, [count, P] evidence)``: the planner's geometric evidence of random valid views."""
  from matisse_jax.sim import live  # pylint: disable=import-outside-toplevel
  from matisse_jax.sim.precompute import surface_samples  # pylint: disable=import-outside-toplevel
  scene = view_set.scene
  views = rng.choice(view_set.views, size=min(count, len(view_set.views)), replace=False)
  samples = surface_samples(scene, num_samples=64)
  geometry = live.cube_geometry(scene)
  evidence = np.stack([np.asarray(live.render_observation(scene, scene.camera(int(v)), samples,
                                               geometry=geometry).evidence).reshape(-1)
                       for v in views])
  return views, evidence


def _uncertainty_fields(view_set, rng) -> dict:
  """Per kind, [F, P] uncertainty fields: i.i.d. uniform, and the planner's evidential
  uncertainty ``1 / (1 + E / alpha)`` (alpha = 1) after 1 and 2 random views."""
  num_points = view_set.points.shape[0]
  fields = {"iid": rng.uniform(1e-3, 1.0, (REGRET_FIELDS, num_points))}
  if view_set.scene is not None and len(view_set.views) > 2:
    _, evidence = _evidence_pool(view_set, REGRET_FIELDS, rng)
    pool = len(evidence)
    fields["evidential_1"] = 1.0 / (1.0 + evidence)
    pairs = [rng.choice(pool, size=2, replace=False) for _ in range(REGRET_FIELDS)]
    fields["evidential_2"] = np.stack([1.0 / (1.0 + evidence[a] + evidence[b]) for a, b in pairs])
  return fields


def _regret_rows(view_sets, predictions: dict, rng) -> list[dict]:
  """Per scene, kind, field and kernel: the exact gain lost by the kernel's best candidate."""
  rows = []
  for index, view_set in enumerate(view_sets):
    exact = view_set.exact.astype(np.float64)
    for kind, fields in _uncertainty_fields(view_set, rng).items():
      for field, uncertainty in enumerate(fields):
        weight = _token_weights(view_set, uncertainty)
        exact_gain = exact @ weight
        best = float(exact_gain.max())
        for kernel, predicted in predictions.items():
          gain = predicted[index].astype(np.float64) @ weight
          lost = (best - float(exact_gain[int(np.argmax(gain))])) / best if best > 0 else 0.0
          rows.append(dict(scene=view_set.label, kind=kind, field=field, kernel=kernel,
                           regret=lost))
  return rows


def _regret_summary(rows) -> dict:
  regret = np.array([r["regret"] for r in rows])
  return dict(mean=float(regret.mean()), worst=float(regret.max()),
              within_1pct=float(np.mean(regret <= REGRET_WITHIN)), trials=len(regret))


def _f1_benchmark(args) -> list[dict]:
  quick = args.quick
  from matisse_jax.sim.scene import SINGLE_OBJECT_DEV_SET  # pylint: disable=import-outside-toplevel
  names = SINGLE_OBJECT_DEV_SET[:3] if quick else SINGLE_OBJECT_DEV_SET
  room_stride = args.room_stride
  start = time.perf_counter()
  builders = {
      "object": lambda: _object_set(names),
      "tabletop": lambda: tabletop_set(2 if quick else 12),
      "room": lambda: _room_set(1 if quick else 4, room_stride),
      "robot": lambda: _robot_set(1 if quick else 2, max(room_stride, 4 if quick else 2)),
      "primitives": lambda: _primitive_set(20 if quick else 48),
  }
  chosen = args.sets.split(",") if args.sets else list(builders)
  sets = {name: builders[name]() for name in chosen}
  build_s = time.perf_counter() - start
  records = [report("scoring.f1.build_and_exact_render", build_s, "s",
                    views={name: int(sum(len(s.views) for s in view_sets))
                           for name, view_sets in sets.items()},
                    room_stride=room_stride)]
  if room_stride > 1:
    print(f"note: room set reduced to every {room_stride}th valid position")

  # The robot scenes are left out: the NumPy rendering of their many tokens takes minutes.
  check = _validate_renderer([s for name, view_sets in sets.items() if name != "robot"
                              for s in view_sets[:1]],
                             per_set=1 if quick else 3)
  records.append(report("scoring.exact_render.agreement_vs_numpy",
                        1.0 - check["differing"] / max(check["visible_tokens"], 1), "fraction",
                        **check))

  summaries, before_summaries, sliver_summaries, regrets = {}, {}, {}, {}
  rng = np.random.default_rng(0)
  for name, view_sets in sets.items():
    start = time.perf_counter()
    predictions = [s.predict() for s in view_sets]
    predict_s = time.perf_counter() - start
    rows = _f1_rows(view_sets, predictions)
    summary = _f1_summary(rows)
    summaries[name] = summary
    if name in ("tabletop", "room", "robot"):
      # The kernel before (all objects in one buffer), in the same run.
      before = [s.predict(per_object=False) for s in view_sets]
      before_summaries[name] = _f1_summary(_f1_rows(view_sets, before))
      records.append(report(f"scoring.f1.{name}.one_buffer", before_summaries[name]["mean"],
                            "F1", **_fmt(before_summaries[name])))
    else:
      before = predictions
    # The sliver pass (slivers=True, not the default), in the same run.
    with_slivers = [s.predict(slivers=True) for s in view_sets]
    sliver_summaries[name] = _f1_summary(_f1_rows(view_sets, with_slivers))
    records.append(report(f"scoring.f1.{name}.slivers", sliver_summaries[name]["mean"], "F1",
                          **_fmt(sliver_summaries[name])))
    if name != "primitives":
      start = time.perf_counter()
      regret_rows = _regret_rows(view_sets, dict(per_object=predictions, one_buffer=before,
                                                 slivers=with_slivers), rng)
      regret_s = time.perf_counter() - start
      for kernel in ("per_object", "one_buffer", "slivers"):
        for kind in sorted({r["kind"] for r in regret_rows}):
          chosen = [r for r in regret_rows if r["kernel"] == kernel and r["kind"] == kind]
          regret = _regret_summary(chosen)
          regrets[(name, kernel, kind)] = regret
          records.append(report(f"scoring.regret.{name}.{kernel}.{kind}", regret["mean"],
                                "fraction", **_fmt(regret), scenes=len(view_sets),
                                fields_per_scene=REGRET_FIELDS, seconds=round(regret_s, 1)))
    worst = sorted(rows, key=lambda r: r["f1"])[:5]
    splats = [default_options(s.points, s.occupied, s.token_size)["splats"] for s in view_sets]
    values, counts = np.unique(splats, return_counts=True)
    record = report(f"scoring.f1.{name}", summary["mean"], "F1",
                    buffer_size=visibility_lib.DEFAULT_BUFFER_SIZE,
                    splats_per_scene={int(v): int(c) for v, c in zip(values, counts)},
                    **_fmt(summary), predict_s=round(predict_s, 1))
    record["worst"] = worst
    records.append(record)
    if summary["mean"] < F1_MEAN_FLAG or summary["min"] < F1_MIN_FLAG:
      print(f"  below mean {F1_MEAN_FLAG} / min {F1_MIN_FLAG}: worst views of {name}:")
      for r in worst:
        print(f"    {r['scene']} camera={r['camera']} F1={r['f1']:.3f} truth={r['truth']} "
              f"predicted={r['predicted']} FP={r['false_positive']} FN={r['false_negative']}")
    if name == "primitives":
      # The directions the issue names (the first ones of every primitive's cameras).
      for view_set, predicted in zip(view_sets, predictions):
        records.append(report(
            f"scoring.f1.primitives.{view_set.label}.required_directions",
            float(np.mean([f1_score(predicted[i], view_set.exact[i])
                           for i in range(len(REQUIRED_DIRECTIONS))])), "F1",
            **{str(d): round(f1_score(predicted[i], view_set.exact[i]), 4)
               for i, d in enumerate(REQUIRED_DIRECTIONS)}))
      # With one-pixel cells the kernel is the exact rendering (up to ties):
      # this checks the kernel and the Embree reference against each other.
      fine = _f1_summary(_f1_rows(view_sets, [s.predict(256, 20) for s in view_sets]))
      records.append(report("scoring.f1.primitives.one_pixel_cells", fine["mean"], "F1",
                            buffer_size=256, splats=20, **_fmt(fine)))

  records += _torch_agreement(sets)
  if args.sets:  # the trade-offs need every set and the timing machine time
    return records

  # Trade-off: F1 on the object and tabletop sets against time (mustard, N = 512).
  start = time.perf_counter()
  times = tradeoff_timing(8, TRADE_OFF, rounds=2 if quick else 3, repeats=3 if quick else 10)
  print(f"(trade-off timing took {time.perf_counter() - start:.0f} s)")
  for buffer_size, splats, slivers in TRADE_OFF:
    extra = {}
    for name in ("object", "tabletop", "primitives"):
      summary = _f1_summary(_f1_rows(sets[name], [s.predict(buffer_size, splats, slivers=slivers)
                                                  for s in sets[name]]))
      extra[f"{name}_mean"] = round(summary["mean"], 4)
      extra[f"{name}_min"] = round(summary["min"], 4)
    suffix = "_slivers" if slivers else ""
    records.append(report(f"scoring.tradeoff.b{buffer_size}_s{splats}{suffix}",
                          times[(buffer_size, splats, slivers)] * 1e6, "us",
                          buffer_size=buffer_size, splats=splats, slivers=slivers, N=512,
                          object=TIMING_OBJECT, **extra))

  # Trade-off on the tabletops: F1 and regret against us per tabletop candidate (jitted).
  start = time.perf_counter()
  table_times = scene_timing(sets["tabletop"][0], SCENE_TRADE_OFF, rounds=2 if quick else 3,
                              repeats=3 if quick else 5)
  print(f"(tabletop timing took {time.perf_counter() - start:.0f} s)")
  for buffer_size, splats, per_object, slivers in SCENE_TRADE_OFF:
    predictions = [s.predict(buffer_size, splats, per_object, slivers) for s in sets["tabletop"]]
    summary = _f1_summary(_f1_rows(sets["tabletop"], predictions))
    regret = _regret_summary(_regret_rows(sets["tabletop"], dict(k=predictions),
                                          np.random.default_rng(1)))
    per_candidate, compile_s = table_times[(buffer_size, splats, per_object, slivers)]
    kind = "per_object" if per_object else "one_buffer"
    suffix = "_slivers" if slivers else ""
    records.append(report(
        f"scoring.tradeoff.tabletop.{kind}.b{buffer_size}_s{splats}{suffix}",
        per_candidate * 1e6, "us", buffer_size=buffer_size, splats=splats,
        per_object=per_object, slivers=slivers,
        scene=sets["tabletop"][0].label, N=int(sets["tabletop"][0].cameras.world_from_camera
                                                 .shape[0]),
        compile_s=round(compile_s, 2), f1_mean=round(summary["mean"], 4),
        f1_min=round(summary["min"], 4), regret_mean=round(regret["mean"], 4),
        regret_worst=round(regret["worst"], 4), within_1pct=round(regret["within_1pct"], 3),
        load_avg=load_average()))

  print("\nF1 against the exact rendering (per view; views where both are empty left out)")
  print(f"{'set':<11}{'mean':>8}{'min':>8}{'p5':>8}{'p50':>8}{'pooled':>8}{'views':>7}"
        f"{'empty':>7}")
  for name, s in summaries.items():
    print(f"{name:<11}{s['mean']:>8.4f}{s['min']:>8.4f}{s['p5']:>8.4f}{s['p50']:>8.4f}"
          f"{s['pooled']:>8.4f}{s['views']:>7}{s['empty_views']:>7}")
  print("\nbefore (one buffer for all objects), same run")
  for name, s in before_summaries.items():
    print(f"{name:<11}{s['mean']:>8.4f}{s['min']:>8.4f}{s['p5']:>8.4f}{s['p50']:>8.4f}"
          f"{s['pooled']:>8.4f}{s['views']:>7}{s['empty_views']:>7}")
  print("\nwith the sliver pass (slivers=True), same run")
  for name, s in sliver_summaries.items():
    print(f"{name:<11}{s['mean']:>8.4f}{s['min']:>8.4f}{s['p5']:>8.4f}{s['p50']:>8.4f}"
          f"{s['pooled']:>8.4f}{s['views']:>7}{s['empty_views']:>7}")
  print("\nregret of the kernel's best candidate (mean / worst / share within 1%)")
  for (name, kernel, kind), r in regrets.items():
    print(f"{name:<10}{kernel:<12}{kind:<14}{r['mean']:>8.4f}{r['worst']:>8.4f}"
          f"{r['within_1pct']:>8.3f}{r['trials']:>6}")
  print("\ntrade-off (F1 mean/min; us per candidate, mustard N=512)")
  print(f"{'(R, S, slivers)':<22}{'object':>16}{'tabletop':>16}{'primitives':>16}{'us/cand':>10}")
  for record in records:
    if record["name"].startswith("scoring.tradeoff.b"):
      print(f"{str((record['buffer_size'], record['splats'], record['slivers'])):<22}"
            f"{record['object_mean']:>8.4f}/{record['object_min']:<7.4f}"
            f"{record['tabletop_mean']:>8.4f}/{record['tabletop_min']:<7.4f}"
            f"{record['primitives_mean']:>8.4f}/{record['primitives_min']:<7.4f}"
            f"{record['value']:>10.1f}")
  print("\ntabletop trade-off (F1 mean/min, regret mean/worst/within 1%; us per tabletop "
        "candidate, jitted)")
  for record in records:
    if record["name"].startswith("scoring.tradeoff.tabletop."):
      print(f"{record['name'][26:]:<32}{record['f1_mean']:>8.4f}/{record['f1_min']:<7.4f}"
            f"{record['regret_mean']:>8.4f}/{record['regret_worst']:.4f}/"
            f"{record['within_1pct']:<6.3f}{record['value']:>10.1f}")
  print()
  return records


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--quick", action="store_true",
                      help="a subset (3 meshes, 2 tabletop scenes, 1 room, 20 directions), "
                           "few timing repeats: checks that it runs")
  parser.add_argument("--skip-f1", action="store_true", help="timings only")
  parser.add_argument("--skip-memory", action="store_true")
  parser.add_argument("--sets", default="",
                      help="comma-separated F1/regret sets only (object, tabletop, room, robot, "
                           "primitives): no timings, no trade-offs; writes "
                           "scoring_sets_<names>.json")
  parser.add_argument("--room-stride", type=int, default=1,
                      help="score every k-th valid room position (default: all)")
  args = parser.parse_args(argv)
  print(f"backend: {jax.default_backend()} ({jax.devices()[0]})")
  # The kernel's source fingerprint: these figures belong to this version of it.
  kernel = hashlib.sha1(Path(visibility_lib.__file__).read_bytes()).hexdigest()[:12]
  print(f"matisse_jax/visibility.py sha1 {kernel}")
  rounds, repeats = (1, 3) if args.quick else (3, 10)
  records = []
  if not args.sets:
    records += _timing(3, rounds=rounds, repeats=repeats * 3)
    records += _timing(8, rounds=rounds, repeats=repeats)
  if not args.skip_f1:
    records += _f1_benchmark(args)
  if not args.skip_memory and not args.sets:
    records += memory_benchmark.measure()
  name = "scoring_quick" if args.quick else "scoring"
  if args.sets:
    name = "scoring_sets_" + args.sets.replace(",", "_") + ("_quick" if args.quick else "")
  write_results(name, records, visibility_sha1=kernel,
                note="timings: default calls on 006_mustard_bottle; F1: against the exact "
                     "rendering of the occupied token cubes (and occluder boxes)")


if __name__ == "__main__":
  main()
