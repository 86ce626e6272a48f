"""Episodes with a torch generator in the loop, many at once, in lockstep.

:func:`play_episodes` is the one driver of a torch generator in the planning
loop: any planner of :data:`matisse_jax.PLANNERS`, any
:class:`bridges.SparseStructureGenerator`, one object or many per scene, with
per-object freezing and object groups. Many episodes (scenes x seeds x
configurations of one planner) advance together::

    every active episode has taken V views (the same V for all)
      -> render each new (scene, object, view) crop once         (render)
      -> encode it once, cached: the view's token states,
         attention statistics and ray states  (CachingGenerator.encode_views)
      -> one batched decode of every active (episode, object) pair
         with its V views: evidence [P, V, Q], occupancy [P, G^3]
                                              (CachingGenerator.decode_views)
      -> two compiled calls over the episodes (vmap; lax.map on a CPU,
         see over_episodes): observe_views
         (memories rebuilt from the V views' evidence, termination; one
         program for every planner) and select_view (the planner's next
         view)                                                    (JAX)
      -> episodes that stopped drop out of the generator's batch

A generator without ``encode_views``/``decode_views`` is called on each
pair's V views instead (its :class:`bridges.GeneratorOutput`, evidence or
attention logits). Shapes are fixed: a chunk always holds ``batch``
episodes (a short last chunk is padded with episodes that are done from the
start), the evidence rows are padded to the budget, so the step compiles
once per chunk shape (the selection once per planner), whatever the number
of scenes, seeds or steps; the compilation is done ahead of the loop, kept
for later calls of the process, and reported apart.

Everything here runs on the host in Python only over episodes and pairs,
never over tokens, candidates or cells.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import torch

from matisse_jax import planning
from matisse_jax.config import PlannerConfig
from matisse_jax.grouping import group_deadlines, group_view, next_group
from bridges.evidence import mass_relative_evidence
from bridges.protocol import BatchOutput, RenderedView, ViewBatch, as_rendered_view

DEFAULT_BATCH = 32
"""Episodes that advance together by default: the host buffers of 32 tabletop episodes
of 4 objects (evidence rows, reconstructions after every view) take about 0.4 GiB, the
encoding cache at most :data:`DEFAULT_CACHE_BYTES`."""
DECODE_PAIRS = 32  # (episode, object) pairs per decode call: bounds its activations
ENCODE_VIEWS = 64  # views per encode call: bounds the attention logits it holds
DEFAULT_CACHE_BYTES = 4 << 30


@dataclasses.dataclass(frozen=True)
class Episode:
  """One episode to play.

  Attributes:
    scene: index of its scene in the stacked scenes.
    first: the initial candidate.
    key: a PRNG key (``jax.random.PRNGKey(seed)``; the random planner folds
      it with the step).
    config: index of its configuration in the stacked configurations.
    label: how errors name it (e.g. ``"scene 025_mug, seed 0"``).
  """

  scene: int
  first: int
  key: jax.Array
  config: int = 0
  label: str = ""


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
  """What one episode did.

  Attributes:
    views: candidates in acquisition order, the first included.
    occupancy: [V, O, G^3] bool every object's reconstruction after each view
      (frozen objects keep theirs).
    updated: [V, O] bool the objects each view updated.
    stop_reason: ``"stable"``, ``"budget"`` or ``"no_candidates"``.
    view_groups: the object group each view was chosen for (0 without groups).
    uncertainty: [O, Q] float32 final evidential uncertainty.
    token_occupancy: [O, Q] bool final token occupancy.
    generator_s: torch seconds per (object, step), the batch's time shared
      out over its pairs.
    plan_s: JAX seconds per step of the compiled planning call, shared out
      over the chunk's episodes (compilation excluded).
    episode_s: the chunk's seconds shared out over its episodes.
  """

  views: tuple[int, ...]
  occupancy: np.ndarray
  updated: np.ndarray
  stop_reason: str
  view_groups: tuple[int, ...]
  uncertainty: np.ndarray
  token_occupancy: np.ndarray
  generator_s: float
  plan_s: float
  episode_s: float


class GeneratorOutputError(ValueError):
  """A generator returned non-finite or misshapen outputs for one (episode, object)."""


def _nbytes(value) -> int:
  if isinstance(value, torch.Tensor):
    return value.numel() * value.element_size()
  return int(np.asarray(value).nbytes)


class EncodingCache:
  """A generator's per-view encodings and decoded view sets, oldest dropped past a size.

  Keys: ``(scene, object, view)`` for a view's encoding and ``("decoded",
  scene, object, views)`` for the outputs of a view set. Shared across calls
  of :func:`play_episodes` (e.g. the planners of one evaluation, or the
  configurations of a sweep, which start from the same views), a view is
  rendered and encoded once per scene and object, and a view set decoded
  once.
  """

  def __init__(self, max_bytes: int = DEFAULT_CACHE_BYTES):
    self.max_bytes = int(max_bytes)
    self._entries: OrderedDict[tuple, dict] = OrderedDict()
    self._bytes = 0
    self.hits = 0
    self.misses = 0

  def get(self, key):
    entry = self._entries.get(key)
    if entry is not None:
      self.hits += 1
    return entry

  def put(self, key, entry: dict) -> None:
    size = sum(_nbytes(t) for t in entry.values())
    self._entries[key] = entry
    self.misses += 1
    self._bytes += size
    while self._bytes > self.max_bytes and len(self._entries) > 1:
      _, dropped = self._entries.popitem(last=False)
      self._bytes -= sum(_nbytes(t) for t in dropped.values())

  def __len__(self) -> int:
    return len(self._entries)


def _index(tree, i):
  return jax.tree_util.tree_map(lambda x: x[i], tree)


@functools.lru_cache(maxsize=None)
def _init_program(memory_depth: int, budget: int):
  def init(scenes, scene_index):
    return planning.init_state(_index(scenes, scene_index), memory_depth=memory_depth,
                               budget=budget)

  return jax.jit(jax.vmap(init, in_axes=(None, 0)))


def _observe(state, scenes, configs, scene_index, config_index, view, evidence, occupancy,
             occluders, group, object_groups, grouped):
  scene = _index(scenes, scene_index)
  config = _index(configs, config_index)
  # Only objects some view has seen may freeze (in a grouped episode, of the group).
  freezable = planning.seen_objects(state, scene, view)
  if grouped:
    freezable = freezable & (object_groups[scene_index] == group)
  return planning.observe_views(state, view, evidence, occupancy,
                                pose=scene.positions[jnp.maximum(view, 0)],
                                tau_occ=config.tau_occ, occluders=occluders,
                                freezable=freezable, scene=scene)


def _select(state, scenes, configs, scene_index, config_index, key, group, object_groups,
            candidate_groups, planner, grouped, max_occupied):
  scene = _index(scenes, scene_index)
  config = _index(configs, config_index)
  if grouped:
    groups = object_groups[scene_index]
    candidates = candidate_groups[scene_index]
    group = next_group(state, scene, groups, candidates, group,
                       deadlines=group_deadlines(groups, state.budget))
    view_state, view_scene = group_view(state, scene, groups, candidates, group)
    choice = planning.select_view(view_state, view_scene, config, key, planner=planner,
                                  max_occupied=max_occupied)
    chosen = jnp.where(group < scene.num_objects, choice.view, -1)
  else:
    choice = planning.select_view(state, scene, config, key, planner=planner,
                                  max_occupied=max_occupied)
    chosen = choice.view
  return jnp.where(state.done, -1, chosen), choice.occluders, group


def over_episodes(step: Callable, in_axes: tuple) -> Callable:
  """``step`` of one episode over a chunk's episodes (the ``in_axes`` of ``jax.vmap``).

  ``jax.vmap`` on an accelerator; on a CPU ``lax.map``, the same batched call as one
  compiled loop over the episodes, which ran the Matisse-G step 1.8x and the
  occupancy-f step 2.2x faster than ``vmap`` over 5 single-object episodes on the
  2-core machine (0.41 against 0.72 s, 0.46 against 1.00 s), at the same compile time.
  """
  if jax.default_backend() != "cpu":
    return jax.vmap(step, in_axes=in_axes)
  mapped = [i for i, axis in enumerate(in_axes) if axis == 0]

  def looped(*args):
    def one(items):
      full = list(args)
      for i, item in zip(mapped, items):
        full[i] = item
      return step(*full)

    return jax.lax.map(one, tuple(args[i] for i in mapped))

  return looped


@functools.lru_cache(maxsize=None)
def _observe_program(grouped: bool):
  """observe_views of a chunk's views over its episodes (the same for every planner, so
  one compilation serves them all)."""
  step = functools.partial(_observe, grouped=grouped)
  return jax.jit(over_episodes(step, (0, None, None, 0, 0, 0, 0, 0, 0, 0, None)))


@functools.lru_cache(maxsize=None)
def _select_program(planner: str, grouped: bool, max_occupied: int):
  """The planner's next view of every episode of a chunk (-1 once an episode is done)."""
  step = functools.partial(_select, planner=planner, grouped=grouped,
                           max_occupied=max_occupied)
  return jax.jit(over_episodes(step, (0, None, None, 0, 0, 0, 0, None, None)))


