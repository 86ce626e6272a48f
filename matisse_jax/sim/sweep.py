"""Batch planning and hyperparameter sweeps: scenes x configurations in one call.

:func:`sweep` plays one episode (:func:`~matisse_jax.episode.run_episode`)
for every planner, configuration, scene and seed, and returns the views and
the reconstruction metrics as arrays. The episodes of one planner are
flattened, in the order (configuration, scene, seed), into one batch axis
that runs as one ``jit``-compiled, ``vmap``-ed program:

* **Scenes** are stacked by :func:`~matisse_jax.sim.batch.stack_scenes`
  (scenes with fewer objects are padded with inactive objects, which change
  nothing for the real ones); each episode gathers its scene by index.
* **Configurations**: a :class:`~matisse_jax.PlannerConfig` whose float
  leaves (alpha, lam, ell, gamma, tau_occ) have one leading [C] axis, e.g.
  the Cartesian product of :func:`config_grid`.
* **Planners** are static strings of ``run_episode``: each planner is one
  compiled program (compiled once, cached). A ``lax.switch`` over planners
  under ``vmap`` would run every planner's branch for every episode (the
  batched switch becomes a select), so one call per planner costs less.
* **Seeds** pick the initial view (:func:`initial_view`) and the key of the
  ``"random"`` planner (``jax.random.PRNGKey(seed)``).
* **Sharding**: the batch axis is split over a ``jax.sharding.Mesh`` of this
  process's devices (``shard_map``; the stacked scenes and configurations
  are replicated); every device runs the same per-episode program, so the
  results equal a single-device run.
* **Processes**: in a group of N processes (``jax.distributed``; see
  :mod:`matisse_jax.sim.processes`), each process plays its own contiguous
  block of every planner's episodes (:func:`process_episodes`) on its own
  devices and needs only the scenes of that block (:func:`process_scenes`);
  the results are gathered to every process once, at the end. The results
  equal a single-process run.
* **Chunking**: the batch runs in chunks of ``chunk_size`` episodes (rounded
  up to a multiple of the device count; the last chunk is padded with
  repeats of episode 0, whose results are dropped). Memory grows with the
  chunk size, not with the sweep. Every chunk has the same shape, so one
  compilation serves all of them.
* **Metrics** (Chamfer, IoU, coverage) are computed by a second compiled
  program once per distinct final reconstruction of a chunk: many
  configurations end with the same views, and on a CPU the 4096 x 4096
  Chamfer distance costs more than the planning.
* **Checkpoints**: with ``checkpoint_dir``, the state is saved after each
  chunk (:mod:`matisse_jax.sim.checkpoint`) and ``resume=True`` continues from
  the last complete one; the resumed results equal an uninterrupted run.
* **Compilation cache**: :func:`enable_compilation_cache` turns on JAX's
  persistent compilation cache, so that a second process loads the compiled
  sweep instead of compiling it again.

Results come from the geometric stand-in generator (space carving and
geometric evidence, :mod:`matisse_jax.sim`), not from a real generator.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import os
from collections.abc import Callable, Sequence
from typing import NamedTuple
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from matisse_jax import _checks
from matisse_jax.sim import checkpoint as checkpoint_lib
from matisse_jax.sim import processes
from matisse_jax.config import PlannerConfig
from matisse_jax.episode import PLANNERS, run_episode
from matisse_jax.memory import EvidenceMemory
from matisse_jax.search import METHODS
from matisse_jax.scene_arrays import SceneArrays
from matisse_jax.sim.batch import scene_at, stack_scenes
from matisse_jax.sim.metrics import DEFAULT_MAX_POINTS, ReconstructionMetrics
from matisse_jax.sim.metrics import reconstruction_metrics

SWEPT = ("alpha", "lam", "ell", "gamma", "tau_occ")  # the sweepable float leaves
DEFAULT_CHUNK_SIZE = 256  # episodes per compiled call
METRICS_BATCH = 16  # reconstructions per call of the metrics program
AUTO_OCCLUDER_SHARE = 0.375
"""``max_occupied="auto"``: the depth buffer first holds this share of each
real object's Q tokens (1536 of 4096; the shell of a full 16^3 grid has
1352 exposed tokens, carved reconstructions fewer)."""
CACHE_ENV = "MATISSE_JAX_CACHE_DIR"
DEFAULT_CACHE_DIR = Path("~/.cache/matisse_jax/jax_compilation_cache")
BATCH_AXIS = "batch"
_METRIC_NAMES = ("chamfer_mm", "iou", "coverage")


INITIAL_VIEW_RULES = ("uniform", "sees-every-object")
"""How :func:`initial_view` draws: among all valid candidates, or among those that see
every object."""


def initial_view(arrays: SceneArrays, seed: int, *, rule: str = "uniform") -> int:
  """The initial view of seed ``seed``: a seeded uniform draw among the valid candidates.

  ``valid[np.random.default_rng(seed).integers(len(valid))]`` with ``valid``
  the indices of the valid candidates in increasing order; every command
  that takes a seed uses this rule.

  Args:
    arrays: one unbatched :class:`~matisse_jax.sim.SceneArrays`.
    seed: a non-negative int.
    rule: ``"uniform"`` (default, above) or ``"sees-every-object"``: the same
      draw among the valid candidates that observe a true surface sample of
      every real object (``arrays.observed``), so that no episode starts
      blind; where no candidate sees them all, among those that see the most
      objects.

  Returns:
    A candidate index (Python int).
  """
  if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
    raise ValueError(f"seed must be a non-negative int, got {seed!r}")
  _checks.check_choice("rule", rule, INITIAL_VIEW_RULES)
  valid = np.flatnonzero(np.asarray(arrays.valid))
  if valid.size == 0:
    raise ValueError("arrays has no valid candidate")
  if rule == "sees-every-object":
    seen = np.asarray(arrays.observed)[valid].any(axis=-1)  # [V, O]
    if arrays.object_mask is not None:
      seen = seen[:, np.asarray(arrays.object_mask)]
    count = seen.sum(axis=-1)
    valid = valid[count == count.max()]
  return int(valid[np.random.default_rng(seed).integers(len(valid))])


def config_grid(base: PlannerConfig, **values) -> tuple[PlannerConfig, list[dict]]:
  """The Cartesian product of swept values, as one batched configuration.

  Args:
    base: an unbatched :class:`~matisse_jax.PlannerConfig` giving the
      static sizes and the values of the parameters not swept.
    **values: for some of :data:`SWEPT`, a non-empty sequence of floats.
      The first keyword varies slowest.

  Returns:
    ``(configs, points)``: a :class:`~matisse_jax.PlannerConfig` with [C]
    float leaves and the C dicts of swept values (name -> float).
  """
  if not isinstance(base, PlannerConfig) or base.batch_shape != ():
    raise ValueError("base must be an unbatched PlannerConfig")
  for name, axis in values.items():
    if name not in SWEPT:
      raise ValueError(f"cannot sweep {name!r}: the sweepable parameters are {SWEPT}")
    if isinstance(axis, (str, bytes)) or np.ndim(axis) != 1 or len(axis) == 0:
      raise ValueError(f"{name} must be a non-empty sequence of numbers, got {axis!r}")
    if not np.all(np.isfinite(np.asarray(axis, np.float64))):
      raise ValueError(f"{name} must be finite, got {axis!r}")
  names = list(values)
  points = [dict(zip(names, (float(v) for v in combo)))
            for combo in itertools.product(*(values[n] for n in names))]
  leaves = {}
  for name in SWEPT:
    if name in values:
      leaves[name] = jnp.asarray([p[name] for p in points], jnp.float32)
    else:
      leaves[name] = jnp.full(len(points), getattr(base, name), jnp.float32)
  from matisse_jax.config import planner_config  # noqa: PLC0415 (checks the values)
  statics = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)
             if f.metadata.get("static")}
  return planner_config(**leaves, **statics), points


def enable_compilation_cache(directory=None) -> Path:
  """Turns on JAX's persistent compilation cache (every program is cached).

  Args:
    directory: the cache directory; default ``$MATISSE_JAX_CACHE_DIR``, else
      ``~/.cache/matisse_jax/jax_compilation_cache``.

  Returns:
    The absolute cache directory (created).
  """
  directory = directory or os.environ.get(CACHE_ENV) or DEFAULT_CACHE_DIR
  path = Path(os.path.abspath(os.path.expanduser(os.fspath(directory))))
  path.mkdir(parents=True, exist_ok=True)
  jax.config.update("jax_compilation_cache_dir", str(path))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  return path


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class SweepResult:
  """Views and metrics of every episode of a sweep (numpy arrays).

  P planners, C configurations, S scenes, K seeds, B = budget views, O
  objects (after padding), Q tokens, D memory slots.

  Attributes:
    views: [P, C, S, K, B] int32 acquired candidates, initial view first,
      -1 after the episode stopped.
    num_views: [P, C, S, K] int32 views acquired.
    initial_views: [S, K] int32 the initial view of each scene and seed.
    object_metrics: :class:`~matisse_jax.sim.ReconstructionMetrics` of
      [P, C, S, K, O] arrays, NaN for padded objects.
    metrics: :class:`~matisse_jax.sim.ReconstructionMetrics` of
      [P, C, S, K] arrays, the mean over each scene's real objects.
    object_mask: [S, O] bool, the real objects.
    memory: :class:`~matisse_jax.EvidenceMemory` of [P, C, S, K, O, Q, D]
      final memories with ``keep_memory=True``, else None.
    planners: static tuple of the P planners.
    seeds: static tuple of the K seeds.
    fallback_chunks: static number of chunks (of this call) that
      ``max_occupied="auto"`` ran again with the full buffer.
  """

  views: np.ndarray  # [P, C, S, K, B]
  num_views: np.ndarray  # [P, C, S, K]
  initial_views: np.ndarray  # [S, K]
  object_metrics: ReconstructionMetrics  # [P, C, S, K, O]
  metrics: ReconstructionMetrics  # [P, C, S, K]
  object_mask: np.ndarray  # [S, O]
  memory: EvidenceMemory | None  # [P, C, S, K, O, Q, D]
  planners: tuple = dataclasses.field(metadata=dict(static=True))
  seeds: tuple = dataclasses.field(metadata=dict(static=True))
  fallback_chunks: int = dataclasses.field(default=0, metadata=dict(static=True))


def _mesh(devices) -> Mesh:
  """The batch mesh over this process's devices (default ``jax.local_devices()``)."""
  devices = list(jax.local_devices() if devices is None else devices)
  if not devices:
    raise ValueError("devices must hold at least one device")
  if any(device.process_index != jax.process_index() for device in devices):
    raise ValueError("devices must be this process's own devices (jax.local_devices()): each "
                     "process plays its own share of the episodes")
  return Mesh(np.asarray(devices, dtype=object), (BATCH_AXIS,))


