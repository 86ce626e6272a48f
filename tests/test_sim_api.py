"""The simulator's curated API: every exported name exists, is documented, and the list is sorted."""

import inspect

from matisse_jax import sim


def test_sim_all_is_sorted_unique_and_documented():
  assert list(sim.__all__) == sorted(set(sim.__all__))
  for name in sim.__all__:
    obj = getattr(sim, name)
    if callable(obj):
      assert inspect.getdoc(obj), f"{name} has no docstring"
