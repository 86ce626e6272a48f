"""A torch generator in the planning loop: generator calls in torch, planning in JAX.

The code lives in :mod:`bridges.demo` (so that ``matisse demo --generator
torch-reference`` runs it too): ``bridges.plan_with_generator`` with the
seeded, untrained reference torch generator on a ray-cast ball.

Run: ``python -m examples.torch_bridge_demo [--budget 5] [--logits]``.
"""

from bridges.demo import main

if __name__ == "__main__":
  main()