_COMPILED: dict = {}


def _compiled(program, key, *args) -> tuple[Callable, float]:
  """The ahead-of-time compiled ``program`` for these argument shapes, and the seconds its
  compilation took here (0 when an earlier call of this process compiled it)."""
  leaves, treedef = jax.tree_util.tree_flatten(args)
  signature = (key, treedef, tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves))
  if signature in _COMPILED:
    return _COMPILED[signature], 0.0
  start = time.perf_counter()
  _COMPILED[signature] = program.lower(*args).compile()
  return _COMPILED[signature], time.perf_counter() - start


@functools.lru_cache(maxsize=None)
def _final_program():
  def final(state, configs, config_index, scenes, scene_index):
    config = _index(configs, config_index)
    scene = _index(scenes, scene_index)
    return (planning.evidential_token_uncertainty(state, config),
            planning.token_occupancy(state, scene))

  return jax.jit(jax.vmap(final, in_axes=(0, None, 0, None, 0)))


def _canonical_pose(world_from_camera: np.ndarray, center, edge: float) -> np.ndarray:
  pose = np.array(world_from_camera, np.float32)
  pose[:3, 3] = (pose[:3, 3] - np.asarray(center, np.float32)) / np.float32(edge)
  return pose


def _view_batch(views: Sequence[RenderedView], poses: np.ndarray, frames) -> ViewBatch:
  def stack(name, dtype):
    items = [getattr(v, name) for v in views]
    if items[0] is None:
      return None
    return torch.stack([torch.as_tensor(np.asarray(item)) for item in items]).to(dtype)

  return ViewBatch(images=stack("image", torch.float32),
                   world_from_camera=torch.from_numpy(np.ascontiguousarray(poses)),
                   intrinsics=stack("intrinsics", torch.float32),
                   masks=stack("mask", torch.bool), frames=torch.as_tensor(frames),
                   depths=stack("depth", torch.float32), known=stack("known", torch.bool))


