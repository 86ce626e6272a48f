"""Active view planning with a torch generator in the loop.

Each step runs the generator in torch on all views acquired so far, moves its
outputs to JAX through DLPack (:func:`bridges.to_jax`), and plans in JAX with
``matisse_jax``:

```
acquired views --render_view--> images [V, 3, H, W]   (torch)
  -> generator(ViewBatch)   evidence [V, Q] (or attention logits), features
                            [V, Q, C], occupancy logits [G, G, G]
  -> to_jax (zero-copy)      (evidence from logits in JAX or torch)
  -> the public planning step (matisse_jax.planning), one compiled call:
     observe_views (the memory rebuilt from the V views' evidence rows, the
     reconstruction = logits > 0, termination by update_active's stability
     rule), then select_view: the planner's gains (Matisse's: scene_gains
     of U over the visible tokens), x exploration when it explores, its
     search (greedy, receding horizon, random) over the valid candidates
     not yet acquired, and every candidate's gains, exploration and scores
  -> stop when stable or V == budget; else render the choice, repeat
```

What is and is not modelled, plainly:

* The gain is the planner's first-order view gain (Matisse's ``scene_gains``:
  the sum of U over the occupied tokens a candidate sees, by the token depth
  buffer, over the number of occupied tokens); no evidence is predicted for
  unseen candidates, and the generator is not run on candidates before
  choosing.
* The memory is rebuilt from scratch at every step, because mass-relative
  evidence is relative across views: an earlier view's evidence changes
  when a view is added, and ``memory_update`` keeps the max per frame.
* The generator runs on all acquired views at every step (as multi-view
  conditioning does), so its cost grows with V.
* The scoring step is one compiled JAX function of fixed shapes (padded
  acquired poses), so it compiles once per run shape.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import torch

import matisse_jax as mj
from matisse_jax import checks
from matisse_jax import deprecation
from matisse_jax import planning
from matisse_jax.attention_evidence import mass_relative_evidence_jax
from bridges.dlpack import to_jax, to_torch
from bridges.evidence import mass_relative_evidence
from bridges.protocol import (GeneratorOutput, RenderedView, SparseStructureGenerator,
                              ViewBatch, as_rendered_view, check_generator_output)

EVIDENCE_BACKENDS = ("jax", "torch")


@dataclasses.dataclass(frozen=True)
class PlanStep:
  """One planning step (one generator call).

  Attributes:
    views: the candidate indices given to the generator, in acquisition order.
    choice: the next candidate chosen, or -1 when the run stopped here.
    scores: [N] one-step scores ``gain * exploration`` (NaN when not scored).
    gains: [N] object-balanced view gains (NaN when not scored).
    exploration: [N] exploration factors (NaN when not scored).
    occupancy_change: Delta against the previous step's occupancy (None at
      the first step).
    stable: whether the occupancy was stable (``Delta < tau_occ``).
    occupancy: [G, G, G] bool the generator's decoded occupancy after
      ``views`` (the reconstruction at this step).
    timings: seconds spent in ``render`` (this step's new view),
      ``generator`` (the torch call), ``transfer`` (DLPack conversions of
      inputs and outputs, and the logits-to-evidence reduction when the
      generator returns logits), and ``plan`` (the compiled planning step:
      ``observe_views``, which rebuilds the memory and tests termination,
      and ``select_view``; the uncertainty and token occupancy reported).
    copies: how many of this step's transfers copied instead of sharing.
  """

  views: tuple[int, ...]
  choice: int
  scores: np.ndarray  # [N]
  gains: np.ndarray  # [N]
  exploration: np.ndarray  # [N]
  occupancy_change: float | None
  stable: bool
  occupancy: np.ndarray  # [G, G, G]
  timings: dict
  copies: int


@dataclasses.dataclass(frozen=True)
class PlanResult:
  """The outcome of :func:`plan_with_generator`.

  Attributes:
    selected: candidate indices in acquisition order (the first included).
    stop_reason: ``"budget"``, ``"stable"`` or ``"no_candidates"``.
    steps: one :class:`PlanStep` per generator call.
    memory: the final :class:`matisse_jax.EvidenceMemory` [Q, D].
    evidence: [V, Q] float32 final per-view evidence (rows in ``selected``
      order).
    uncertainty: [Q] float32 final evidential uncertainty.
    occupancy: [G, G, G] bool final decoded occupancy.
    token_occupancy: [Q] bool final token occupancy.
    fused_features: [Q, C] evidence-weighted fusion of the final features.
  """

  selected: tuple[int, ...]
  stop_reason: str
  steps: tuple[PlanStep, ...]
  memory: mj.EvidenceMemory
  evidence: jax.Array  # [V, Q]
  uncertainty: jax.Array  # [Q]
  occupancy: jax.Array  # [G, G, G]
  token_occupancy: jax.Array  # [Q]
  fused_features: jax.Array  # [Q, C]


def world_token_centers(*, cube_center, cube_edge: float, token_grid: int) -> jax.Array:
  """[T^3, 3] float32 token centres of a canonical cube in world coordinates.

  Tokens are flattened in C order of ``[x, y, z]`` (like
  ``matisse_jax.sim.voxelize``).

  Args:
    cube_center: [3] centre of the object's canonical cube.
    cube_edge: edge length of the cube (> 0).
    token_grid: T, tokens per axis.
  """
  steps = (jnp.arange(token_grid, dtype=jnp.float32) + 0.5) / token_grid - 0.5
  grid = jnp.stack(jnp.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3)
  return jnp.asarray(cube_center, jnp.float32) + jnp.float32(cube_edge) * grid


def pool_occupancy(occupancy: jax.Array, token_grid: int) -> jax.Array:
  """Token occupancy [T^3] of a grid [G, G, G]: a token is occupied when any cell is."""
  size = occupancy.shape[0]
  pool = size // token_grid
  blocks = occupancy.reshape(token_grid, pool, token_grid, pool, token_grid, pool)
  return jnp.any(blocks, axis=(1, 3, 5)).reshape(-1)


@functools.partial(jax.jit, static_argnames=("planner", "visibility"))
def _step(state: mj.PlannerState, scene: mj.PlanningScene, config: mj.PlannerConfig, view,
          evidence, occupancy, key, *, planner: str, visibility):
  """One step of the public planning step: the view's outputs observed, then the choice.

  ``observe_views`` rebuilds the object's memory from the evidence rows [1, B, Q] of
  every view so far and replaces its reconstruction (termination included), then
  ``select_view`` gives the next view with every candidate's gains, exploration and
  scores; ``visibility``: the depth buffer's static options (Matisse's gain only).
  """
  state = planning.observe_views(state, view, evidence, occupancy,
                                 pose=scene.positions[jnp.maximum(view, 0)],
                                 tau_occ=config.tau_occ,
                                 freezable=planning.seen_objects(state, scene, view),
                                 scene=scene)
  choice = planning.select_view(state, scene, config, key, planner=planner,
                                max_occupied=scene.num_objects * scene.num_tokens,
                                visibility=visibility)
  return state, choice


def _loose_config(config, budget, memory_depth, loose) -> mj.PlannerConfig:
  """The PlannerConfig of the call; the loose float arguments are deprecated."""
  given = {name: value for name, value in loose.items() if value is not None}
  if config is not None:
    checks.check_type("config", config, mj.PlannerConfig)
    if given or budget is not None or memory_depth is not None:
      raise ValueError("pass either config or the deprecated loose arguments "
                       f"({', '.join(sorted(given))}), not both")
    return config
  if given:
    deprecation.warn(f"plan_with_generator({', '.join(sorted(given))}=...)",
                     "pass config=matisse_jax.planner_config(...)", stacklevel=3)
  options = dict(budget=5 if budget is None else budget,
                 memory_depth=5 if memory_depth is None else memory_depth)
  return mj.planner_config(**given, **options)


def _as_tensor(item):
  if item is None or isinstance(item, torch.Tensor):
    return item
  if isinstance(item, jax.Array):
    return to_torch(item, on_copy="allow")
  return torch.from_numpy(np.array(item))


def _as_view(value, index: int) -> RenderedView:
  """A checked :class:`RenderedView` of torch tensors from what render_view returned."""
  if isinstance(value, tuple):
    if len(value) != 2:
      raise ValueError(f"render_view({index}) must return an image, (image, mask) or a "
                       "RenderedView")
    value = RenderedView(image=value[0], mask=value[1])
  elif as_rendered_view(value) is not None:
    value = as_rendered_view(value)
  else:
    value = RenderedView(image=value)
  image, mask, depth, known, intrinsics = (
      _as_tensor(getattr(value, name)) for name in ("image", "mask", "depth", "known",
                                                    "intrinsics"))
  if image.dim() != 3 or image.shape[0] != 3:
    raise ValueError(f"render_view({index}) must give an image of shape [3, H, W], got "
                     f"{tuple(image.shape)}")
  for name, item in (("mask", mask), ("depth", depth), ("known", known)):
    if item is not None and tuple(item.shape) != tuple(image.shape[1:]):
      raise ValueError(f"render_view({index}) {name} must have shape "
                       f"{tuple(image.shape[1:])}, got {tuple(item.shape)}")
  if intrinsics is not None and tuple(intrinsics.shape) != (3, 3):
    raise ValueError(f"render_view({index}) intrinsics must have shape (3, 3), got "
                     f"{tuple(intrinsics.shape)}")
  return RenderedView(
      image=image.to(torch.float32), mask=None if mask is None else mask.to(torch.bool),
      depth=None if depth is None else depth.to(torch.float32),
      known=None if known is None else known.to(torch.bool),
      intrinsics=None if intrinsics is None else intrinsics.to(torch.float32))


def _generator_device(generator) -> torch.device:
  if isinstance(generator, torch.nn.Module):
    for parameter in generator.parameters():
      return parameter.device
  return torch.device("cpu")


def plan_with_generator(generator: SparseStructureGenerator,
                        render_view: Callable[[int], object], cameras: mj.Camera, *,
                        cube_center, cube_edge: float, config: mj.PlannerConfig | None = None,
                        first: int = 0, valid=None, metric: str = "euclidean", center=None,
                        evidence_backend: str = "jax", on_copy: str = "warn",
                        device: torch.device | None = None, visibility: dict | None = None,
                        occluder_boxes=None, planner: str = "matisse-g", key=None,
                        scene: mj.PlanningScene | None = None, budget: int | None = None,
                        memory_depth: int | None = None, alpha=None, lam=None, ell=None,
                        tau_occ=None) -> PlanResult:
  """Plans views of one object with a torch generator, step by step.

  See the module docstring for the loop and what it does and does not model.

  Args:
    generator: a :class:`bridges.SparseStructureGenerator` (torch).
    render_view: ``render_view(index)`` gives candidate ``index``'s image
      [3, H, W] float in [0, 1] (torch, NumPy or JAX), or ``(image, mask)``
      with a [H, W] bool mask, or a :class:`bridges.RenderedView` (image,
      mask, canonical depth, known mask, crop intrinsics: what
      :class:`bridges.LearnedGenerator` reads). Called once per acquired view.
    cameras: a :class:`matisse_jax.Camera` of batch shape [N], the candidates
      (world coordinates).
    cube_center: [3] centre of the object's canonical cube (world).
    cube_edge: edge length of the canonical cube (> 0); poses are mapped to
      the canonical frame, where the cube is ``[-0.5, 0.5]^3``.
    config: a scalar :class:`matisse_jax.PlannerConfig` (``alpha``, ``lam``,
      ``ell``, ``tau_occ``, ``memory_depth``, ``budget``: the most views to
      acquire, the first included); default ``planner_config()``.
    first: index of the first view.
    valid: optional [N] bool, which candidates may be chosen (default all).
    metric: ``"euclidean"`` or ``"angular"`` pose distance.
    center: [3] scene centre for ``"angular"``.
    evidence_backend: where evidence is computed when the generator returns
      attention logits: ``"jax"`` (after a zero-copy transfer of the logits)
      or ``"torch"``.
    on_copy: the :func:`bridges.to_jax` policy for the generator's outputs.
    device: torch device for the generator's inputs (default: the device of
      the generator's first parameter, or the CPU).
    visibility: optional options of the token depth buffer
      (``buffer_size``, ``splats``; Matisse's gain only).
    occluder_boxes: optional [K, 2, 3] (min, max) corners of static boxes
      (world; table top, walls, furniture) that hide the object's tokens
      behind them in every gain.
    planner: a name of :data:`matisse_jax.PLANNERS` (default
      ``"matisse-g"``); its gain, exploration and search pick every view.
    key: a PRNG key, needed by ``"random"``.
    scene: optional :class:`matisse_jax.PlanningScene` (or
      :class:`~matisse_jax.sim.SceneArrays`) of the same candidates and
      object, scored instead of the one built from ``cameras``; the oracle
      needs a SceneArrays (it reads the true surface samples).
    budget, memory_depth, alpha, lam, ell, tau_occ: deprecated loose forms
      of the ``config`` fields (a ``DeprecationWarning``; removed in the next
      release).

  Returns:
    A :class:`PlanResult`.
  """
  if not isinstance(generator, SparseStructureGenerator):
    raise ValueError("generator must be callable and have token_grid and grid_size "
                     "(bridges.SparseStructureGenerator)")
  given_scene = scene
  config, scene, canonical, first, visibility, device = _check_plan_inputs(
      generator, render_view, cameras, cube_center, cube_edge, config, first, valid, metric,
      center, evidence_backend, device, visibility, occluder_boxes, budget, memory_depth,
      dict(alpha=alpha, lam=lam, ell=ell, tau_occ=tau_occ))
  scene, key = _check_planner(planner, key, given_scene, scene, visibility)
  selected, rendered, steps = [first], [], []
  state = mj.init_state(scene, memory_depth=config.memory_depth, budget=config.budget)
  rows = np.zeros((1, config.budget, scene.num_tokens), np.float32)
  render_s = _render(render_view, first, rendered)
  while True:
    timings = dict(render=render_s)
    evidence, features, occupancy, copies = _generate(
        generator, selected, rendered, canonical, scene, device, evidence_backend, on_copy,
        timings)
    start = time.perf_counter()
    rows[0, :len(selected)] = np.asarray(evidence)
    state, choice = _step(state, scene, config, jnp.int32(selected[-1]), jnp.asarray(rows),
                          jnp.reshape(occupancy, (1, -1)), key, planner=planner,
                          visibility=visibility)
    memory = jax.tree_util.tree_map(lambda x: x[0], state.memory)
    uncertainty = mj.evidential_uncertainty(mj.accumulated_evidence(memory), config.alpha)
    token_occupancy = pool_occupancy(occupancy, scene.token_grid)
    jax.block_until_ready((uncertainty, token_occupancy, choice))
    elapsed = time.perf_counter() - start
    has_previous = len(selected) > 1
    change = float(state.deltas[len(selected) - 1, 0]) if has_previous else None
    stable = has_previous and not bool(state.active[0])
    stop = "stable" if stable else "budget" if len(selected) >= config.budget else None
    gains = factor = scores = np.full((scene.num_candidates,), np.nan, np.float32)
    view, timings["plan"] = -1, elapsed
    if stop is None:
      view = int(choice.view)
      gains, factor, scores = (np.asarray(x) for x in (choice.gains, choice.exploration,
                                                       choice.scores))
      if view < 0:
        stop = "no_candidates"
    steps.append(PlanStep(views=tuple(selected), choice=view if stop is None else -1,
                          scores=scores, gains=gains, exploration=factor,
                          occupancy_change=change, stable=bool(stable),
                          occupancy=np.asarray(occupancy), timings=timings, copies=copies))
    if stop is not None:
      break
    selected.append(view)
    render_s = _render(render_view, view, rendered)
  return PlanResult(selected=tuple(selected), stop_reason=stop, steps=tuple(steps),
                    memory=memory, evidence=evidence, uncertainty=uncertainty,
                    occupancy=occupancy, token_occupancy=token_occupancy,
                    fused_features=mj.fuse_features(evidence, features))


class _CanonicalCameras(NamedTuple):
  """The candidates in the generator's canonical frame (torch, on its device)."""

  world_from_camera: torch.Tensor  # [N, 4, 4], the cube is [-0.5, 0.5]^3
  intrinsics: torch.Tensor  # [N, 3, 3]


def _check_plan_inputs(generator, render_view, cameras, cube_center, cube_edge, config, first,
                       valid, metric, center, evidence_backend, device, visibility,
                       occluder_boxes, budget, memory_depth, loose):
  """The checked configuration, the :class:`~matisse_jax.PlanningScene` of the
  candidates, their canonical poses, the first view, the depth-buffer options
  and the generator's device."""
  if not callable(render_view):
    raise ValueError("render_view must be callable")
  if not isinstance(cameras, mj.Camera) or len(cameras.batch_shape) != 1:
    raise ValueError("cameras must be a matisse_jax.Camera with batch shape [N]")
  checks.check_choice("evidence_backend", evidence_backend, EVIDENCE_BACKENDS)
  num_candidates = cameras.batch_shape[0]
  token_grid, grid_size = int(generator.token_grid), int(generator.grid_size)
  if token_grid < 1 or grid_size % token_grid:
    raise ValueError(f"generator.grid_size ({grid_size}) must be a multiple of "
                     f"generator.token_grid ({token_grid})")
  config = _loose_config(config, budget, memory_depth, loose)
  checks.check_choice("metric", metric, mj.scoring.METRICS)
  first = checks.check_static_int("first", first, minimum=0)
  if first >= num_candidates:
    raise ValueError(f"first must index the {num_candidates} candidates, got {first}")
  cube_edge = float(cube_edge)
  if not cube_edge > 0:
    raise ValueError(f"cube_edge must be > 0, got {cube_edge}")
  cube_center = np.asarray(cube_center, np.float32)
  if cube_center.shape != (3,):
    raise ValueError(f"cube_center must have shape (3,), got {cube_center.shape}")
  valid = jnp.ones((num_candidates,), bool) if valid is None else jnp.asarray(valid)
  checks.check_bool("valid", valid)
  checks.check_shape("valid", valid, (num_candidates,))
  device = _generator_device(generator) if device is None else torch.device(device)
  centers = world_token_centers(cube_center=cube_center, cube_edge=cube_edge,
                                token_grid=token_grid)
  scene = mj.PlanningScene(
      positions=cameras.center, cameras=cameras, valid=valid, token_centers=centers[None],
      token_size=jnp.full((1,), cube_edge / token_grid, jnp.float32),
      target=jnp.zeros(3, jnp.float32) if center is None else jnp.asarray(center, jnp.float32),
      metric=metric, grid_size=grid_size, token_grid=token_grid,
      occluder_boxes=mj.visibility.check_occluder_boxes(occluder_boxes))
  # Candidate poses in the generator's canonical frame, once (zero-copy out).
  poses = to_torch(cameras.world_from_camera, on_copy="allow").clone()
  poses[:, :3, 3] = (poses[:, :3, 3] - torch.from_numpy(cube_center)) / cube_edge
  canonical = _CanonicalCameras(poses.to(device),
                                to_torch(cameras.intrinsics, on_copy="allow").to(device))
  return (config, scene, canonical, first, tuple(sorted((visibility or {}).items())), device)


def _generate(generator, selected, rendered, canonical: _CanonicalCameras, scene, device,
              evidence_backend, on_copy, timings):
  """The generator on every view so far and its outputs in JAX.

  Fills ``timings`` (generator, transfer).

  Returns:
    ``(evidence [V, Q], features [V, Q, C], occupancy [G, G, G] bool, copies)``.
  """
  frames = torch.tensor(selected, dtype=torch.int64)
  index = frames.to(device)

  def stacked(name):
    items = [getattr(view, name) for view in rendered]
    return None if items[0] is None else torch.stack(items).to(device)

  intrinsics = stacked("intrinsics")
  views = ViewBatch(
      images=stacked("image"), world_from_camera=canonical.world_from_camera[index],
      intrinsics=canonical.intrinsics[index] if intrinsics is None else intrinsics,
      masks=stacked("mask"), frames=frames, depths=stacked("depth"), known=stacked("known"))
  start = time.perf_counter()
  with torch.no_grad():
    output = generator(views)
  _synchronize(device)
  timings["generator"] = time.perf_counter() - start
  check_generator_output(output, num_views=len(selected), token_grid=scene.token_grid,
                         grid_size=scene.grid_size)

  start = time.perf_counter()
  evidence, features, occupancy_logits, copies = _outputs_to_jax(
      output, evidence_backend=evidence_backend, on_copy=on_copy)
  jax.block_until_ready((evidence, features, occupancy_logits))
  timings["transfer"] = time.perf_counter() - start
  return evidence, features, occupancy_logits > 0, copies


def _check_planner(planner, key, given_scene, built_scene, visibility):
  """The scene to score (the given one, checked against the built one) and the key."""
  checks.check_choice("planner", planner, tuple(mj.PLANNERS))
  entry = mj.PLANNERS[planner]
  if visibility and entry.gains is not planning.evidential_gains:
    raise ValueError(f"visibility options apply to Matisse's gain only, not to {planner!r}")
  if entry.search in planning.RANDOM_SEARCHES and key is None:
    raise ValueError(f"planner {planner!r} needs a key (jax.random.PRNGKey)")
  key = jax.random.PRNGKey(0) if key is None else key
  if given_scene is None:
    if entry.gains is planning.coverage_gains:
      raise ValueError(f"planner {planner!r} reads ground truth: pass scene=SceneArrays")
    return built_scene, key
  if not isinstance(given_scene, mj.PlanningScene):
    raise ValueError("scene must be a matisse_jax.PlanningScene or a SceneArrays")
  if (given_scene.num_candidates != built_scene.num_candidates
      or given_scene.num_objects != 1 or given_scene.token_grid != built_scene.token_grid
      or given_scene.grid_size != built_scene.grid_size):
    raise ValueError("scene must hold the same candidates and one object of the generator's "
                     f"grid sizes; got {given_scene.num_candidates} candidates, "
                     f"{given_scene.num_objects} objects, T={given_scene.token_grid}, "
                     f"G={given_scene.grid_size}")
  if entry.gains is planning.coverage_gains and not isinstance(given_scene, mj.SceneArrays):
    raise ValueError(f"planner {planner!r} reads ground truth: pass scene=SceneArrays")
  return given_scene, key


def _render(render_view, index, rendered) -> float:
  start = time.perf_counter()
  view = _as_view(render_view(index), index)
  if rendered and tuple(view.image.shape) != tuple(rendered[0].image.shape):
    raise ValueError(f"render_view({index}) gave shape {tuple(view.image.shape)}, the first "
                     f"view {tuple(rendered[0].image.shape)}")
  if rendered and any((getattr(view, name) is None) != (getattr(rendered[0], name) is None)
                      for name in ("mask", "depth", "known", "intrinsics")):
    raise ValueError(f"render_view({index}) must give the same fields as the first view")
  rendered.append(view)
  return time.perf_counter() - start


def _synchronize(device: torch.device) -> None:
  if device.type == "cuda":
    torch.cuda.synchronize(device)


def _outputs_to_jax(output: GeneratorOutput, *, evidence_backend: str, on_copy: str):
  """Evidence [V, Q], features [V, Q, C] and occupancy logits [G, G, G] as JAX arrays."""
  copies = 0

  def move(tensor):
    nonlocal copies
    array, report = to_jax(tensor, on_copy=on_copy, dtype_policy="cast", return_report=True)
    copies += int(report.copied)
    return array

  if output.evidence is not None:
    evidence = move(output.evidence)
  elif evidence_backend == "torch":
    evidence = move(mass_relative_evidence(output.attention_logits,
                                           patch_start=output.patch_start,
                                           patch_end=output.patch_end))
  else:
    evidence = mass_relative_evidence_jax(move(output.attention_logits),
                                          patch_start=output.patch_start,
                                          patch_end=output.patch_end)
  features = move(output.token_features)
  occupancy_logits = move(output.occupancy_logits)
  return evidence.astype(jnp.float32), features, occupancy_logits, copies
