"""The version of the result JSON of ``matisse evaluate`` and ``matisse sweep``.

Every result records ``format_version`` (:data:`FORMAT_VERSION`) and, per
planner, the version of its definition (``planner_definitions``, from
:attr:`~matisse_jax.planning.Planner.version`): a name may come to mean
another planner (``occupancy-f`` became the map-based occupancy baseline in
definition 2; its definition 1 is today's ``coverage-f``). ``matisse report``
reads only results of this format whose planners have today's definitions
(:func:`check_result`), so that one table row never mixes two planners.

Format history:

- 1: no ``format_version`` or ``planner_definitions``; ``occupancy-f`` and
  ``occupancy-rh`` were the coverage planners (today's ``coverage-f`` and
  ``coverage-rh``).
- 2: both fields.
"""

from __future__ import annotations

from collections.abc import Iterable

from matisse_jax.planning import PLANNERS

FORMAT_VERSION = 2
UNREGISTERED_DEFINITION = 1
"""The definition version of a planner that is not in the registry (continuous refinement)."""


def planner_definitions(planners: Iterable[str]) -> dict[str, int]:
  """``{name: definition version}`` of ``planners`` as this version defines them."""
  return {name: PLANNERS[name].version if name in PLANNERS else UNREGISTERED_DEFINITION
          for name in planners}


def result_header(planners: Iterable[str]) -> dict:
  """The fields every result JSON starts with: its format and its planners' definitions."""
  return dict(format_version=FORMAT_VERSION, planner_definitions=planner_definitions(planners))


def check_result(payload: dict, path) -> None:
  """Raises ValueError, naming ``path`` and what differs, unless ``payload`` is readable.

  Readable: ``format_version`` is :data:`FORMAT_VERSION` and every planner of
  ``payload["planners"]`` (or of its runs) has today's definition version.
  """
  version = payload.get("format_version", 1)
  if version != FORMAT_VERSION:
    raise ValueError(f"{path}: result format {version}, this version reads format "
                     f"{FORMAT_VERSION} (its occupancy-f/-rh may be today's coverage-f/-rh); "
                     "rerun the command that wrote it")
  recorded = payload.get("planner_definitions")
  if not isinstance(recorded, dict):
    raise ValueError(f"{path}: no planner_definitions in a format-{FORMAT_VERSION} result")
  planners = payload.get("planners") or sorted({run["planner"] for run in payload["runs"]})
  today = planner_definitions(planners)
  for name, definition in today.items():
    if recorded.get(name) != definition:
      raise ValueError(f"{path}: planner {name!r} has definition {recorded.get(name)} there, "
                       f"definition {definition} in this version; rerun it")