@functools.lru_cache(maxsize=None)
def _compiled_plan(mesh: Mesh, planner: str, max_occupied: int, method: str,
                   keep_memory: bool):
  """One jit-compiled, sharded program: the episodes of a chunk for one planner."""

  def one(stacked, configs, config_index, scene_index, view, key):
    arrays = scene_at(stacked, scene_index)
    config = jax.tree_util.tree_map(lambda leaf: leaf[config_index], configs)
    result = run_episode(arrays, config, initial_view=view, planner=planner, key=key,
                         max_occupied=max_occupied, method=method)
    out = dict(views=result.views, num_views=result.num_views, carved=result.occupancy,
               acquired=result.acquired, max_occluders=result.max_occluders)
    if keep_memory:
      out.update(memory_evidence=result.memory.evidence, memory_frames=result.memory.frames)
    return out

  def local(stacked, configs, config_index, scene_index, view, key):
    return jax.vmap(one, in_axes=(None, None, 0, 0, 0, 0))(
        stacked, configs, config_index, scene_index, view, key)

  batch, replicated = PartitionSpec(BATCH_AXIS), PartitionSpec()
  return jax.jit(jax.shard_map(local, mesh=mesh,
                               in_specs=(replicated, replicated, batch, batch, batch, batch),
                               out_specs=batch, check_vma=False))


