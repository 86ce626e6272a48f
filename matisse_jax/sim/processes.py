"""The process group of a multi-process sweep, and the few collectives a sweep needs.

A sweep over several processes (one machine or many) runs the same command
in every process. The group comes from, in this order:

1. explicit values (``matisse sweep --coordinator HOST:PORT --num-processes N
   --process-id I``);
2. the variables ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES`` and
   ``JAX_PROCESS_ID`` (all three);
3. a SLURM job step (``srun``; ``SLURM_NTASKS`` > 1) or an Open MPI launch
   (``mpirun``; ``OMPI_COMM_WORLD_SIZE`` > 1): JAX detects the coordinator
   itself, as in ``jax.distributed.initialize()``.

Otherwise the sweep runs in one process. :func:`initialize` joins the group
with ``jax.distributed.initialize`` (CPU collectives over gloo), before any
JAX computation. A collective that fails because another process stopped
raises :class:`ProcessGroupError`; JAX's heartbeat (``heartbeat_timeout``)
ends a process whose peer stopped sending heartbeats, so no process waits
forever.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping
from typing import NamedTuple

import jax
import numpy as np

COORDINATOR_ENV = "JAX_COORDINATOR_ADDRESS"
NUM_PROCESSES_ENV = "JAX_NUM_PROCESSES"
PROCESS_ID_ENV = "JAX_PROCESS_ID"
DEFAULT_HEARTBEAT_TIMEOUT = 100  # seconds, JAX's default
_SLURM = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID",
          "SLURM_LOCALID")
_OMPI_URI, _OMPI_SIZE, _OMPI_RANK = ("OMPI_MCA_orte_hnp_uri", "OMPI_COMM_WORLD_SIZE",
                                     "OMPI_COMM_WORLD_RANK")


class ProcessGroup(NamedTuple):
  """Which process of how many, and where the coordinator is.

  Attributes:
    coordinator: ``HOST:PORT`` of process 0's coordinator; None lets JAX
      detect it (SLURM, Open MPI).
    num_processes: N >= 2.
    process_id: I in [0, N).
    source: where the group came from (for messages).
  """

  coordinator: str | None
  num_processes: int
  process_id: int
  source: str


class ProcessGroupError(RuntimeError):
  """A collective across the processes failed: another process probably stopped."""


def _check_address(name: str, address: str) -> str:
  host, sep, port = str(address).rpartition(":")
  if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
    raise ValueError(f"{name} must look like HOST:PORT, got {address!r}")
  return str(address)


def _check_group(names: tuple[str, str], num_processes, process_id) -> tuple[int, int]:
  count_name, id_name = names
  try:
    count, index = int(num_processes), int(process_id)
  except (TypeError, ValueError):
    raise ValueError(f"{count_name} and {id_name} must be ints, got {num_processes!r} and "
                     f"{process_id!r}") from None
  if count < 1:
    raise ValueError(f"{count_name} must be >= 1, got {count}")
  if not 0 <= index < count:
    raise ValueError(f"{id_name} must be in [0, {count}), got {index}")
  return count, index


def process_group(coordinator: str | None = None, num_processes: int | None = None,
                  process_id: int | None = None,
                  environ: Mapping[str, str] | None = None) -> ProcessGroup | None:
  """The process group from explicit values, else from the environment.

  Args:
    coordinator, num_processes, process_id: all three or none.
    environ: the environment; default ``os.environ``.

  Returns:
    A :class:`ProcessGroup`, or None for a single process (no group, or a
    group of one).

  Raises:
    ValueError: a value is malformed, or only some of the three are given.
  """
  environ = os.environ if environ is None else environ
  explicit = (coordinator, num_processes, process_id)
  if any(value is not None for value in explicit):
    if any(value is None for value in explicit):
      raise ValueError("--coordinator, --num-processes and --process-id go together: give "
                       "all three or none")
    count, index = _check_group(("--num-processes", "--process-id"), num_processes, process_id)
    group = ProcessGroup(_check_address("--coordinator", coordinator), count, index,
                         "arguments")
    return group if count > 1 else None
  variables = (COORDINATOR_ENV, NUM_PROCESSES_ENV, PROCESS_ID_ENV)
  given = [name for name in variables if environ.get(name)]
  cluster = _cluster_group(environ)
  if given and not (given == [COORDINATOR_ENV] and cluster is not None):
    if len(given) != 3:
      raise ValueError(f"set all of {', '.join(variables)} or none; only {', '.join(given)} "
                       "is set")
    count, index = _check_group(variables[1:], environ[NUM_PROCESSES_ENV],
                                environ[PROCESS_ID_ENV])
    group = ProcessGroup(_check_address(COORDINATOR_ENV, environ[COORDINATOR_ENV]), count,
                         index, "JAX_* variables")
    return group if count > 1 else None
  return cluster


def _cluster_group(environ: Mapping[str, str]) -> ProcessGroup | None:
  """A SLURM job step or Open MPI launch of several processes, as JAX detects them."""
  if all(name in environ for name in _SLURM):
    count, index = _check_group(("SLURM_NTASKS", "SLURM_PROCID"), environ["SLURM_NTASKS"],
                                environ["SLURM_PROCID"])
    return ProcessGroup(None, count, index, "SLURM") if count > 1 else None
  if _OMPI_URI in environ and _OMPI_SIZE in environ and _OMPI_RANK in environ:
    count, index = _check_group((_OMPI_SIZE, _OMPI_RANK), environ[_OMPI_SIZE],
                                environ[_OMPI_RANK])
    return ProcessGroup(None, count, index, "Open MPI") if count > 1 else None
  return None


def initialize(group: ProcessGroup, *,
               heartbeat_timeout: int = DEFAULT_HEARTBEAT_TIMEOUT) -> None:
  """Joins ``group`` (``jax.distributed.initialize``); call it before any JAX computation.

  CPU collectives go over gloo, so that CPU-only processes can gather. A
  process that is already initialized is left as it is.

  Raises:
    ProcessGroupError: the group cannot be joined (JAX already ran a
      computation, or the coordinator cannot be reached in time).
  """
  if jax.distributed.is_initialized():
    return
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  try:
    jax.distributed.initialize(coordinator_address=group.coordinator,
                               num_processes=group.num_processes,
                               process_id=group.process_id,
                               heartbeat_timeout_seconds=int(heartbeat_timeout))
  except Exception as error:  # RuntimeError, XlaRuntimeError (deadline exceeded), ...
    raise ProcessGroupError(
        f"process {group.process_id} of {group.num_processes} (from {group.source}) cannot "
        f"join the process group at {group.coordinator or 'the detected coordinator'}: "
        f"{_first_line(error)}") from error


def _first_line(error: BaseException) -> str:
  text = str(error).strip().splitlines()
  return f"{type(error).__name__}: {text[0] if text else ''}"


@contextlib.contextmanager
def collective(what: str):
  """Turns a failure inside a collective of several processes into :class:`ProcessGroupError`."""
  if jax.process_count() == 1:
    yield
    return
  try:
    yield
  except ProcessGroupError:
    raise
  except Exception as error:
    raise ProcessGroupError(
        f"process {jax.process_index()} of {jax.process_count()}: {what} failed, most likely "
        f"because another process stopped ({_first_line(error)})") from error


def allgather_json(value) -> list:
  """Every process's JSON-able ``value``, in process order (``[value]`` for one process)."""
  if jax.process_count() == 1:
    return [value]
  from jax.experimental import multihost_utils  # noqa: PLC0415

  data = np.frombuffer(json.dumps(value, sort_keys=True).encode(), np.uint8)
  with collective("gathering the processes' descriptions"):
    lengths = np.asarray(multihost_utils.process_allgather(np.asarray([data.size], np.int32)))
    padded = np.zeros(int(lengths.max()), np.uint8)
    padded[:data.size] = data
    gathered = np.asarray(multihost_utils.process_allgather(padded))
  return [json.loads(row[:int(n)].tobytes()) for row, n in zip(gathered, lengths.reshape(-1))]


def allgather_arrays(tree):
  """A pytree of host arrays gathered from every process: each leaf gets a leading [N] axis."""
  if jax.process_count() == 1:
    return jax.tree_util.tree_map(lambda leaf: np.asarray(leaf)[None], tree)
  from jax.experimental import multihost_utils  # noqa: PLC0415

  with collective("gathering the results"):
    gathered = multihost_utils.process_allgather(tree)
  return jax.tree_util.tree_map(np.asarray, gathered)
