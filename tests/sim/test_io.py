"""Atomic file output: complete files or none, several files all or none, and the
mode a plain open() would give (0o666 less the umask)."""

import json
import os
import stat

import pytest

from matisse_jax.app import evaluation, sweep_command
from matisse_jax.sim.io import atomic_write, atomic_write_all


@pytest.fixture
def umask():
  """Sets the process umask for one test (``umask(mask)``) and restores it afterwards."""
  previous = os.umask(0o022)
  os.umask(previous)
  yield os.umask
  os.umask(previous)


def _fail(stream):
  stream.write(b"half")
  raise RuntimeError("write failed")


def test_a_file_is_written_and_its_parents_created(tmp_path):
  path = atomic_write(tmp_path / "a" / "b" / "out.txt", lambda stream: stream.write(b"data"))
  assert path == tmp_path / "a" / "b" / "out.txt"
  assert path.read_bytes() == b"data"
  assert [p.name for p in path.parent.iterdir()] == ["out.txt"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
  path = tmp_path / "out.txt"
  path.write_bytes(b"old")
  with pytest.raises(RuntimeError, match="write failed"):
    atomic_write(path, _fail)
  assert path.read_bytes() == b"old"
  assert list(tmp_path.iterdir()) == [path]


def test_several_files_are_all_or_none(tmp_path):
  first, second = tmp_path / "one.png", tmp_path / "one.json"
  with pytest.raises(RuntimeError, match="write failed"):
    atomic_write_all([(first, lambda stream: stream.write(b"png")), (second, _fail)])
  assert list(tmp_path.iterdir()) == []
  written = atomic_write_all([(first, lambda stream: stream.write(b"png")),
                              (second, lambda stream: stream.write(b"json"))])
  assert written == [first, second]
  assert first.read_bytes() == b"png" and second.read_bytes() == b"json"
  assert sorted(p.name for p in tmp_path.iterdir()) == ["one.json", "one.png"]


def test_the_same_path_twice_is_refused(tmp_path):
  with pytest.raises(ValueError, match="twice"):
    atomic_write_all([(tmp_path / "x", lambda s: None), (tmp_path / "." / "x", lambda s: None)])
  assert list(tmp_path.iterdir()) == []


def _mode(path):
  return stat.S_IMODE(path.stat().st_mode)


@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077, 0o027])
def test_outputs_follow_the_umask_as_open_would(tmp_path, umask, mask):
  umask(mask)
  plain = tmp_path / "plain.txt"
  with open(plain, "w") as stream:
    stream.write("x")
  assert _mode(plain) == 0o666 & ~mask
  written = atomic_write(tmp_path / "atomic.txt", lambda stream: stream.write(b"x"))
  assert _mode(written) == _mode(plain)
  replaced = tmp_path / "replaced.txt"
  replaced.write_bytes(b"old")
  replaced.chmod(0o600)
  assert _mode(atomic_write(replaced, lambda stream: stream.write(b"new"))) == 0o666 & ~mask


def test_the_cli_writers_follow_the_umask(tmp_path, umask, monkeypatch):
  umask(0o022)
  json_path = evaluation.write_json(tmp_path / "eval.json", dict(a=1))
  assert _mode(json_path) == 0o644
  monkeypatch.setattr(sweep_command, "_render_plot", lambda payload, stream: stream.write(b"png"))
  png_path = sweep_command._write_outputs(dict(a=1), tmp_path / "sweep.json")
  assert json.loads((tmp_path / "sweep.json").read_text()) == dict(a=1)
  assert _mode(png_path) == _mode(tmp_path / "sweep.json") == 0o644
