"""A journal of finished work, so that a long run killed at any point can resume.

A run of fixed composition (its chunks are decided by its arguments) appends
one line per finished chunk to a journal file: JSON of the chunk's id and
its records, written with one ``write`` and ``fsync``-ed before the next
chunk starts. The first line holds the run's fingerprint (its arguments).
A process killed at any point (SIGKILL included) leaves whole lines and at
most one torn last line, which a resumed run drops before appending. So a
resumed run skips the chunks already in the journal and, chunk for chunk,
computes what the uninterrupted run would have.

``matisse evaluate --generator trained`` keeps its journal beside the output
(``OUT.json.journal``) and ``matisse sweep --generator trained`` in its
``--checkpoint`` folder; both delete it once the output is written.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


class JournalError(ValueError):
  """A journal that does not fit the run: other arguments, or none to resume."""


def _differences(recorded: dict, wanted: dict) -> list[str]:
  keys = sorted(set(recorded) | set(wanted))
  return [key for key in keys if recorded.get(key) != wanted.get(key)]


class Journal:
  """The finished chunks of one run, appended as they finish (see the module docstring).

  Args:
    path: the journal file.
    fingerprint: the run's arguments (JSON-serializable); a resumed run must
      have the same.
    resume: continue the journal at ``path`` (it must exist and match);
      without it, an existing journal is refused (an unfinished run would be
      lost) and a new one is started.

  Raises:
    JournalError: with ``resume``, no journal or one of other arguments
      (naming them); without it, a journal already there.
  """

  def __init__(self, path, fingerprint: dict, *, resume: bool):
    self.path = Path(path)
    self.fingerprint = json.loads(json.dumps(fingerprint))
    self._done: dict[str, object] = {}
    if resume:
      self._read()
    elif self.path.exists():
      raise JournalError(f"{self.path} holds an unfinished run: continue it with --resume, "
                         "or delete it to start again")

  def _read(self) -> None:
    if not self.path.is_file():
      raise JournalError(f"--resume: no journal at {self.path} (nothing to resume)")
    data = self.path.read_bytes()
    lines, good = data.split(b"\n"), 0
    entries = []
    for line in lines[:-1]:  # the part after the last newline is torn or empty
      try:
        entries.append(json.loads(line))
      except ValueError:
        break
      good += len(line) + 1
    if not entries or "fingerprint" not in entries[0]:
      raise JournalError(f"--resume: {self.path} is not a journal of this program")
    differ = _differences(entries[0]["fingerprint"], self.fingerprint)
    if differ:
      raise JournalError(f"--resume with other arguments than the run in {self.path}: "
                         f"{', '.join(differ)} {'differs' if len(differ) == 1 else 'differ'} "
                         "(resume with the same arguments, --batch included)")
    for entry in entries[1:]:
      self._done[entry["chunk"]] = entry["records"]
    if good != len(data):
      with open(self.path, "r+b") as handle:
        handle.truncate(good)

  def start(self) -> None:
    """Writes the header of a new journal (whole or not at all)."""
    if self.path.exists():
      return
    self.path.parent.mkdir(parents=True, exist_ok=True)
    temporary = self.path.with_name(self.path.name + ".partial")
    temporary.write_text(json.dumps({"fingerprint": self.fingerprint}) + "\n")
    temporary.replace(self.path)

  def get(self, chunk: str):
    """The records of a finished chunk, or None."""
    return self._done.get(chunk)

  def append(self, chunk: str, records) -> None:
    """Records a finished chunk: one line, flushed to the disk before returning."""
    line = (json.dumps({"chunk": chunk, "records": records}) + "\n").encode()
    with open(self.path, "ab") as handle:
      handle.write(line)
      handle.flush()
      os.fsync(handle.fileno())
    self._done[chunk] = json.loads(json.dumps(records))

  def finish(self) -> None:
    """Deletes the journal (the run's output is written)."""
    self.path.unlink(missing_ok=True)

  def __len__(self) -> int:
    return len(self._done)
