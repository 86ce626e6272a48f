"""A sweep with the trained generator against a loop of evaluations, per configuration.

Run: ``python -m benchmarks.sweep_trained [--quick]``. Two timed commands, each
a child process on this machine:

* ``matisse sweep --generator trained --planners matisse-g --seeds 0`` over a
  4 x 4 grid of alpha and lam on the 30 single-object dev meshes (16
  configurations x 30 objects, budget 5, termination at the default tau_occ);
* a loop of ``matisse evaluate --generator trained`` over a 4-configuration
  subset of that grid (one command per configuration, the same meshes,
  planner and seed).

Prints the seconds of each, the seconds per configuration and their ratio,
and whether the sweep's views of the subset equal the evaluations' views
(both start from the same initial views and play the same planning step).
Writes ``benchmarks/results/sweep_trained.json``. ``--quick``: 4 meshes.
``--sweep-only``: the sweep alone (the 15-minute target of the full grid on
the 30 meshes), without the loop; writes ``sweep_trained_sweep_only.json``.
Every figure comes from the trained generator ``learned-small``, not SAM 3D.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks._common import RESULTS_DIR, environment

ALPHAS = (0.1, 0.3, 1.0, 3.0)
LAMS = (0.0, 0.25, 0.5, 0.75)
SUBSET = ((0.1, 0.0), (0.3, 0.25), (1.0, 0.5), (3.0, 0.75))


def _matisse(*arguments) -> float:
  start = time.perf_counter()
  subprocess.run([sys.executable, "-m", "matisse_jax.app.cli", *arguments], check=True,
                 stdout=subprocess.DEVNULL)
  return time.perf_counter() - start


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--quick", action="store_true")
  parser.add_argument("--sweep-only", action="store_true", help="time the sweep, not the loop")
  args = parser.parse_args(argv)
  from matisse_jax.sim import SINGLE_OBJECT_DEV_SET  # noqa: PLC0415

  meshes = list(SINGLE_OBJECT_DEV_SET[:4] if args.quick else SINGLE_OBJECT_DEV_SET)
  mesh_args = [arg for mesh in meshes for arg in ("--mesh", mesh)]
  with tempfile.TemporaryDirectory() as folder:
    sweep_json = Path(folder) / "sweep.json"
    sweep_s = _matisse("sweep", "--generator", "trained", "--setting", "object", *mesh_args,
                       "--planners", "matisse-g", "--seeds", "0", "--budget", "5",
                       "--grid", "alpha=" + ",".join(map(str, ALPHAS)),
                       "--grid", "lam=" + ",".join(map(str, LAMS)), "--no-progress",
                       "--json", str(sweep_json))
    sweep = json.loads(sweep_json.read_text())
    loop_s, agree = 0.0, []
    for alpha, lam in () if args.sweep_only else SUBSET:
      out = Path(folder) / f"evaluate_{alpha}_{lam}.json"
      loop_s += _matisse("evaluate", "--generator", "trained", "--setting", "object",
                         *mesh_args, "--planners", "matisse-g", "--seeds", "0", "--budget",
                         "5", "--alpha", str(alpha), "--lam", str(lam), "--no-progress",
                         "--json", str(out))
      runs = {run["scene"]: run["views"] for run in json.loads(out.read_text())["runs"]}
      for run in sweep["runs"]:
        if run["config"] == {"alpha": alpha, "lam": lam}:
          agree.append(runs[run["scene"]] == run["views"])
  configs = len(ALPHAS) * len(LAMS)
  record = dict(meshes=len(meshes), configurations=configs, sweep_s=sweep_s,
                sweep_s_per_config=sweep_s / configs,
                views=[len(run["views"]) for run in sweep["runs"]],
                generator="trained generator 'learned-small', not SAM 3D Objects",
                environment=environment())
  names = ["sweep_s", "sweep_s_per_config"]
  if not args.sweep_only:
    record.update(loop_configs=len(SUBSET), loop_s=loop_s, loop_s_per_config=loop_s / len(SUBSET),
                  ratio_per_config=(loop_s / len(SUBSET)) / (sweep_s / configs),
                  views_equal=f"{sum(agree)}/{len(agree)}")
    names += ["loop_s", "loop_s_per_config", "ratio_per_config"]
  for name in names:
    print(f"sweep_trained {name}: {record[name]:.2f}")
  if not args.sweep_only:
    print(f"sweep_trained views_equal: {record['views_equal']}")
  print(f"sweep_trained views_per_episode_mean: {sum(record['views']) / len(record['views']):.2f}")
  suffix = "_sweep_only" if args.sweep_only else ""
  path = RESULTS_DIR / (f"sweep_trained{'_quick' if args.quick else ''}{suffix}.json")
  path.write_text(json.dumps(record, indent=1) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
