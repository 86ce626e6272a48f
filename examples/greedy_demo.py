"""Greedy next-best-view planning on a voxelized YCB mesh (a geometric stand-in).

The code lives in :mod:`matisse_jax.demo` (so that ``matisse demo`` runs it
too); read it for the planning step: ``scene_gains`` x ``exploration_factor``
-> ``greedy_select``, then ``memory_update`` with the acquired view.

Run: ``python -m examples.greedy_demo [--object 006_mustard_bottle] [--budget 5]``.
"""

from matisse_jax.demo import main

if __name__ == "__main__":
  main()
