"""Atomic file output: a file appears complete or not at all.

:func:`atomic_write` writes one file, :func:`atomic_write_all` several files
as one unit (all of them or none). Both write into a temporary file beside
each target and rename it into place (``os.replace``) only after every write
has succeeded, so a reader never sees a half-written file and a failure
leaves the targets as they were.

An output's mode is what ``open(path, "w")`` gives a new file, ``0o666``
less the process umask: the temporary file is created with that mode (not
:func:`tempfile.mkstemp`'s 0o600), and the rename keeps it.
"""

from __future__ import annotations

import os
import pathlib
import secrets
from collections.abc import Callable, Sequence
from typing import BinaryIO

Writer = Callable[[BinaryIO], None]
"""Writes a file's content to the binary stream it is given."""

_FILE_MODE = 0o666  # as open(): the kernel applies the umask
_TEMPORARY_TRIES = 100


def _create_temporary(path: pathlib.Path) -> tuple[int, str]:
  """(descriptor, name) of a new, empty, uniquely named file beside ``path``.

  Created with ``O_EXCL`` and mode :data:`_FILE_MODE`, so its permissions
  follow the umask exactly as a file made by ``open()``.
  """
  flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
  for _ in range(_TEMPORARY_TRIES):
    temporary = str(path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp"))
    try:
      return os.open(temporary, flags, _FILE_MODE), temporary
    except FileExistsError:
      continue
  raise FileExistsError(f"no free temporary file name beside {str(path)!r}")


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
      handle, temporary = _create_temporary(path)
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
