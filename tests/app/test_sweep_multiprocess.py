"""``matisse sweep`` across processes (``jax.distributed`` on local processes, gloo).

Subprocesses on free local ports run one small sweep (2 scenes x 2
configurations x 2 seeds, exact buffer), against the 1-process run of this
test process:

* 2 processes x 2 forced host devices (Matisse-G) give the JSON (views,
  metrics) of the 1-process run, bit for bit; only process 0 writes it;
* process 1 of 2 (1 device each) is SIGKILLed after its first checkpoint:
  process 0 exits non-zero with one message, every checkpoint step left is
  complete or a temporary directory, and a 2-process ``--resume`` gives the
  JSON of the 1-process run (this is the 2 processes x 1 device check: its
  episodes were played by the killed run and the resumed one);
* a 1-process ``--resume`` of that 2-process checkpoint exits with code 2
  and one message, writing nothing.

The kill and resume runs use the random planner, which compiles faster
than Matisse-G (every process but process 0 compiles anew: JAX's
persistent cache is written by process 0 only and keyed by device); the
assembly of the configuration axis is checked by the Matisse-G run. The
process group itself (arguments, variables, SLURM, Open MPI) and the split
of the episodes are checked in this process.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from matisse_jax.app import sweep_command
from matisse_jax.sim import processes
from matisse_jax.sim import sweep as sweep_lib

ROOT = Path(__file__).resolve().parents[2]
PLANNERS = ("matisse-g", "random")
SWEEP = ["--mesh", "030_fork", "--mesh", "013_apple", "--grid", "alpha=0.1,1", "--seeds", "0,1",
         "--chunk-size", "1", "--resolution", "64", "--grid-size", "32", "--token-grid", "8",
         "--samples", "256", "--budget", "3", "--horizon", "1", "--exact-buffer",
         "--no-progress"]
STEPS = 4  # chunks per process with 1 device each: 8 episodes / 2 processes / chunks of 1
TIMEOUT = 240  # seconds for one run of the processes (compiling on a loaded 2-core machine)
_GROUP_VARIABLES = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID",
                    "SLURM_JOB_ID", "OMPI_MCA_orte_hnp_uri")


def _in_this_process(argv) -> int:
  """``matisse sweep`` in this process, as one process whatever the environment says."""
  with pytest.MonkeyPatch.context() as patch:
    for name in _GROUP_VARIABLES:
      patch.delenv(name, raising=False)
    return sweep_command.main(argv)


def _free_port() -> int:
  with socket.socket() as sock:
    sock.bind(("127.0.0.1", 0))
    return sock.getsockname()[1]


def _env(devices: int) -> dict:
  env = {name: value for name, value in os.environ.items() if name not in _GROUP_VARIABLES}
  devices_flag = f"--xla_force_host_platform_device_count={devices}"
  env.update(PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")])),
             XLA_FLAGS=" ".join(filter(None, [env.get("XLA_FLAGS"), devices_flag])),
             JAX_PLATFORMS="cpu")
  return env


def _start(directory: Path, cache: Path, *extra, processes=2, devices=1, progress=False):
  """Starts the processes of one sweep; their output goes to files in ``directory``."""
  directory.mkdir(parents=True, exist_ok=True)
  group = []
  port = _free_port()
  sweep = [arg for arg in SWEEP if arg != "--no-progress"] if progress else SWEEP
  for index in range(processes):
    argv = [sys.executable, "-m", "matisse_jax.app.sweep_command", *sweep, "--compile-cache",
            str(cache), "--json", str(directory / "out.json"), *extra]
    if processes > 1:
      argv += ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes),
               "--process-id", str(index), "--heartbeat-timeout", "10"]
    with open(directory / f"{index}.out", "w") as out, open(directory / f"{index}.err", "w") as err:
      group.append(subprocess.Popen(argv, cwd=ROOT, env=_env(devices), stdout=out, stderr=err))
  return group


def _wait(group, directory: Path) -> list[int]:
  """The exit codes of the processes; kills them all if one runs past TIMEOUT."""
  deadline = time.monotonic() + TIMEOUT
  try:
    return [process.wait(timeout=max(1.0, deadline - time.monotonic())) for process in group]
  except subprocess.TimeoutExpired:
    raise AssertionError(f"a process ran past {TIMEOUT} s: {_errors(directory)}") from None
  finally:
    for process in group:
      if process.poll() is None:
        process.kill()
        process.wait()


def _errors(directory: Path) -> str:
  return "\n".join(f"--- {path.name}\n{path.read_text()[-2000:]}"
                   for path in sorted(directory.glob("*.err")))


def _runs(path: Path, planner: str) -> dict:
  """The runs and summary of one planner in a ``matisse sweep`` JSON."""
  payload = json.loads(path.read_text())
  return {part: [entry for entry in payload[part] if entry["planner"] == planner]
          for part in ("runs", "summary")}


def _complete_steps(checkpoint: Path) -> list[int]:
  return sorted(int(p.name) for p in checkpoint.iterdir() if p.name.isdigit()) \
      if checkpoint.is_dir() else []


def _kill_and_resume(base: Path, cache: Path, record: dict) -> None:
  """The 2 x 1 runs of the random planner: process 1 SIGKILLed once a checkpoint step is
  complete, then both processes again with ``--resume``; what happened goes to ``record``."""
  killed, checkpoint, resumed = base / "killed", base / "checkpoint", base / "resumed"
  options = ("--planners", PLANNERS[1], "--checkpoint", str(checkpoint))
  group = _start(killed, cache, *options)
  deadline = time.monotonic() + TIMEOUT
  while not _complete_steps(checkpoint) and time.monotonic() < deadline \
      and all(process.poll() is None for process in group):
    time.sleep(0.02)
  record["steps_at_kill"] = _complete_steps(checkpoint)
  group[1].send_signal(signal.SIGKILL)
  record["killed_codes"] = _wait(group, killed)
  record["left_after_kill"] = sorted(p.name for p in checkpoint.iterdir())
  record["resumed_codes"] = _wait(_start(resumed, cache, *options, "--resume"), resumed)
  record.update(killed=killed, checkpoint=checkpoint, resumed=resumed)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  """The 1-process reference and the multi-process runs, sharing one compilation cache.

  The 2 x 2 run, the kill and resume runs (in a thread) and the reference
  (in this process) overlap: most of their time is start-up and
  compilation, which leaves a 2-core machine partly idle one after the other.
  """
  base = tmp_path_factory.mktemp("multiprocess")
  cache = base / "cache"
  sharded = base / "sharded"
  sharded_group = _start(sharded, cache, "--planners", PLANNERS[0], devices=2, progress=True)
  record = {}
  faults = threading.Thread(target=_kill_and_resume, args=(base, cache, record))
  faults.start()
  # Meanwhile the reference in this process (1 device, no distributed runtime).
  reference = base / "reference"
  reference.mkdir()
  try:
    code = _in_this_process([*SWEEP, "--planners", ",".join(PLANNERS),
                             "--no-compile-cache", "--json", str(reference / "out.json")])
    assert code == 0
    assert _wait(sharded_group, sharded) == [0, 0], _errors(sharded)
  finally:
    faults.join()
  assert "resumed_codes" in record, "the kill and resume runs failed (see the log above)"
  return dict(record, reference=reference, sharded=sharded)


def test_two_processes_with_two_devices_each_equal_one_process(runs):
  reference, sharded = runs["reference"], runs["sharded"]
  expected = _runs(reference / "out.json", PLANNERS[0])
  assert len(expected["runs"]) == 8 and len({str(r["views"]) for r in expected["runs"]}) > 1
  assert _runs(sharded / "out.json", PLANNERS[0]) == expected
  assert (sharded / "out.png").is_file()
  # Process 0 alone writes, prints the table and shows progress bars.
  assert "wrote" in (sharded / "0.out").read_text()
  assert "wrote" not in (sharded / "1.out").read_text()
  assert "episodes of process 0 (of 2)" in (sharded / "0.err").read_text()
  assert "%|" not in (sharded / "1.err").read_text()


def test_a_killed_process_stops_the_other_and_resume_equals_an_uninterrupted_run(runs):
  killed = runs["killed"]
  assert runs["steps_at_kill"] and max(runs["steps_at_kill"]) < STEPS, runs["steps_at_kill"]
  code = runs["killed_codes"][0]
  assert runs["killed_codes"][1] == -signal.SIGKILL
  assert code != 0, _errors(killed)
  error = (killed / "0.err").read_text()
  # Either the sweep's message (a collective failed) or JAX's heartbeat ending the process.
  assert (code == 1 and error.count("matisse sweep: error:") == 1
          and "--resume" in error) or "another task died" in error, error[-3000:]
  assert not (killed / "out.json").exists()
  # Every step left is complete (orbax renamed it) or a temporary directory, never loaded.
  for name in runs["left_after_kill"]:
    assert name.isdigit() or "orbax-checkpoint-tmp" in name, runs["left_after_kill"]
  assert runs["resumed_codes"] == [0, 0], _errors(runs["resumed"])
  assert _runs(runs["resumed"] / "out.json", PLANNERS[1]) == \
      _runs(runs["reference"] / "out.json", PLANNERS[1])
  assert _complete_steps(runs["checkpoint"])[-1] == STEPS


def test_resuming_with_another_process_count_exits_2_with_one_message(runs, tmp_path, capsys):
  code = _in_this_process([*SWEEP, "--planners", PLANNERS[1], "--no-compile-cache", "--json",
                           str(tmp_path / "out.json"), "--checkpoint", str(runs["checkpoint"]),
                           "--resume"])
  err = capsys.readouterr().err
  assert code == 2, err
  assert err.count("error") == 1 and "saved by 2 process" in err and "runs 1" in err, err
  assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("count", [1, 2, 3, 8])
def test_the_processes_split_every_planner_s_episodes_scene_by_scene(count):
  num_configs, num_scenes, num_seeds = 2, 4, 2
  blocks = [sweep_lib.process_episodes(num_configs, num_scenes, num_seeds, count, i)
            for i in range(count)]
  assert sorted(np.concatenate(blocks).tolist()) == list(range(16))
  assert max(b.size for b in blocks) - min(b.size for b in blocks) <= 1
  for i, block in enumerate(blocks):
    _, scenes, _ = np.unravel_index(block, (num_configs, num_scenes, num_seeds))
    assert sweep_lib.process_scenes(num_configs, num_scenes, num_seeds, count, i) == \
        sorted(set(scenes.tolist()))
  with pytest.raises(ValueError, match="at most 16 processes"):
    sweep_lib.process_episodes(num_configs, num_scenes, num_seeds, 17, 0)


_SLURM = dict(SLURM_JOB_ID="7", SLURM_STEP_NODELIST="node[01-02]", SLURM_NTASKS="2",
              SLURM_PROCID="1", SLURM_LOCALID="0")


@pytest.mark.parametrize("arguments, environ, expected", [
    (("h:1", 2, 1), {}, ("h:1", 2, 1, "arguments")),
    (("h:1", 1, 0), {}, None),
    ((None, None, None), {}, None),
    ((None, None, None), dict(JAX_COORDINATOR_ADDRESS="10.0.0.1:1234", JAX_NUM_PROCESSES="3",
                              JAX_PROCESS_ID="2"), ("10.0.0.1:1234", 3, 2, "JAX_* variables")),
    ((None, None, None), _SLURM, (None, 2, 1, "SLURM")),
    ((None, None, None), dict(OMPI_MCA_orte_hnp_uri="x", OMPI_COMM_WORLD_SIZE="4",
                              OMPI_COMM_WORLD_RANK="3"), (None, 4, 3, "Open MPI")),
    (("h:1", 2, 0), _SLURM, ("h:1", 2, 0, "arguments")),
])
def test_the_process_group_comes_from_arguments_then_variables_then_the_cluster(
    arguments, environ, expected):
  group = processes.process_group(*arguments, environ=environ)
  assert (group if group is None else tuple(group)) == expected


@pytest.mark.parametrize("arguments, environ, message", [
    (("h:1", 2, None), {}, "go together"),
    (("h", 2, 0), {}, "HOST:PORT"),
    (("h:1", 2, 2), {}, r"--process-id must be in \[0, 2\)"),
    ((None, None, None), dict(JAX_NUM_PROCESSES="2"), "set all of"),
    ((None, None, None), dict(JAX_COORDINATOR_ADDRESS="h:1", JAX_NUM_PROCESSES="two",
                              JAX_PROCESS_ID="0"), "must be ints"),
])
def test_a_malformed_process_group_is_refused_with_one_message(arguments, environ, message):
  with pytest.raises(ValueError, match=message):
    processes.process_group(*arguments, environ=environ)
