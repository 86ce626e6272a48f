"""The ``matisse`` command.

``matisse demo`` runs greedy planning on a voxelized YCB mesh with the
geometric stand-in generator; ``matisse demo --generator torch-reference``
runs the torch-in-the-loop planner of ``bridges`` with its reference torch
generator (needs the ``torch`` extra; only that choice imports torch).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from matisse_jax import demo as geometric_demo

GENERATORS = ("geometric", "torch-reference")


def build_parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog="matisse", description=__doc__.split("\n")[0])
  commands = parser.add_subparsers(dest="command", required=True)
  demo = commands.add_parser("demo", help="plan a few views and print each step")
  demo.add_argument("--generator", choices=GENERATORS, default="geometric",
                    help="where the evidence comes from (default: the geometric stand-in)")
  geometric_demo.add_arguments(demo)
  demo.add_argument("--logits", action="store_true",
                    help="torch-reference only: the generator returns raw attention logits "
                         "and the evidence is computed in JAX")
  return parser


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  try:
    return _run(args)
  except ValueError as error:  # bad input: a clear message, no traceback
    parser.exit(2, f"matisse: error: {error}\n")


def _run(args: argparse.Namespace) -> int:
  if args.command == "demo":
    if args.generator == "geometric":
      geometric_demo.run(args)
    else:
      try:
        torch_demo = importlib.import_module("bridges.demo")
      except ImportError as error:
        print(f"matisse: the torch-reference generator needs the torch extra "
              f"(pip install 'matisse_jax[torch]'): {error}", file=sys.stderr)
        return 2
      torch_demo.run(args)
  return 0


if __name__ == "__main__":
  sys.exit(main())
