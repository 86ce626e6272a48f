"""Import cost: what `import matisse_jax` (the core) adds to `import jax`.

Each figure is the median over fresh interpreters of the time between the two
imports, measured inside the process (so interpreter start-up is not counted),
next to the same measurement for `matisse_jax.sim` and `matisse_jax.app.cli`
in the same run. The target for the core is under 0.5 s beyond jax. Also
lists the heavy packages each import loads.

Run: ``python -m benchmarks.imports``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

from benchmarks._common import report, write_results

HEAVY = ("trimesh", "scipy", "embreex", "matplotlib", "orbax", "optax", "torch")
_PROBE = """
import json, sys, time
import jax
start = time.perf_counter()
import {module}
seconds = time.perf_counter() - start
print(json.dumps(dict(seconds=seconds, loaded=[m for m in {heavy!r} if m in sys.modules])))
"""


def import_seconds(module: str, repeats: int) -> tuple[float, list[str]]:
  """Median seconds of ``import module`` after ``import jax`` and the heavy packages it loads."""
  samples, loaded = [], []
  for _ in range(repeats):
    out = subprocess.run([sys.executable, "-c", _PROBE.format(module=module, heavy=HEAVY)],
                         capture_output=True, text=True, check=True).stdout
    record = json.loads(out)
    samples.append(record["seconds"])
    loaded = record["loaded"]
  return statistics.median(samples), loaded


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--repeats", type=int, default=7)
  args = parser.parse_args(argv)
  records = []
  core, _ = import_seconds("matisse_jax", args.repeats)
  for module in ("matisse_jax", "matisse_jax.sim", "matisse_jax.app.cli"):
    seconds, loaded = import_seconds(module, args.repeats)
    records.append(report(f"import {module} beyond import jax", seconds, "s",
                          ratio_to_core=seconds / core, loads=",".join(loaded) or "-"))
  write_results("imports", records, target_core_s=0.5)


if __name__ == "__main__":
  main()
