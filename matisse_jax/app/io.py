"""Atomic file output: a file appears complete or not at all."""

from __future__ import annotations

import os
import pathlib
import tempfile
from collections.abc import Callable
from typing import BinaryIO


def atomic_write(path, write: Callable[[BinaryIO], None]) -> pathlib.Path:
  """Calls ``write(stream)`` on a temporary file beside ``path``, then renames it.

  The parent directory is created. On any error the temporary file is
  removed and ``path`` is left as it was.

  Returns:
    ``path`` as a :class:`pathlib.Path`.
  """
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
  try:
    with os.fdopen(handle, "wb") as stream:
      write(stream)
    os.replace(temporary, path)
  except BaseException:
    if os.path.exists(temporary):
      os.remove(temporary)
    raise
  return path
