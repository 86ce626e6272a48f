"""Atomic file output: a file appears complete or not at all.

:func:`atomic_write` writes one file, :func:`atomic_write_all` several files
as one unit (all of them or none). Both write into a temporary file beside
each target and rename it into place (``os.replace``) only after every write
has succeeded, so a reader never sees a half-written file and a failure
leaves the targets as they were.
"""

from __future__ import annotations

import os
import pathlib
import tempfile
from collections.abc import Callable, Sequence
from typing import BinaryIO

Writer = Callable[[BinaryIO], None]
"""Writes a file's content to the binary stream it is given."""


def atomic_write(path, write: Writer) -> pathlib.Path:
  """Calls ``write(stream)`` on a temporary file beside ``path``, then renames it.

  The parent directory is created. On any error the temporary file is
  removed and ``path`` is left as it was.

  Returns:
    ``path`` as a :class:`pathlib.Path`.
  """
  (written,) = atomic_write_all([(path, write)])
  return written


def atomic_write_all(outputs: Sequence[tuple[object, Writer]]) -> list[pathlib.Path]:
  """Writes several files, all or none: every ``write`` runs before any rename.

  Each ``(path, write)`` calls ``write(stream)`` on a temporary file beside
  ``path`` (parents are created). Only when every write has succeeded are
  the temporaries renamed onto their paths, in order. On an error in a
  write, every temporary file is removed and no path is touched. (The
  renames themselves are atomic one by one; only a failing rename, e.g. of
  a directory removed meanwhile, can leave the earlier ones done.)

  Args:
    outputs: ``(path, write)`` pairs; the paths must differ.

  Returns:
    The paths as :class:`pathlib.Path`, in the order given.
  """
  paths = [pathlib.Path(path) for path, _ in outputs]
  if len({path.resolve() for path in paths}) != len(paths):
    raise ValueError(f"atomic_write_all: a path is given twice: {[str(p) for p in paths]}")
  temporaries = []
  try:
    for path, (_, write) in zip(paths, outputs):
      path.parent.mkdir(parents=True, exist_ok=True)
      handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.",
                                           suffix=".tmp")
      temporaries.append(temporary)
      with os.fdopen(handle, "wb") as stream:
        write(stream)
    for path, temporary in zip(paths, temporaries):
      os.replace(temporary, path)
  finally:
    for temporary in temporaries:
      if os.path.exists(temporary):
        os.remove(temporary)
  return paths