@functools.lru_cache(maxsize=None)
def _compiled_metrics(mesh: Mesh, max_points: int):
  """One jit-compiled, sharded program: the metrics of a batch of reconstructions."""

  def one(stacked, inputs):
    scene_index, carved, acquired = inputs
    values = reconstruction_metrics(scene_at(stacked, scene_index), carved, acquired,
                                    max_points=max_points, masks=False)
    return dict(chamfer_mm=values.chamfer_mm, iou=values.iou, coverage=values.coverage)

  def local(stacked, scene_index, carved, acquired):
    # One reconstruction at a time (lax.map): the metrics' matmuls then do not
    # depend on the batch size, so they are bit-identical for every chunk size
    # and device count (a vmapped matmul may round differently).
    return jax.lax.map(functools.partial(one, stacked), (scene_index, carved, acquired))

  batch, replicated = PartitionSpec(BATCH_AXIS), PartitionSpec()
  return jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(replicated, batch, batch, batch),
                               out_specs=batch, check_vma=False))


def _distinct(scene_index, carved, acquired):
  """Indices of the first episode of each distinct (scene, reconstruction, views acquired),
  and for every episode the position of its representative among them."""
  first, position = {}, np.empty(len(scene_index), np.int64)
  for i in range(len(scene_index)):
    key = (int(scene_index[i]), np.packbits(carved[i]).tobytes(),
           np.packbits(acquired[i]).tobytes())
    position[i] = first.setdefault(key, len(first))
  representatives = np.zeros(len(first), np.int64)
  for i in range(len(scene_index) - 1, -1, -1):
    representatives[position[i]] = i
  return representatives, position


def _chunk_metrics(mesh, stacked_on_mesh, scene_index, carved, acquired, max_points,
                   metrics_batch):
  """Metrics of a chunk's episodes, computed once per distinct reconstruction.

  Many configurations of a sweep end with the same views, hence the same
  reconstruction; its metrics are computed once, in batches of
  ``metrics_batch`` (the last one padded with repeats) by one program.
  """
  representatives, position = _distinct(scene_index, carved, acquired)
  program = _compiled_metrics(mesh, max_points)
  batch = PartitionSpec(BATCH_AXIS)
  parts = []
  for begin in range(0, len(representatives), metrics_batch):
    take = representatives[begin:begin + metrics_batch]
    take = np.concatenate([take, np.full(metrics_batch - len(take), take[0])])
    values = _get(program(stacked_on_mesh, _put(mesh, scene_index[take], batch),
                          _put(mesh, carved[take], batch), _put(mesh, acquired[take], batch)))
    parts.append(values)
  return {name: np.concatenate([part[name] for part in parts])[position]
          for name in _METRIC_NAMES}