class _Generate:
  """The generator on P pairs of V views: cached per-view encodings, batched decodes."""

  def __init__(self, generator, render, world_from_camera, cube_centers, cube_edges, cache):
    self.generator = generator
    self.render = render
    self.world_from_camera = world_from_camera  # [S, N, 4, 4]
    self.cube_centers, self.cube_edges = cube_centers, cube_edges  # [S, O, 3], [S, O]
    self.cache = cache
    self.caching = callable(getattr(generator, "encode_views", None)) and callable(
        getattr(generator, "decode_views", None))
    self.seconds = 0.0
    self.render_seconds = 0.0

  def _render(self, scene, obj, view):
    start = time.perf_counter()
    value = self.render(scene, obj, view)
    rendered = as_rendered_view(value)
    if rendered is None:
      raise ValueError(f"render({scene}, {obj}, {view}) must return a bridges.RenderedView "
                       f"(or an object with its fields), got {type(value).__name__}")
    self.render_seconds += time.perf_counter() - start
    pose = _canonical_pose(self.world_from_camera[scene, view], self.cube_centers[scene, obj],
                           self.cube_edges[scene, obj])
    return rendered, pose

  def _encode_missing(self, keys) -> None:
    missing = [key for key in dict.fromkeys(keys) if self.cache.get(key) is None]
    for start in range(0, len(missing), ENCODE_VIEWS):
      part = missing[start:start + ENCODE_VIEWS]
      rendered = [self._render(*key) for key in part]
      batch = _view_batch([r for r, _ in rendered], np.stack([p for _, p in rendered]),
                          [key[2] for key in part])
      begin = time.perf_counter()
      encoded = self.generator.encode_views(batch)
      self.seconds += time.perf_counter() - begin
      for i, key in enumerate(part):
        self.cache.put(key, {name: value[i].clone() for name, value in encoded.items()})

  def __call__(self, pairs: Sequence[tuple[int, int, tuple[int, ...]]]):
    """``pairs``: (scene, object, views). Returns NumPy evidence [P, V, Q] float32 and
    occupancy logits [P, G^3] float32."""
    if self.caching:
      # A view set decoded before (another configuration or planner that took the same
      # views) is not decoded again: decode_views is deterministic (the protocol).
      wanted = list(dict.fromkeys(pairs))
      missing = [pair for pair in wanted if self.cache.get(("decoded",) + pair) is None]
      if missing:
        for pair, rows, logits in zip(missing, *self._decode(missing)):
          self.cache.put(("decoded",) + pair, dict(evidence=rows, logits=logits))
      outputs = [self.cache.get(("decoded",) + pair) for pair in pairs]
      if any(output is None for output in outputs):  # dropped by the cache meanwhile
        rows, logits = self._decode(pairs)
        return rows, logits
      return (np.stack([o["evidence"] for o in outputs]),
              np.stack([o["logits"] for o in outputs]))
    return self._call_per_pair(pairs)

  def _decode(self, pairs):
    """decode_views of ``pairs`` (cached encodings), DECODE_PAIRS at a time."""
    keys = [(s, o, v) for s, o, views in pairs for v in views]
    self._encode_missing(keys)
    evidence, logits = [], []
    for start in range(0, len(pairs), DECODE_PAIRS):
      part = pairs[start:start + DECODE_PAIRS]
      entries = [[self.cache.get((s, o, v)) for v in views] for s, o, views in part]
      if any(e is None for row in entries for e in row):
        # The cache dropped an entry this batch needs: encode it again.
        self._encode_missing([(s, o, v) for s, o, views in part for v in views])
        entries = [[self.cache.get((s, o, v)) for v in views] for s, o, views in part]
      stacked = {name: torch.stack([torch.stack([e[name] for e in row]) for row in entries])
                 for name in entries[0][0]}
      begin = time.perf_counter()
      output = self.generator.decode_views(stacked)
      self.seconds += time.perf_counter() - begin
      if not isinstance(output, BatchOutput):
        raise ValueError("decode_views must return a bridges.BatchOutput, got "
                         f"{type(output).__name__}")
      evidence.extend(output.evidence.detach().to(torch.float32).cpu().numpy())
      logits.extend(output.occupancy_logits.detach().to(torch.float32).cpu()
                    .reshape(len(part), -1).numpy())
    return evidence, logits

  def _call_per_pair(self, pairs):
    """The generator's forward on each pair's views (a generator without the cached methods)."""
    evidence, logits = [], []
    for s, o, views in pairs:
      rendered = [self._render(s, o, v) for v in views]
      batch = _view_batch([r for r, _ in rendered], np.stack([p for _, p in rendered]), views)
      begin = time.perf_counter()
      with torch.no_grad():
        output = self.generator(batch)
        if output.evidence is not None:
          rows = output.evidence
        else:
          rows = mass_relative_evidence(output.attention_logits,
                                        patch_start=output.patch_start,
                                        patch_end=output.patch_end)
      self.seconds += time.perf_counter() - begin
      evidence.append(rows.detach().to(torch.float32).cpu().numpy())
      logits.append(output.occupancy_logits.detach().to(torch.float32).cpu()
                    .reshape(-1).numpy())
    return np.stack(evidence), np.stack(logits)


