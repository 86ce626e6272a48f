"""Checkpoint and resume: a sweep killed with SIGKILL at random points and
resumed equals an uninterrupted run (views, memory, metrics); partial saves
are never loaded; corrupt or mismatched checkpoints raise ValueError and
delete nothing; a directory holding checkpoints is not overwritten."""

import hashlib
import os
import random
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from matisse_jax.sim import sweep as sweep_lib
from matisse_jax.sim.checkpoint import SweepCheckpoint, array_digest
from tests.sim import test_sweep as t

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CHUNK = 2  # 16 episodes in 8 chunks
PLANNERS = t.PLANNERS[:1]

_WORKER = textwrap.dedent("""
    import pickle, sys, time
    from matisse_jax.sim import sweep as sweep_lib
    from tests.sim import test_sweep as t
    sweep_lib.enable_compilation_cache(sys.argv[2])
    configs, _ = sweep_lib.config_grid(t._base(), **t.GRID)
    def progress(count):
      print(count, flush=True)
      time.sleep(0.1)
    with open(sys.argv[3], "rb") as stream:
      scenes = pickle.load(stream)
    sweep_lib.sweep(scenes, configs, planners=t.PLANNERS[:1], seeds=t.SEEDS,
                    chunk_size=2, keep_memory=True, checkpoint_dir=sys.argv[1], resume=True,
                    progress=progress)
    print("finished", flush=True)
""")


def _sweep(directory, *, grid=None, resume=True):
  configs, _ = sweep_lib.config_grid(t._base(), **(grid or t.GRID))
  return sweep_lib.sweep(t._scenes(), configs, planners=PLANNERS, seeds=t.SEEDS,
                         chunk_size=CHUNK, keep_memory=True, checkpoint_dir=directory,
                         resume=resume)


def _assert_same(result, expected):
  np.testing.assert_array_equal(result.views, expected.views)
  np.testing.assert_array_equal(result.num_views, expected.num_views)
  np.testing.assert_array_equal(result.memory.evidence, expected.memory.evidence)
  np.testing.assert_array_equal(result.memory.frames, expected.memory.frames)
  for name in t.METRICS:
    np.testing.assert_array_equal(getattr(result.object_metrics, name),
                                  getattr(expected.object_metrics, name))


def _kill_after(directory, cache, scenes, lines: int, delay: float) -> list[int]:
  """Runs the worker, SIGKILLs it ``delay`` s after its ``lines``-th progress line."""
  worker = subprocess.Popen([sys.executable, "-c", _WORKER, str(directory), str(cache), str(scenes)],
                            cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT),
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
  counts = []
  try:
    while len(counts) < lines:
      line = worker.stdout.readline()
      assert line and line.strip() != "finished", f"worker ended early after {counts}"
      counts.append(int(line))
    time.sleep(delay)
    worker.send_signal(signal.SIGKILL)
    worker.wait(timeout=60)
  finally:
    if worker.poll() is None:
      worker.kill()
      worker.wait()
  assert worker.returncode == -signal.SIGKILL, f"worker was not killed: {counts}"
  return counts


@pytest.fixture(scope="module")
def killed_and_resumed(tmp_path_factory):
  """A sweep killed twice at random points, then resumed to the end in this process."""
  directory = tmp_path_factory.mktemp("checkpoints") / "sweep"
  cache = tmp_path_factory.mktemp("cache")
  scenes = t.write_scenes(cache / "scenes.pkl")
  rng = random.Random(os.urandom(8))
  delays = (rng.uniform(0.0, 0.4), rng.uniform(0.0, 0.4))
  first = _kill_after(directory, cache, scenes, 2, delays[0])
  # The resumed worker first reports the restored episodes, then new chunks.
  second = _kill_after(directory, cache, scenes, 2, delays[1])
  result = _sweep(directory)
  return directory, result, first, second, delays


def test_a_sweep_killed_and_resumed_equals_an_uninterrupted_run(killed_and_resumed):
  directory, result, first, second, delays = killed_and_resumed
  # Chunks are checkpointed before they are reported: the second run starts at least
  # where the first run's reports ended, and the second progressed further.
  assert second[0] >= sum(first), (first, second, delays)
  assert second[1] == CHUNK, (first, second, delays)
  _assert_same(result, t._sweep(CHUNK, True, PLANNERS))
  assert len(SweepCheckpoint(directory, fingerprint="", description={}).steps()) == 2


def _snapshot(directory):
  files = {}
  for root, _, names in os.walk(directory):
    for name in names:
      path = os.path.join(root, name)
      with open(path, "rb") as stream:
        files[os.path.relpath(path, directory)] = hashlib.sha256(stream.read()).hexdigest()
  return files


def _copy(killed_and_resumed, tmp_path):
  directory = tmp_path / "copy"
  shutil.copytree(killed_and_resumed[0], directory)
  return directory


def test_a_partial_save_is_ignored_and_the_last_complete_step_resumes(killed_and_resumed,
                                                                      tmp_path):
  directory = _copy(killed_and_resumed, tmp_path)
  steps = sorted(int(p.name) for p in directory.iterdir() if p.name.isdigit())
  # As if killed while saving the last chunk: the last step is only a temporary directory.
  os.rename(directory / str(steps[-1]), directory / f"{steps[-1]}.orbax-checkpoint-tmp-123")
  (directory / f"{steps[-1]}.orbax-checkpoint-tmp-123" / "garbage").write_bytes(b"\x00" * 64)
  _assert_same(_sweep(directory), killed_and_resumed[1])


def test_a_corrupt_checkpoint_raises_and_nothing_is_deleted(killed_and_resumed, tmp_path):
  directory = _copy(killed_and_resumed, tmp_path)
  latest = max(int(p.name) for p in directory.iterdir() if p.name.isdigit())
  rng = np.random.default_rng(0)
  for root, _, names in os.walk(directory / str(latest) / "state"):
    for name in names:
      path = os.path.join(root, name)
      size = os.path.getsize(path)
      with open(path, "wb") as stream:
        stream.write(rng.integers(0, 256, max(size, 1), dtype=np.uint8).tobytes())
  before = _snapshot(directory)
  with pytest.raises(ValueError, match="corrupt"):
    _sweep(directory)
  assert _snapshot(directory) == before


def test_a_mismatched_checkpoint_raises_and_nothing_is_deleted(killed_and_resumed, tmp_path):
  directory = _copy(killed_and_resumed, tmp_path)
  before = _snapshot(directory)
  with pytest.raises(ValueError, match="another sweep"):
    _sweep(directory, grid=dict(alpha=(0.1, 2.0), lam=(0.0, 0.5)))
  with pytest.raises(ValueError, match="resume"):
    _sweep(directory, resume=False)
  assert _snapshot(directory) == before
  _assert_same(_sweep(directory), killed_and_resumed[1])


def test_array_digest_depends_on_names_shapes_and_values():
  a = dict(x=np.arange(6, dtype=np.int32))
  assert array_digest(a) == array_digest(dict(x=np.arange(6, dtype=np.int32)))
  assert array_digest(a) != array_digest(dict(x=np.arange(6, dtype=np.int32).reshape(2, 3)))
  assert array_digest(a) != array_digest(dict(y=np.arange(6, dtype=np.int32)))
  assert array_digest(a) != array_digest(dict(x=np.arange(1, 7, dtype=np.int32)))