def _put(mesh: Mesh, value: np.ndarray, spec: PartitionSpec):
  """A global array from host data every process holds in full (single or multi host)."""
  sharding = NamedSharding(mesh, spec)
  value = np.asarray(value)
  return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])


def _get(tree):
  """Host numpy copies of arrays on this process's mesh."""
  return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def _tree_digest(tree) -> str:
  """SHA-256 (hex) of a pytree's structure, dtypes, shapes and bytes."""
  digest = hashlib.sha256(str(jax.tree_util.tree_structure(tree)).encode())
  for leaf in jax.tree_util.tree_leaves(tree):
    value = np.ascontiguousarray(np.asarray(leaf))
    digest.update(f"{value.dtype.str}{value.shape}".encode())
    digest.update(value.tobytes())
  return digest.hexdigest()


def _fingerprint(scene_digests, configs, planners, seeds, options) -> str:
  digest = hashlib.sha256(json.dumps(list(scene_digests)).encode())
  digest.update(_tree_digest(configs).encode())
  digest.update(json.dumps([list(planners), list(seeds), options], sort_keys=True).encode())
  return digest.hexdigest()


def process_episodes(num_configs: int, num_scenes: int, num_seeds: int,
                     num_processes: int | None = None,
                     process_index: int | None = None) -> np.ndarray:
  """The episodes one process plays (the same for every planner).

  The E = C * S * K episodes of a planner, taken scene by scene (order
  scene, configuration, seed), are split into ``num_processes`` contiguous
  blocks of sizes differing by at most one, so that a process needs only
  the few scenes of its block (:func:`process_scenes`).

  Args:
    num_configs, num_scenes, num_seeds: C, S, K.
    num_processes, process_index: default ``jax.process_count()`` and
      ``jax.process_index()``.

  Returns:
    [E_i] int64 flat episode indices ``(c * S + s) * K + k``, increasing
    (``arange(E)`` for one process).
  """
  count = jax.process_count() if num_processes is None else int(num_processes)
  index = jax.process_index() if process_index is None else int(process_index)
  total = num_configs * num_scenes * num_seeds
  if count > total:
    raise ValueError(f"{count} processes for {total} episodes per planner: use at most "
                     f"{total} processes")
  ranks = np.arange(index * total // count, (index + 1) * total // count)
  scene, config, seed = np.unravel_index(ranks, (num_scenes, num_configs, num_seeds))
  return np.sort(np.ravel_multi_index((config, scene, seed),
                                      (num_configs, num_scenes, num_seeds)))


def process_scenes(num_configs: int, num_scenes: int, num_seeds: int,
                   num_processes: int | None = None,
                   process_index: int | None = None) -> list[int]:
  """The scenes whose episodes one process plays (see :func:`process_episodes`).

  A multi-process caller builds only these scenes and passes None for the
  others to :func:`sweep`.
  """
  episodes = process_episodes(num_configs, num_scenes, num_seeds, num_processes,
                              process_index)
  _, scene, _ = np.unravel_index(episodes, (num_configs, num_scenes, num_seeds))
  return sorted(set(int(s) for s in scene))


def sweep(scenes, configs: PlannerConfig, *, planners: Sequence[str] = ("matisse-g",),
          seeds: Sequence[int] = (0,), chunk_size: int = DEFAULT_CHUNK_SIZE, devices=None,
          checkpoint_dir=None, resume: bool = False,
          max_to_keep: int = checkpoint_lib.DEFAULT_MAX_TO_KEEP, keep_memory: bool = False,
          max_occupied: int | str | None = None, method: str = "auto",
          max_points: int = DEFAULT_MAX_POINTS,
          progress: Callable[[int], None] | None = None,
          scene_names: Sequence[str] | None = None) -> SweepResult:
  """Plays every (planner, configuration, scene, seed) episode; one compiled call per chunk.

  Args:
    scenes: a sequence of S unbatched :class:`~matisse_jax.sim.SceneArrays`
      (stacked and padded here) or the output of
      :func:`~matisse_jax.sim.batch.stack_scenes`. With several processes,
      the scenes not in this process's :func:`process_scenes` may be None
      (every process must build the same others).
    configs: a :class:`~matisse_jax.PlannerConfig` with [C] float leaves (see
      :func:`config_grid`) or unbatched (C = 1).
    planners: names from :data:`~matisse_jax.episode.PLANNERS`; one compiled
      program each.
    seeds: non-negative ints; seed k starts from :func:`initial_view` and
      keys ``"random"`` with ``jax.random.PRNGKey(k)``.
    chunk_size: episodes per compiled call (rounded up to a multiple of the
      device count, capped at the sweep's size). Memory grows with it.
    devices: the devices of the mesh, this process's own; default
      ``jax.local_devices()``.
    checkpoint_dir: directory saving the state after each chunk (see
      :mod:`matisse_jax.sim.checkpoint`); None saves nothing. With several
      processes, the same directory on a file system that all of them see.
    resume: continue from the last complete checkpoint in ``checkpoint_dir``
      (a fresh start when it holds none). Without it, a directory that
      already holds checkpoints is refused.
    max_to_keep: checkpoints kept.
    keep_memory: also return (and checkpoint) every final evidence memory.
    max_occupied: static bound on the occluding tokens (see
      :func:`~matisse_jax.episode.run_episode`); default (None) the largest
      real object count times Q, which never drops a token. ``"auto"``: a
      chunk first runs with :data:`AUTO_OCCLUDER_SHARE` of that bound (about
      2.5x faster at Q = 4096); if any of its episodes needed more
      (``EpisodeResult.max_occluders``), the chunk runs again with the full
      bound. No token is ever dropped; the gains are then summed over fewer
      buffer slots, so they may differ from the default in the last float
      bits (and a view choice only on an exact near-tie).
    method: static search method of the receding-horizon planners.
    max_points: static bound on the reconstruction points of the metrics.
    progress: called with the number of episodes done after every chunk.
    scene_names: optional names of the S scenes, stored in the checkpoint
      description.

  Returns:
    A :class:`SweepResult` (the same in every process).

  Raises:
    ValueError: bad input, or the processes do not run the same sweep.
    checkpoint.ProcessCountError: ``resume`` with a checkpoint saved by
      another number of processes.
    processes.ProcessGroupError: a collective failed, most likely because
      another process stopped.
  """
  scenes, configs, planners, seeds = _check_sweep(scenes, configs, planners, seeds, method,
                                                  chunk_size, resume, checkpoint_dir)
  mesh = _mesh(devices)
  num_configs = configs.batch_shape[0]
  shard = process_episodes(num_configs, len(scenes), len(seeds))
  own = process_scenes(num_configs, len(scenes), len(seeds))
  for s in own:
    if scenes[s] is None:
      raise ValueError(f"scenes[{s}] is None, but process {jax.process_index()} plays its "
                       "episodes (see process_scenes)")
  layout = _scene_layout(scenes, own, seeds)
  stacked = stack_scenes([scenes[s] for s in own], num_objects=layout.object_mask.shape[1],
                         num_boxes=layout.num_boxes)
  max_occupied, fallback_bound = _occluder_bounds(layout.object_mask, stacked.num_tokens,
                                                  max_occupied)
  plan = _episode_plan(num_configs, layout, seeds, shard, own, len(planners), chunk_size,
                       mesh.devices.size)
  results = _empty_results(configs, len(planners), plan.shard_size, stacked,
                           keep_memory)
  options = dict(chunk=plan.chunk, keep_memory=bool(keep_memory),
                 max_occupied=int(max_occupied), fallback=fallback_bound, method=method,
                 max_points=max_points)
  fingerprint = _fingerprint(layout.digests, configs, planners, seeds, options)
  _check_processes_agree(fingerprint, mesh.devices.size)
  store, completed = None, 0
  if checkpoint_dir is not None:
    store, completed, results = _open_checkpoint(
        checkpoint_dir, fingerprint, configs, planners, seeds, plan, results, resume,
        max_to_keep, scene_names, progress)
  replicated = PartitionSpec()
  on_mesh = [jax.tree_util.tree_map(lambda leaf: _put(mesh, np.asarray(leaf), replicated), tree)
             for tree in (stacked, configs)]
  fallback_chunks = 0
  try:
    for step in range(completed, plan.total_chunks):
      reran, done = _run_chunk(step, mesh, on_mesh, plan, planners, results,
                               max_occupied=max_occupied, fallback_bound=fallback_bound,
                               method=method, keep_memory=bool(keep_memory),
                               max_points=max_points)
      fallback_chunks += reran
      if store is not None:
        store.save(step + 1, results, total_chunks=plan.total_chunks)
      if progress is not None:
        progress(done)
  finally:
    if store is not None:
      store.close()
  results, fallback_chunks = _gather_results(results, fallback_chunks, plan)
  return _result(results, planners, seeds, layout.starts, layout.object_mask,
                 (num_configs, len(scenes), len(seeds)), fallback_chunks)


def _check_sweep(scenes, configs, planners, seeds, method, chunk_size, resume, checkpoint_dir):
  """The checked scenes (a list of S SceneArrays or None), [C] configurations, planners, seeds."""
  if isinstance(scenes, SceneArrays):
    if np.ndim(scenes.valid) != 2:
      raise ValueError("scenes must be a sequence of SceneArrays or a stacked SceneArrays "
                       "(valid of shape [S, N])")
    scenes = [scene_at(scenes, s) for s in range(np.shape(scenes.valid)[0])]
  else:
    scenes = list(scenes)
    if not scenes:
      raise ValueError("scenes must be a non-empty sequence of SceneArrays")
    for i, arrays in enumerate(scenes):
      if arrays is not None:
        _checks.check_type(f"scenes[{i}]", arrays, SceneArrays)
  _checks.check_type("configs", configs, PlannerConfig)
  if configs.batch_shape == ():
    configs = jax.tree_util.tree_map(lambda leaf: jnp.reshape(leaf, (1,)), configs)
  if len(configs.batch_shape) != 1:
    raise ValueError(f"configs must have float leaves of shape [C], got {configs.batch_shape}")
  planners = tuple(planners)
  if not planners or any(p not in PLANNERS for p in planners):
    raise ValueError(f"planners must be a non-empty sequence of {tuple(PLANNERS)}, got "
                     f"{planners!r}")
  seeds = tuple(seeds)
  if not seeds:
    raise ValueError("seeds must be a non-empty sequence of non-negative ints")
  _checks.check_choice("method", method, METHODS)
  if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) \
      or chunk_size < 1:
    raise ValueError(f"chunk_size must be an int >= 1, got {chunk_size!r}")
  if resume and checkpoint_dir is None:
    raise ValueError("resume=True needs a checkpoint_dir")
  return scenes, configs, planners, seeds


