"""Checkpoint and resume of a sweep with orbax-checkpoint.

A sweep (:func:`matisse_jax.sim.sweep.sweep`) saves its state after every
chunk: the result arrays of every process so far (filled for the completed
chunks) and a small JSON record. Layout of the (absolute) directory::

  DIR/
    <step>/             one orbax step per saved state; step = completed chunks
      state/            the result arrays (orbax StandardSave, OCDBT), [P, N * L, ...]:
                        process i's L episodes at [i * L, (i + 1) * L)
      meta/metadata     JSON: fingerprint, completed_chunks, total_chunks,
                        description (grid, scenes, planners, seeds, chunk size),
                        processes (N), digests (SHA-256 of each process's arrays)
    <step>.orbax-checkpoint-tmp-*   a save in progress (never loaded)

With N processes (``jax.distributed``), every process writes its own shard
of the global arrays and orbax's multi-process checkpointing renames the
step into place only after every process has finished writing (process 0
writes the JSON record). A checkpoint resumes only with the process count
that saved it (:class:`ProcessCountError` otherwise): the shards are the
processes' episodes.

Orbax writes each step into a temporary directory and renames it when the
save is complete, so a process killed mid-save leaves only a temporary
directory, which is ignored: the run resumes from the last complete step.
Each save is waited for before the next chunk runs, and the last
``max_to_keep`` steps are kept.

Loading checks that the checkpoint belongs to the same sweep (the
fingerprint of the configurations, scenes, planners, seeds and options) and
that its arrays are intact (their digest); either failure raises a
``ValueError`` and deletes nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from matisse_jax.sim import processes

DEFAULT_MAX_TO_KEEP = 2
_PROCESS_AXIS = "processes"


class ProcessCountError(ValueError):
  """The checkpoint was saved by another number of processes than this sweep runs."""


def _process_mesh() -> Mesh:
  """One device of every process, in process order: process i holds shard i."""
  firsts = {}
  for device in sorted(jax.devices(), key=lambda d: d.id):
    firsts.setdefault(device.process_index, device)
  return Mesh(np.asarray([firsts[i] for i in range(jax.process_count())], dtype=object),
              (_PROCESS_AXIS,))


def array_digest(arrays: Mapping[str, np.ndarray]) -> str:
  """SHA-256 (hex) of named arrays: names, dtypes, shapes and bytes, in name order."""
  digest = hashlib.sha256()
  for name in sorted(arrays):
    value = np.ascontiguousarray(arrays[name])
    digest.update(f"{name}:{value.dtype.str}:{value.shape};".encode())
    digest.update(value.tobytes())
  return digest.hexdigest()


class SweepCheckpoint:
  """The checkpoint directory of one sweep (an orbax ``CheckpointManager``).

  Args:
    directory: path of the checkpoint directory (made absolute; created).
    fingerprint: identifies the sweep; a checkpoint with another one is
      refused.
    description: JSON-able summary of the sweep, stored with each step and
      shown when a checkpoint is refused.
    max_to_keep: number of most recent steps kept (>= 1).
  """

  def __init__(self, directory, *, fingerprint: str, description: Mapping,
               max_to_keep: int = DEFAULT_MAX_TO_KEEP):
    import orbax.checkpoint as ocp  # imported here: only sweeps with a checkpoint need it

    if isinstance(max_to_keep, bool) or not isinstance(max_to_keep, int) or max_to_keep < 1:
      raise ValueError(f"max_to_keep must be an int >= 1, got {max_to_keep!r}")
    self.directory = Path(os.path.abspath(os.fspath(directory)))
    if self.directory.exists() and not self.directory.is_dir():
      raise ValueError(f"checkpoint directory {self.directory} is not a directory")
    self.fingerprint = fingerprint
    self.description = dict(description)
    self._ocp = ocp
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                           enable_async_checkpointing=False)
    self._manager = ocp.CheckpointManager(self.directory, options=options)
    self._sharding = NamedSharding(_process_mesh(), PartitionSpec(None, _PROCESS_AXIS))

  def _global_shape(self, local_shape) -> tuple:
    """[P, L, ...] of one process -> [P, N * L, ...] of all."""
    return (local_shape[0], jax.process_count() * local_shape[1]) + tuple(local_shape[2:])

  def steps(self) -> list[int]:
    """The complete saved steps, oldest first."""
    return sorted(self._manager.all_steps())

  def _latest_meta(self):
    """``(step, path, metadata)`` of the latest complete step, or None."""
    step = self._manager.latest_step()
    if step is None:
      return None
    where = self.directory / str(step)
    try:
      meta = self._manager.restore(
          step, args=self._ocp.args.Composite(meta=self._ocp.args.JsonRestore()))
      return step, where, dict(meta.meta)
    except Exception as error:  # orbax and tensorstore raise many kinds
      raise ValueError(f"checkpoint {where} is corrupt: its metadata cannot be read "
                       f"({type(error).__name__}: {error})") from error

  @staticmethod
  def _check_process_count(where, meta) -> None:
    saved_by, count = int(meta.get("processes", 1)), jax.process_count()
    if saved_by != count:
      raise ProcessCountError(
          f"checkpoint {where} was saved by {saved_by} process(es) and this sweep runs "
          f"{count}: a sweep resumes only with the process count that saved it; resume with "
          f"{saved_by} process(es) or start over in an empty checkpoint directory")

  def check_process_count(self) -> None:
    """Raises :class:`ProcessCountError` when the latest step was saved by another
    number of processes (nothing to check without a step)."""
    latest = self._latest_meta()
    if latest is not None:
      self._check_process_count(latest[1], latest[2])

  def restore_latest(self, template: Mapping[str, np.ndarray]):
    """The latest complete state of this process's shard, checked against this sweep.

    Args:
      template: name -> [P, L, ...] array of this process's shapes and dtypes.

    Returns:
      ``None`` when no step is saved, else ``(completed_chunks, arrays)``
      with ``arrays`` a dict of numpy arrays like ``template``.

    Raises:
      ProcessCountError: it was saved by another number of processes.
      ValueError: the checkpoint belongs to another sweep, or it cannot be
        read, or its arrays do not match their digest.
    """
    ocp = self._ocp
    latest = self._latest_meta()
    if latest is None:
      return None
    step, where, meta = latest
    self._check_process_count(where, meta)
    if meta.get("fingerprint") != self.fingerprint:
      raise ValueError(
          f"checkpoint {where} belongs to another sweep (different grid, scenes, planners, "
          f"seeds or chunk size): saved {json.dumps(meta.get('description'))}, this sweep "
          f"{json.dumps(self.description)}")
    template = {name: np.zeros(value.shape, value.dtype) for name, value in template.items()}
    abstract = {name: jax.ShapeDtypeStruct(self._global_shape(value.shape), value.dtype,
                                           sharding=self._sharding)
                for name, value in template.items()}
    try:
      restored = self._manager.restore(
          step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
      arrays = {name: np.array(value.addressable_data(0))  # writable
                for name, value in dict(restored.state).items()}
    except Exception as error:
      raise ValueError(f"checkpoint {where} is corrupt: its arrays cannot be read "
                       f"({type(error).__name__}: {error})") from error
    for name, value in template.items():
      if name not in arrays or arrays[name].shape != value.shape or \
          arrays[name].dtype != value.dtype:
        raise ValueError(f"checkpoint {where} is corrupt: array {name!r} is missing or has "
                         f"the wrong shape or dtype")
    digests = meta.get("digests") or []
    if len(digests) != jax.process_count() or array_digest(arrays) != digests[jax.process_index()]:
      raise ValueError(f"checkpoint {where} is corrupt: its arrays do not match their digest")
    completed = meta.get("completed_chunks")
    if completed != step:
      raise ValueError(f"checkpoint {where} is corrupt: it records {completed} completed "
                       f"chunks at step {step}")
    return step, arrays

  def save(self, completed_chunks: int, arrays: Mapping[str, np.ndarray], *,
           total_chunks: int) -> None:
    """Saves the state after ``completed_chunks`` chunks and waits until it is written.

    Every process calls it with its own [P, L, ...] arrays; the step is
    complete once all of them have written theirs.

    Raises:
      ProcessGroupError: another process stopped during the save (the
        step stays a temporary directory, never loaded).
    """
    ocp = self._ocp
    arrays = {name: np.asarray(value) for name, value in arrays.items()}
    digests = processes.allgather_json(array_digest(arrays))
    meta = dict(fingerprint=self.fingerprint, completed_chunks=int(completed_chunks),
                total_chunks=int(total_chunks), description=self.description,
                processes=jax.process_count(), digests=digests)
    state = {name: jax.make_array_from_process_local_data(
        self._sharding, value, self._global_shape(value.shape))
             for name, value in arrays.items()}
    with processes.collective(f"saving checkpoint step {completed_chunks}"):
      self._manager.save(int(completed_chunks), args=ocp.args.Composite(
          state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)), force=True)
      self._manager.wait_until_finished()

  def close(self) -> None:
    with processes.collective("closing the checkpoint"):
      self._manager.wait_until_finished()
      self._manager.close()


def check_process_count(directory) -> None:
  """Raises :class:`ProcessCountError` when ``directory``'s latest step was saved by
  another number of processes than this run has (a cheap check before a resumed
  sweep builds its scenes; nothing happens when the directory does not exist or
  holds no step)."""
  if not Path(directory).is_dir():
    return
  store = SweepCheckpoint(directory, fingerprint="", description={})
  try:
    store.check_process_count()
  finally:
    store.close()
