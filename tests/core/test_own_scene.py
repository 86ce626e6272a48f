"""examples/own_scene.py: the user's own scene and loop, with no simulator loaded."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
_RUN = """
import runpy, sys
sys.argv = ["own_scene.py", "--token-grid", "8", "--budget", "4"]
runpy.run_path("examples/own_scene.py", run_name="__main__")
loaded = sorted(m for m in sys.modules if m.startswith("matisse_jax.sim") or m in
                ("trimesh", "embreex", "matplotlib", "orbax", "torch"))
print("loaded:", loaded)
"""


def test_own_scene_runs_the_loop_the_vmap_and_the_refinement_without_sim():
  out = subprocess.run([sys.executable, "-c", _RUN], cwd=ROOT, capture_output=True, text=True,
                       timeout=600, check=True).stdout
  assert "loaded: []" in out, out
  views = [int(v) for v in re.search(r"^episode .*views \[([^\]]*)\]", out, re.M)[1].split(",")]
  assert len(views) == 4 and len(set(views)) == 4 and views[0] == 0
  assert len(re.findall(r"^  lam ", out, re.M)) == 8
  gradient = float(re.search(r"\|gradient\| ([0-9.]+)", out)[1])
  assert gradient > 0  # the surrogate is differentiable where the hard score is flat
  radius = float(re.search(r"\|p\| = ([0-9.]+) m", out)[1])
  assert abs(radius - 1.2) < 1e-3  # the refined pose stays on the user's sphere
