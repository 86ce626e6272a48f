"""Where a trained-generator evaluation spends its time, before and after a change.

Run: ``python -m benchmarks.learned_loop [--trees before=DIR,after=.] [--cases a,b]``.
Each case is one ``matisse evaluate --generator trained`` in a child process
(:mod:`benchmarks._learned_profile`) importing a source tree, so the commit
before a change can be run from a ``git worktree`` beside it on the same
machine; the trees run in alternation, case by case, so that both see the
same load. Results go to ``benchmarks/results/learned_loop.json``, one
entry per (label, case); a later run adds to the file, replacing only its
own entries, and prints one line per figure with the ratio to the
``before`` label where it exists.

Cases (the trained generator ``learned-small``, seed 0, budget 5):

* ``object-fixed``: 5 single-object dev meshes x the 8 compiled planners,
  fixed budget (``--tau-occ 0``);
* ``object-stop``: the same with termination (``tau_occ`` 0.1);
* ``tabletop-fixed``: 2 tabletop scenes of 3 of 4 dev meshes x 8 planners,
  fixed budget;
* ``*-profile``: one mesh / scene x 2 planners under cProfile, for the
  breakdown of one episode's time (render, generator, precompute, metrics,
  planning, compilation), per setting (object, tabletop, room);
* ``object-2-scenes``, ``object-8-scenes``: Matisse-G on 2 and on 8 meshes,
  for the count of compilations.

Every figure comes from the trained generator, not from SAM 3D Objects.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks._common import RESULTS_DIR

ROOT = Path(__file__).resolve().parent.parent
OBJECT_MESHES = ("012_strawberry", "013_apple", "014_lemon", "015_peach", "016_pear")
TABLETOP_MESHES = ("003_cracker_box", "006_mustard_bottle", "025_mug", "035_power_drill")
PLANNERS = "all"


def _meshes(names) -> list[str]:
  return [arg for name in names for arg in ("--mesh", name)]


CASES = {
    "object-fixed": (False, ["--setting", "object", *_meshes(OBJECT_MESHES),
                             "--tau-occ", "0"]),
    "object-stop": (False, ["--setting", "object", *_meshes(OBJECT_MESHES)]),
    "tabletop-fixed": (False, ["--setting", "tabletop", *_meshes(TABLETOP_MESHES),
                               "--scenes", "2", "--objects-per-scene", "3",
                               "--tau-occ", "0"]),
    "object-profile": (True, ["--setting", "object", *_meshes(OBJECT_MESHES[:1]),
                              "--planners", "matisse-g,coverage-f", "--tau-occ", "0"]),
    "tabletop-profile": (True, ["--setting", "tabletop", *_meshes(TABLETOP_MESHES[:3]),
                                "--planners", "matisse-g,coverage-f", "--tau-occ", "0"]),
    "room-profile": (True, ["--setting", "room", *_meshes(TABLETOP_MESHES[2:3]),
                            "--planners", "matisse-g,coverage-f", "--tau-occ", "0"]),
    "object-2-scenes": (False, ["--setting", "object", *_meshes(OBJECT_MESHES[:2]),
                                "--planners", "matisse-g", "--tau-occ", "0"]),
    "object-8-scenes": (False, ["--setting", "object",
                                *_meshes(OBJECT_MESHES + ("017_orange", "018_plum",
                                                          "021_bleach_cleanser")),
                                "--planners", "matisse-g", "--tau-occ", "0"]),
}


def run_case(tree: Path, case: str, extra: list[str]) -> dict:
  profile, arguments = CASES[case]
  with tempfile.TemporaryDirectory() as folder:
    out = Path(folder) / "profile.json"
    evaluate = Path(folder) / "evaluate.json"
    planners = [] if "--planners" in arguments else ["--planners", PLANNERS]
    command = [sys.executable, "-m", "benchmarks._learned_profile", str(out),
               *([] if profile else ["--no-profile"]), "--", "evaluate", "--generator",
               "trained", *arguments, *planners, "--seeds", "0", "--no-progress",
               "--json", str(evaluate), *extra]
    # The child runs in the tree: ``python -m`` puts its working directory first on
    # sys.path, ahead of PYTHONPATH.
    env = dict(os.environ, PYTHONPATH=str(tree))
    subprocess.run(command, check=True, cwd=tree, env=env, stdout=subprocess.DEVNULL)
    record = json.loads(out.read_text())
    runs = json.loads(evaluate.read_text())["runs"]
  record["episodes"] = len(runs)
  record["views"] = sum(len(run["views"]) for run in runs)
  record["views_per_run"] = {f"{run['scene']}:{run['planner']}": run["views"] for run in runs}
  record["metrics"] = {f"{run['scene']}:{run['planner']}": run["metrics"] for run in runs}
  return record


def markdown_table(results: dict) -> str:
  """The before/after table of docs/benchmarks.md from the results file."""
  lines = ["| case | tree | episodes | end to end s | generator s (ms per view) | "
           "compile s (count) | render s | precompute s | metrics s | planning s |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]

  def cell(value, digits=1):
    return "n/a" if value is None or value != value else f"{value:.{digits}f}"

  for case in CASES:
    for label in results:
      record = results[label].get(case)
      if record is None:
        continue
      per_view = 1e3 * record["generator_s"] / max(record["views"], 1)
      lines.append(
          f"| {case} | {label} | {record['episodes']} | {cell(record['total_s'])} | "
          f"{cell(record['generator_s'])} ({per_view:.0f}) | {cell(record['compile_s'])} "
          f"({record['compilations']}) | {cell(record['render_s'])} | "
          f"{cell(record['precompute_s'])} | {cell(record['metrics_s'])} | "
          f"{cell(record['planning_s'])} |")
  return "\n".join(lines)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--trees", default=f"after={ROOT}",
                      help="LABEL=DIR,... source trees, run in alternation case by case "
                           "(e.g. before=/tmp/before,after=.)")
  parser.add_argument("--cases", default=",".join(CASES))
  parser.add_argument("--extra", default="", help="more evaluate arguments (e.g. --batch 1)")
  parser.add_argument("--table", action="store_true",
                      help="print the Markdown table of the results file and exit")
  args = parser.parse_args(argv)
  if args.table:
    print(markdown_table(json.loads((RESULTS_DIR / "learned_loop.json").read_text())))
    return 0
  trees = [item.split("=", 1) for item in args.trees.split(",")]
  path = RESULTS_DIR / "learned_loop.json"
  results = json.loads(path.read_text()) if path.exists() else {}
  for case in args.cases.split(","):
    for label, tree in trees:
      extra = args.extra.split() if label != "before" else []
      record = run_case(Path(tree).resolve(), case, extra)
      results.setdefault(label, {})[case] = record
      path.write_text(json.dumps(results, indent=1) + "\n")
      before = results.get("before", {}).get(case)
      for name in ("total_s", "generator_s", "compile_s", "compilations", "render_s",
                   "precompute_s", "metrics_s", "planning_s"):
        value = record[name]
        ratio = (f"  before/{label} {before[name] / value:.2f}x"
                 if before and label != "before" and value else "")
        print(f"learned_loop {label} {case} {name}: {value:.3f}{ratio}", flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