def _check_outputs(evidence, logits, pairs, shape, episodes, labels, step, name):
  """Raises GeneratorOutputError naming the first bad pair; warns on empty or full grids."""
  num_views, num_tokens, num_cells = shape
  if evidence.shape[1:] != (num_views, num_tokens) or logits.shape[1:] != (num_cells,):
    raise GeneratorOutputError(
        f"{name} returned evidence {evidence.shape[1:]} and occupancy {logits.shape[1:]} per "
        f"object, expected ({num_views}, {num_tokens}) and ({num_cells},)")
  bad = ~(np.isfinite(evidence).all(axis=(1, 2)) & np.isfinite(logits).all(axis=1)
          & (evidence >= 0).all(axis=(1, 2)))
  if bad.any():
    p = int(np.flatnonzero(bad)[0])
    e, o = pairs[p]
    raise GeneratorOutputError(
        f"{name} returned non-finite or negative outputs for {labels[e]}, object {o}, after "
        f"view {step + 1} (candidate {episodes[e][-1]}): the run stops here")
  occupied = (logits > 0).mean(axis=1)
  for p in np.flatnonzero((occupied == 0.0) | (occupied == 1.0)):
    e, o = pairs[int(p)]
    kind = "empty" if occupied[p] == 0.0 else "full"
    warnings.warn(f"{name}: the occupancy of {labels[e]}, object {o}, decodes all {kind} "
                  f"after view {step + 1} (are its logits probabilities, or NaN-free but "
                  "degenerate?)", RuntimeWarning, stacklevel=3)


