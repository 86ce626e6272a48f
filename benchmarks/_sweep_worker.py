"""One process of ``python -m benchmarks.sweep --processes ...`` (not run on its own).

``python -m benchmarks._sweep_worker SPEC_JSON PROCESS_ID OUT_JSON``: joins the
process group of the spec (none for one process), builds its scenes, runs
the same sweep three times (a first call that compiles, then with a fresh
checkpoint directory, then without checkpoints) and writes its timings:
the wall seconds of each call, of every checkpoint save and of the final
gather, timed around :meth:`SweepCheckpoint.save` and
:func:`processes.allgather_arrays`.
"""

from __future__ import annotations

import json
import sys
import time


def _timed(owner, name: str, seconds: list):
  """Wraps ``owner.name`` so that every call appends its wall seconds to ``seconds``."""
  original = getattr(owner, name)

  def wrapper(*args, **kwargs):
    start = time.perf_counter()
    try:
      return original(*args, **kwargs)
    finally:
      seconds.append(time.perf_counter() - start)

  setattr(owner, name, wrapper)


def main(argv) -> None:
  spec_path, process_id, out_path = argv
  spec = json.loads(open(spec_path).read())
  from matisse_jax.sim import processes  # noqa: PLC0415

  count = spec["processes"]
  if count > 1:
    processes.initialize(processes.ProcessGroup(spec["coordinator"], count, int(process_id),
                                                "benchmark"))
  from matisse_jax import planner_config, sim  # noqa: PLC0415
  from matisse_jax.sim import checkpoint as checkpoint_lib  # noqa: PLC0415
  from matisse_jax.sim import sweep as sweep_lib  # noqa: PLC0415

  names = sim.SINGLE_OBJECT_DEV_SET[:spec["objects"]]
  base = planner_config(budget=spec["budget"])
  configs, points = sweep_lib.config_grid(base, alpha=spec["alphas"])
  own = sweep_lib.process_scenes(len(points), len(names), 1)
  start = time.perf_counter()
  scenes = [sim.precompute(sim.object_scene(name, width=spec["resolution"],
                                            height=spec["resolution"],
                                            grid_size=spec["grid_size"],
                                            token_grid=spec["token_grid"]), progress=False)
            if s in own else None for s, name in enumerate(names)]
  precompute_s = time.perf_counter() - start
  saves, gathers = [], []
  _timed(checkpoint_lib.SweepCheckpoint, "save", saves)
  _timed(sweep_lib.processes, "allgather_arrays", gathers)

  def run(checkpoint_dir=None):
    stamps = [time.perf_counter()]
    result = sweep_lib.sweep(scenes, configs, chunk_size=spec["chunk"],
                             checkpoint_dir=checkpoint_dir,
                             progress=lambda done: stamps.append(time.perf_counter()))
    return time.perf_counter() - stamps[0], len(stamps) - 1, result

  first_s, chunks, _ = run(spec["checkpoints"][0])
  del saves[:], gathers[:]
  checkpointed_s, _, _ = run(spec["checkpoints"][1])
  checkpoint_saves, checkpointed_gather = list(saves), list(gathers)
  del gathers[:]
  steady_s, _, result = run()
  payload = dict(process=int(process_id), precompute_s=precompute_s, first_call_s=first_s,
                 checkpointed_s=checkpointed_s, steady_s=steady_s, chunks=chunks,
                 episodes=int(sweep_lib.process_episodes(len(points), len(names), 1).size),
                 save_s=checkpoint_saves, gather_s=gathers + checkpointed_gather,
                 views=result.views.tolist())
  with open(out_path, "w") as stream:
    json.dump(payload, stream)


if __name__ == "__main__":
  main(sys.argv[1:])
