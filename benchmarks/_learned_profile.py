"""One ``matisse evaluate --generator trained`` run under a profiler (a child process of
:mod:`benchmarks.learned_loop`).

Run: ``python -m benchmarks._learned_profile OUT.json [--no-profile] -- EVALUATE-ARGS...`` with
``PYTHONPATH`` naming the source tree to profile (the parent points it at a
checkout of the commit before the change for the "before" figures). Prints
nothing; writes the phases as JSON to ``OUT.json``:

* ``imports_s``: importing the CLI, torch and the generator's package;
* ``total_s``: the evaluate command after the imports (precompute included);
  with ``--no-profile`` only this, the generator's and the compilations'
  figures are measured (no profiler overhead);
* ``render_s``, ``generator_s``, ``precompute_s``, ``metrics_s``: cumulative
  seconds in the functions that render crops, run the torch generator, build
  the scene arrays and compute reconstruction metrics (by function name, so
  that old and new trees are profiled the same way);
* ``compile_s`` and ``compilations``: XLA backend compilations (their count
  and seconds, from ``jax.monitoring``) with jaxpr tracing and lowering,
  wherever they happen (they are also inside the phase that caused them);
* ``planning_s``: the rest of the episode loop (state rebuild, planning
  step with its compilations, host bookkeeping) = total - the phases above
  - scene building (``scene_s``);
* ``generator_calls``: generator forwards (one per object and step before
  the batched driver, one per step batch after it).
"""

from __future__ import annotations

import cProfile
import functools
import json
import pstats
import sys
import time

# Function names (co_name) whose cumulative time is each phase; the generator is
# timed by wrapping its methods (its modules' forward methods nest).
PHASES = dict(
    render=("generator_view",),
    precompute=("precompute",),
    metrics=("reconstruction_metrics", "episode_metrics"),
    scene=("object_scene", "tabletop_scene", "room_scene"),
)
GENERATOR_METHODS = ("forward", "encode_views", "decode_views")


def _phase_seconds(stats: pstats.Stats) -> dict:
  """Cumulative seconds of the cProfile phases (no phase calls another)."""
  seconds = {name: 0.0 for name in PHASES}
  for (_, _, function), (_, _, _, cumulative, _) in stats.stats.items():
    for phase, names in PHASES.items():
      if function in names:
        seconds[phase] += cumulative
  return seconds


def _time_generator(cls, names) -> dict:
  """Wraps the generator class's methods ``names``: outermost calls and their seconds."""
  totals = {"calls": 0, "seconds": 0.0, "depth": 0}

  def wrap(method):
    @functools.wraps(method)
    def timed(*args, **kwargs):
      totals["depth"] += 1
      start = time.perf_counter()
      try:
        return method(*args, **kwargs)
      finally:
        totals["depth"] -= 1
        if not totals["depth"]:
          totals["calls"] += 1
          totals["seconds"] += time.perf_counter() - start
    return timed

  for name in names:
    if hasattr(cls, name):
      setattr(cls, name, wrap(getattr(cls, name)))
  return totals


def main(argv=None) -> int:
  argv = list(sys.argv[1:] if argv is None else argv)
  out, arguments = argv[0], argv[argv.index("--") + 1:]
  profile = "--no-profile" not in argv[:argv.index("--")]
  start = time.perf_counter()
  import torch  # pylint: disable=import-outside-toplevel,unused-import
  import jax  # pylint: disable=import-outside-toplevel
  import bridges  # pylint: disable=import-outside-toplevel,unused-import
  from matisse_jax.app import cli  # pylint: disable=import-outside-toplevel
  imports_s = time.perf_counter() - start

  compile_events = {"count": 0, "backend": 0.0, "trace": 0.0}

  def listener(event, duration, **_):
    if event.endswith("backend_compile_duration"):
      compile_events["count"] += 1
      compile_events["backend"] += duration
    elif event.endswith(("jaxpr_trace_duration", "jaxpr_to_mlir_module_duration")):
      compile_events["trace"] += duration

  jax.monitoring.register_event_duration_secs_listener(listener)
  generator = _time_generator(bridges.LearnedGenerator, GENERATOR_METHODS)
  profiler = cProfile.Profile()
  start = time.perf_counter()
  if profile:
    profiler.enable()
  code = cli.main(arguments)
  profiler.disable()
  total_s = time.perf_counter() - start
  seconds = (_phase_seconds(pstats.Stats(profiler)) if profile
             else {name: float("nan") for name in PHASES})
  seconds["generator"] = generator["seconds"]
  compile_s = compile_events["backend"] + compile_events["trace"]
  planning_s = total_s - sum(seconds.values())
  record = dict(exit_code=code, imports_s=imports_s, total_s=total_s,
                compile_s=compile_s, compilations=compile_events["count"],
                generator_calls=generator["calls"], planning_s=max(planning_s, 0.0),
                **{f"{name}_s": value for name, value in seconds.items()})
  with open(out, "w", encoding="utf-8") as handle:
    json.dump(record, handle, indent=1)
  return code


if __name__ == "__main__":
  sys.exit(main())