def _check_memory(size, num_objects, budget, num_tokens, num_cells) -> None:
  """Refuses a batch whose host buffers alone exceed the machine's memory (before any work)."""
  needed = size * num_objects * (budget * (num_tokens * 4 + num_cells) + num_cells)
  try:
    available = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
  except (ValueError, OSError, AttributeError):
    return
  if needed > available // 2:
    raise ValueError(f"a batch of {size} episodes needs about {needed / 2**30:.1f} GiB of "
                     f"buffers, more than half of this machine's {available / 2**30:.1f} GiB: "
                     "use a smaller batch")


@dataclasses.dataclass(frozen=True)
class _Programs:
  """The static keys of a chunk's compiled programs."""

  planner: str
  grouped: bool
  bound: int
  depth: int
  budget: int


def _play_chunk(episodes: Sequence[Episode], num_real: int, scenes, configs, groups,
                candidates, programs: _Programs, generate: _Generate, totals: dict,
                name: str) -> list[EpisodeRecord]:
  """Plays one chunk of episodes in lockstep (the first ``num_real`` are real, the rest
  padding, done from the start); adds its timings to ``totals``."""
  size, budget = len(episodes), programs.budget
  num_objects, num_tokens = scenes.token_centers.shape[1], scenes.token_grid ** 3
  num_cells = scenes.grid_size ** 3
  chunk_start = time.perf_counter()
  scene_index = np.array([e.scene for e in episodes], np.int32)
  config_index = np.array([e.config for e in episodes], np.int32)
  # Stacked on the host: an eager jnp.stack would compile once per chunk size.
  keys = jnp.asarray(np.stack([np.asarray(e.key) for e in episodes]))
  labels = [e.label or f"episode {i}" for i, e in enumerate(episodes)]
  real = np.arange(size) < num_real
  step_inputs = (scenes, configs, jnp.asarray(scene_index), jnp.asarray(config_index))

  def compiled(program, key, *args):
    executable, seconds = _compiled(program, key, *args)
    totals["compile_s"] += seconds
    return executable

  init = compiled(_init_program(programs.depth, budget), ("init", programs.depth, budget),
                  scenes, jnp.asarray(scene_index))
  state = dataclasses.replace(init(scenes, jnp.asarray(scene_index)), done=jnp.asarray(~real))
  views = np.where(real, [e.first for e in episodes], -1).astype(np.int32)
  group = np.zeros(size, np.int32)
  occluders = np.zeros(size, np.int32)
  evidence = np.zeros((size, num_objects, budget, num_tokens), np.float32)
  occupancy = np.zeros((size, num_objects, num_cells), bool)
  taken = [[] for _ in range(size)]
  view_groups = [[] for _ in range(size)]
  history = [[] for _ in range(size)]
  updated = [[] for _ in range(size)]
  generator_share = np.zeros(size)
  plan_seconds, steps = 0.0, 0

  def observe_args():
    return (state, *step_inputs, jnp.asarray(views), jnp.asarray(evidence),
            jnp.asarray(occupancy), jnp.asarray(occluders), jnp.asarray(group), groups)

  def select_args():
    return (state, *step_inputs, keys, jnp.asarray(group), groups, candidates)

  observe = compiled(_observe_program(programs.grouped), ("observe", programs.grouped),
                     *observe_args())
  select = compiled(_select_program(programs.planner, programs.grouped, programs.bound),
                    ("select", programs.planner, programs.grouped, programs.bound),
                    *select_args())
  done = np.asarray(state.done)
  while not done.all():
    taking = ~done & (views >= 0)
    active = np.asarray(state.active) & taking[:, None]
    for e in np.flatnonzero(taking):
      taken[e].append(int(views[e]))
      view_groups[e].append(int(group[e]))
    pairs = [(int(e), int(o)) for e, o in zip(*np.nonzero(active))]
    if pairs:
      before = generate.seconds
      rows, logits = generate([(int(scene_index[e]), o, tuple(taken[e])) for e, o in pairs])
      totals["generator_calls"] += 1
      _check_outputs(rows, logits, pairs, (len(taken[pairs[0][0]]), num_tokens, num_cells),
                     taken, labels, steps, name)
      for p, (e, o) in enumerate(pairs):
        evidence[e, o, :rows.shape[1]] = rows[p]
        occupancy[e, o] = logits[p] > 0
        generator_share[e] += (generate.seconds - before) / len(pairs)
    begin = time.perf_counter()
    state = observe(*observe_args())
    chosen, choice_occluders, next_groups = select(*select_args())
    views = np.asarray(chosen).astype(np.int32)
    plan_seconds += time.perf_counter() - begin
    steps += 1
    for e in np.flatnonzero(taking):
      history[e].append(occupancy[e].copy())
      updated[e].append(active[e].copy())
    occluders = np.asarray(choice_occluders, np.int32)
    group = np.asarray(next_groups, np.int32)
    done = np.asarray(state.done)
  final_args = (state, configs, jnp.asarray(config_index), scenes, jnp.asarray(scene_index))
  final = compiled(_final_program(), ("final",), *final_args)
  uncertainty, token_occupancy = (np.asarray(x) for x in final(*final_args))
  final_active = np.asarray(state.active)
  chunk_s = time.perf_counter() - chunk_start
  totals["plan_s"] += plan_seconds
  totals["steps"] += steps
  records = []
  for e in range(num_real):
    reason = ("stable" if not final_active[e].any() else
              "budget" if len(taken[e]) >= budget else "no_candidates")
    object_steps = max(int(np.sum(updated[e])), 1)
    records.append(EpisodeRecord(
        views=tuple(taken[e]), occupancy=np.stack(history[e]), updated=np.stack(updated[e]),
        stop_reason=reason, view_groups=tuple(view_groups[e]),
        uncertainty=uncertainty[e], token_occupancy=token_occupancy[e],
        generator_s=float(generator_share[e] / object_steps),
        plan_s=plan_seconds / max(steps, 1) / num_real, episode_s=chunk_s / num_real))
  return records


