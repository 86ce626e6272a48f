"""The simulator's curated API: every exported name exists, is documented, and the list is
sorted; importing it loads neither the sweep nor orbax."""

import inspect
import pathlib
import subprocess
import sys

from matisse_jax import sim


def test_sim_all_is_sorted_unique_and_documented():
  assert list(sim.__all__) == sorted(set(sim.__all__))
  for name in sim.__all__:
    obj = getattr(sim, name)
    if callable(obj):
      assert inspect.getdoc(obj), f"{name} has no docstring"


def test_importing_the_simulator_loads_neither_the_sweep_nor_orbax():
  code = ("import sys, matisse_jax.sim; "
          "loaded = [m for m in ('matisse_jax.sim.sweep', 'matisse_jax.sim.checkpoint', 'orbax') "
          "if m in sys.modules]; assert not loaded, loaded")
  subprocess.run([sys.executable, "-c", code], check=True, cwd=pathlib.Path(__file__).parents[2])
