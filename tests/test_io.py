"""Atomic file output: complete files or none, several files all or none."""

import pytest

from matisse_jax.app.io import atomic_write, atomic_write_all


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