class _SceneLayout(NamedTuple):
  """What every process knows of all S scenes (gathered from the processes that hold them)."""

  object_mask: np.ndarray  # [S, O] bool real objects, O the largest object count
  num_boxes: int | None  # static occluder boxes per scene after padding
  starts: np.ndarray  # [S, K] int32 initial views
  digests: list  # [S] SHA-256 of each scene's arrays


def _scene_layout(scenes, own, seeds) -> _SceneLayout:
  """The layout of all scenes from this process's ``own`` scenes and the other processes'."""
  mine = {}
  for s in own:
    arrays = scenes[s]
    if np.ndim(arrays.valid) != 1:
      raise ValueError(f"scenes[{s}] must be one unbatched scene")
    boxes = arrays.occluder_boxes
    mine[str(s)] = dict(
        mask=[bool(v) for v in np.asarray(arrays.real_objects)],
        boxes=None if boxes is None else int(np.shape(boxes)[0]),
        starts=[initial_view(arrays, seed) for seed in seeds], digest=_tree_digest(arrays),
        statics=[arrays.metric, arrays.grid_size, arrays.token_grid, arrays.num_candidates,
                 arrays.num_samples])
  known = {}
  for index, infos in enumerate(processes.allgather_json(mine)):
    for s, info in infos.items():
      if known.setdefault(int(s), info) != info:
        raise ValueError(f"processes disagree on scenes[{s}] (process {index} holds other "
                         "arrays): every process must build the same scenes")
  infos = [known[s] for s in range(len(scenes))]
  for s, info in enumerate(infos):
    if info["statics"] != infos[0]["statics"]:
      raise ValueError(f"scenes must share metric, grid_size, token_grid, num_candidates and "
                       f"num_samples: scenes[0] has {infos[0]['statics']}, scenes[{s}] "
                       f"has {info['statics']}")
  width = max(len(info["mask"]) for info in infos)
  mask = np.zeros((len(infos), width), bool)
  for s, info in enumerate(infos):
    mask[s, :len(info["mask"])] = info["mask"]
  boxes = [info["boxes"] for info in infos if info["boxes"] is not None]
  return _SceneLayout(object_mask=mask, num_boxes=max(boxes) if boxes else None,
                      starts=np.asarray([info["starts"] for info in infos], np.int32),
                      digests=[info["digest"] for info in infos])