def play_episodes(generator, scenes, configs: PlannerConfig, episodes: Sequence[Episode], *,
                  planner: str, render: Callable[[int, int, int], RenderedView],
                  cube_centers, cube_edges, batch: int = DEFAULT_BATCH,
                  object_groups=None, candidate_groups=None, max_occupied: int | None = None,
                  cache: EncodingCache | None = None, on_done=None,
                  name: str = "the generator") -> tuple[list[EpisodeRecord], dict]:
  """Plays ``episodes`` of ``planner`` with ``generator`` in the loop, ``batch`` at a time.

  Args:
    generator: a :class:`bridges.SparseStructureGenerator` (a
      :class:`bridges.CachingGenerator` encodes every view once).
    scenes: S stacked scenes (a :class:`matisse_jax.PlanningScene` or
      SceneArrays whose array leaves have a leading [S] axis, objects padded
      to one count O with ``object_mask``).
    configs: C stacked :class:`matisse_jax.PlannerConfig` (leaves [C]); the
      static fields (budget, memory depth) are shared.
    episodes: the :class:`Episode` s to play (any order; they are played in
      chunks of ``batch`` in that order).
    planner: a name of :data:`matisse_jax.PLANNERS` (static: one compiled
      step per planner).
    render: ``render(scene, object, view) -> bridges.RenderedView`` the
      generator's crop of candidate ``view`` for one object of one scene.
    cube_centers: [S, O, 3] each object's canonical cube centre (world).
    cube_edges: [S, O] their edge lengths.
    batch: the episodes that advance together: every chunk holds ``batch``
      episodes, a short one padded with episodes done from the start (so
      pass at most the number of episodes).
    object_groups: optional [S, O] int object groups (docs/robot.md): each
      step plays :func:`~matisse_jax.next_group`'s group, and only its
      objects may freeze; with ``candidate_groups`` [S, N].
    max_occupied: static bound of the depth buffer (default O * Q).
    cache: an :class:`EncodingCache` to share across calls (default: a new one).
    on_done: optional ``on_done(index, record)`` called as each episode ends.
    name: how messages name the generator.

  Returns:
    ``(records, timings)``: an :class:`EpisodeRecord` per episode (in the
    order given) and ``{"compile_s", "generator_s", "plan_s", "render_s",
    "steps", "generator_calls"}`` totals.

  Raises:
    GeneratorOutputError: the generator gave non-finite, negative or
      misshapen outputs; the episodes finished before are kept (``on_done``
      has seen them).
  """
  if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
    raise ValueError(f"batch must be a positive int, got {batch!r}")
  grouped = object_groups is not None
  cache = EncodingCache() if cache is None else cache
  num_objects, num_tokens = scenes.token_centers.shape[1], scenes.token_grid ** 3
  num_cells = scenes.grid_size ** 3
  budget, depth = configs.budget, configs.memory_depth
  bound = num_objects * num_tokens if max_occupied is None else int(max_occupied)
  generate = _Generate(generator, render, np.asarray(scenes.cameras.world_from_camera),
                       np.asarray(cube_centers, np.float32), np.asarray(cube_edges, np.float32),
                       cache)
  groups = (jnp.zeros((1, num_objects), jnp.int32) if not grouped
            else jnp.asarray(object_groups, jnp.int32))
  candidates = (jnp.zeros((1, scenes.positions.shape[1]), jnp.int32) if not grouped
                else jnp.asarray(candidate_groups, jnp.int32))
  _check_memory(batch, num_objects, budget, num_tokens, num_cells)
  totals = dict(compile_s=0.0, generator_s=0.0, plan_s=0.0, render_s=0.0, steps=0,
                generator_calls=0)
  records: list[EpisodeRecord | None] = [None] * len(episodes)
  for start in range(0, len(episodes), batch):
    chunk = list(range(start, min(start + batch, len(episodes))))
    padded = [episodes[i] for i in chunk] + [episodes[chunk[0]]] * (batch - len(chunk))
    programs = _Programs(planner, grouped, bound, depth, budget)
    played = _play_chunk(padded, len(chunk), scenes, configs, groups, candidates, programs,
                         generate, totals, name)
    for i, record in zip(chunk, played):
      records[i] = record
      if on_done is not None:
        on_done(i, record)
  totals["generator_s"] = generate.seconds
  totals["render_s"] = generate.render_seconds
  return records, totals
