"""The visibility's sliver pass: its time against the default call, in one run.

Two figures per setting, interleaved round by round (a burst of load hits
both alike), compile time apart, and their ratio:

* one object (006_mustard_bottle, the 8 x 8 x 8 = 512 candidates of the 1 m
  cube, 256x256), ``jax.jit(jax.vmap(visible_tokens))`` with NumPy arrays
  closed over, default against ``slivers=True``;
* the first development tabletop with its candidates,
  ``jax.jit(visible_tokens_batched)`` with one buffer per object, default
  against ``slivers=True``.

The F1 and regret of the pass are in ``benchmarks.scoring`` (records
``scoring.f1.<set>.slivers`` and ``scoring.regret.<set>.slivers.<kind>``).

Run: ``python -m benchmarks.slivers [--rounds R]``; writes
``benchmarks/results/slivers.json``.
"""

from __future__ import annotations

import argparse

from benchmarks import scoring
from benchmarks._common import report, write_results


def main(argv=None) -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds (best kept)")
  parser.add_argument("--repeats", type=int, default=5, help="calls per round (median)")
  args = parser.parse_args(argv)
  records = []
  settings = ((64, 3, False), (64, 3, True))
  times = scoring.tradeoff_timing(8, settings, rounds=args.rounds, repeats=args.repeats)
  for key, seconds in times.items():
    records.append(report(f"slivers.object.{'slivers' if key[2] else 'default'}", seconds * 1e6,
                          "us", per="candidate", N=512, object=scoring.TIMING_OBJECT,
                          load_avg=scoring.load_average()))
  records.append(report("slivers.object.ratio", times[settings[1]] / times[settings[0]], "x"))
  table = scoring.tabletop_set(1)[0]
  scene_settings = ((64, 3, True, False), (64, 3, True, True))
  scene_times = scoring.scene_timing(table, scene_settings, rounds=args.rounds,
                                     repeats=args.repeats)
  for key, (seconds, compile_s) in scene_times.items():
    records.append(report(f"slivers.tabletop.{'slivers' if key[3] else 'default'}",
                          seconds * 1e6, "us", per="candidate", scene=table.label,
                          N=int(table.cameras.world_from_camera.shape[0]),
                          compile_s=round(compile_s, 2),
                          load_avg=scoring.load_average()))
  records.append(report("slivers.tabletop.ratio",
                        scene_times[scene_settings[1]][0] / scene_times[scene_settings[0]][0],
                        "x"))
  write_results("slivers", records)


if __name__ == "__main__":
  main()