def _check_processes_agree(fingerprint: str, num_devices: int) -> None:
  """Every process runs the same sweep on as many devices (one gather; nothing for one)."""
  seen = processes.allgather_json([fingerprint, num_devices])
  if any(entry != seen[0] for entry in seen):
    raise ValueError(
        f"the {len(seen)} processes do not run the same sweep (grid, planners, seeds, options "
        f"or local device count differ; devices per process: {[e[1] for e in seen]}): run "
        "the same command with the same devices in every process")


def _occluder_bounds(object_mask: np.ndarray, num_tokens: int,
                     max_occupied) -> tuple[int, int | None]:
  """The depth buffer's bound and, for ``"auto"``, the full bound to fall back to.

  ``object_mask``: [S, O] the real objects of every scene of the sweep.
  """
  most_objects = int(object_mask.sum(axis=1).max())
  full_bound = most_objects * num_tokens
  if max_occupied is None:
    return full_bound, None
  if max_occupied == "auto":
    per_object = -(-int(AUTO_OCCLUDER_SHARE * num_tokens) // 64) * 64
    bound = min(full_bound, per_object * most_objects)
    return bound, (full_bound if bound < full_bound else None)
  if isinstance(max_occupied, bool) or not isinstance(max_occupied, (int, np.integer)) \
      or max_occupied < 1:
    raise ValueError(f"max_occupied must be None, 'auto' or an int >= 1, got {max_occupied!r}")
  return int(max_occupied), None


class _EpisodePlan(NamedTuple):
  """Which episodes this process runs in which chunk. E episodes per planner (all
  processes), E_i of them this process's, L = the largest E_i, K seeds, S scenes."""

  config_index: np.ndarray  # [E] int32
  scene_index: np.ndarray  # [E] int32 global scene of each episode
  seed_index: np.ndarray  # [E] int32
  starts: np.ndarray  # [S, K] int32 initial views
  keys: np.ndarray  # [K, 2] PRNG keys
  shard: np.ndarray  # [E_i] this process's episodes (process_episodes)
  shard_size: int  # L: the results of every process are padded to L episodes
  local_scene: np.ndarray  # [S] int32 index of each scene in this process's stack, or -1
  chunk: int  # episodes per compiled call (a multiple of the local device count)
  chunks_per_planner: int
  metrics_batch: int  # reconstructions per call of the metrics program
  total_chunks: int

  @property
  def num_episodes(self) -> int:
    return self.config_index.size

  def chunk_episodes(self, j: int) -> int:
    """The real episodes of this process in its chunk ``j`` of a planner."""
    return int(np.clip(self.shard.size - j * self.chunk, 0, self.chunk))


def _episode_plan(num_configs, layout: _SceneLayout, seeds, shard, own, num_planners,
                  chunk_size, num_devices) -> _EpisodePlan:
  """The (configuration, scene, seed) episodes in C order, this process's shard, its chunks."""
  num_scenes = layout.starts.shape[0]
  keys = np.stack([np.asarray(jax.random.PRNGKey(seed)) for seed in seeds])  # [K, 2]
  grid = np.meshgrid(np.arange(num_configs), np.arange(num_scenes), np.arange(len(seeds)),
                     indexing="ij")
  config_index, scene_index, seed_index = (g.reshape(-1).astype(np.int32) for g in grid)
  count = jax.process_count()
  shard_size = -(-config_index.size // count)
  chunk = min(int(chunk_size), shard_size)
  chunk = -(-chunk // num_devices) * num_devices
  chunks_per_planner = -(-shard_size // chunk)
  local_scene = np.full(num_scenes, -1, np.int32)
  local_scene[own] = np.arange(len(own))
  return _EpisodePlan(
      config_index=config_index, scene_index=scene_index, seed_index=seed_index,
      starts=layout.starts, keys=keys, shard=shard, shard_size=shard_size,
      local_scene=local_scene, chunk=chunk, chunks_per_planner=chunks_per_planner,
      metrics_batch=min(chunk, -(-METRICS_BATCH // num_devices) * num_devices),
      total_chunks=chunks_per_planner * num_planners)


def _empty_results(configs, num_planners, num_episodes, stacked, keep_memory) -> dict:
  """The result arrays [P, L, ...] this process fills (and checkpoints), zeros."""
  # A stacked SceneArrays: every leaf has a leading scene axis, [S, O] object mask.
  num_objects, num_tokens = np.shape(stacked.real_objects)[1], stacked.num_tokens
  budget, depth = configs.budget, configs.memory_depth
  shapes = dict(views=((budget,), np.int32), num_views=((), np.int32),
                chamfer_mm=((num_objects,), np.float32), iou=((num_objects,), np.float32),
                coverage=((num_objects,), np.float32))
  if keep_memory:
    shapes.update(memory_evidence=((num_objects, num_tokens, depth), np.float32),
                  memory_frames=((num_objects, num_tokens, depth), np.int32))
  return {name: np.zeros((num_planners, num_episodes) + shape, dtype)
          for name, (shape, dtype) in shapes.items()}


def _open_checkpoint(checkpoint_dir, fingerprint, configs, planners, seeds,
                     plan: _EpisodePlan, results, resume, max_to_keep, scene_names, progress):
  """The checkpoint store, the chunks already done and this process's results restored."""
  num_scenes = plan.starts.shape[0]
  description = dict(planners=list(planners), seeds=list(seeds),
                     configs=configs.batch_shape[0],
                     scenes=list(scene_names) if scene_names is not None else num_scenes,
                     chunk=plan.chunk, episodes=plan.num_episodes,
                     processes=jax.process_count())
  store = checkpoint_lib.SweepCheckpoint(checkpoint_dir, fingerprint=fingerprint,
                                         description=description, max_to_keep=max_to_keep)
  if store.steps() and not resume:
    store.close()
    raise ValueError(f"checkpoint_dir {store.directory} already holds checkpoints "
                     f"{store.steps()}: pass resume=True or choose an empty directory")
  try:
    restored = store.restore_latest(results) if resume else None
  except ValueError:
    store.close()
    raise
  if restored is None:
    return store, 0, results
  completed, results = restored
  if progress is not None:
    progress(sum(plan.chunk_episodes(step % plan.chunks_per_planner)
                 for step in range(completed)))
  return store, completed, results


def _run_chunk(step: int, mesh, on_mesh, plan: _EpisodePlan, planners, results, *,
               max_occupied, fallback_bound, method, keep_memory,
               max_points) -> tuple[int, int]:
  """Plays this process's chunk ``step`` and writes its views and metrics into ``results``.

  Returns:
    ``(reran, episodes)``: 1 when ``max_occupied="auto"`` had to rerun the chunk
    with the full buffer (else 0), and the number of real episodes it played.
  """
  stacked_on_mesh, configs_on_mesh = on_mesh
  p, j = divmod(step, plan.chunks_per_planner)
  positions = np.arange(j * plan.chunk, (j + 1) * plan.chunk)  # into this process's shard
  real = positions < plan.shard.size
  if not real.any():  # a shorter shard: nothing left to play in this chunk
    return 0, 0
  positions = np.where(real, positions, 0)
  episodes = plan.shard[positions]
  batch = PartitionSpec(BATCH_AXIS)
  seeds = plan.seed_index[episodes]
  starts = plan.starts[plan.scene_index[episodes], seeds]
  scenes = plan.local_scene[plan.scene_index[episodes]]
  inputs = (stacked_on_mesh, configs_on_mesh, _put(mesh, plan.config_index[episodes], batch),
            _put(mesh, scenes, batch), _put(mesh, starts, batch),
            _put(mesh, plan.keys[seeds], batch))
  out = _get(_compiled_plan(mesh, planners[p], max_occupied, method, keep_memory)(*inputs))
  reran = 0
  if fallback_bound is not None and np.any(out["max_occluders"][real] > max_occupied):
    out = _get(_compiled_plan(mesh, planners[p], fallback_bound, method, keep_memory)(*inputs))
    reran = 1
  out.pop("max_occluders")
  carved, acquired = out.pop("carved")[real], out.pop("acquired")[real]
  out.update(_chunk_metrics(mesh, stacked_on_mesh, scenes[real], carved, acquired, max_points,
                            plan.metrics_batch))
  for name in results:
    values = out[name]
    results[name][p, positions[real]] = values if name in _METRIC_NAMES else values[real]
  return reran, int(real.sum())


def _gather_results(results: dict, fallback_chunks: int, plan: _EpisodePlan):
  """The [P, E, ...] results of all processes (one gather) and their fallback chunks."""
  gathered = processes.allgather_arrays(
      dict(results, fallback_chunks=np.asarray([fallback_chunks], np.int32)))
  count = gathered["fallback_chunks"].shape[0]
  num_scenes, num_seeds = plan.starts.shape
  num_configs = plan.num_episodes // (num_scenes * num_seeds)
  merged = {}
  for name, value in results.items():
    merged[name] = np.zeros((value.shape[0], plan.num_episodes) + value.shape[2:], value.dtype)
    for index in range(count):
      episodes = process_episodes(num_configs, num_scenes, num_seeds, count, index)
      merged[name][:, episodes] = gathered[name][index][:, :episodes.size]
  return merged, int(gathered["fallback_chunks"].sum())


def _result(results, planners, seeds, starts, object_mask, grid,
            fallback_chunks: int) -> SweepResult:
  shaped = {name: value.reshape((len(planners),) + grid + value.shape[2:])
            for name, value in results.items()}
  object_metrics = ReconstructionMetrics(**{name: shaped[name] for name in _METRIC_NAMES})
  mask = object_mask[None, None, :, None, :]  # [1, 1, S, 1, O]
  count = np.maximum(mask.sum(axis=-1), 1)

  def mean(values):
    return (np.where(mask, values, 0.0).sum(axis=-1) / count).astype(np.float32)

  metrics = ReconstructionMetrics(**{name: mean(shaped[name]) for name in _METRIC_NAMES})
  memory = None
  if "memory_evidence" in shaped:
    memory = EvidenceMemory(evidence=shaped["memory_evidence"], frames=shaped["memory_frames"])
  return SweepResult(views=shaped["views"], num_views=shaped["num_views"], initial_views=starts,
                     object_metrics=object_metrics, metrics=metrics, object_mask=object_mask,
                     memory=memory, planners=tuple(planners), seeds=tuple(seeds),
                     fallback_chunks=fallback_chunks)


def summary(result: SweepResult) -> dict[str, np.ndarray]:
  """Mean metrics of each planner and configuration over scenes and seeds.

  Args:
    result: a :class:`SweepResult`.

  Returns:
    name -> [P, C] float64 arrays for ``chamfer_mm``, ``iou``, ``coverage``.
  """
  return {name: np.asarray(getattr(result.metrics, name), np.float64).mean(axis=(2, 3))
          for name in _METRIC_NAMES}
