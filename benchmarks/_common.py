"""Shared helpers for the benchmark scripts: timing and JSON output.

Every figure is timed in the same process as its reference, so ratios are
meaningful even when absolute times on shared machines drift.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import jax

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def block(tree):
  """Blocks on every array leaf of ``tree`` and returns it."""
  for leaf in jax.tree_util.tree_leaves(tree):
    if hasattr(leaf, "block_until_ready"):
      leaf.block_until_ready()
  return tree


def time_compile(jitted, *args, **kwargs) -> float:
  """Seconds to lower and compile ``jitted`` for these arguments (no execution)."""
  start = time.perf_counter()
  jitted.lower(*args, **kwargs).compile()
  return time.perf_counter() - start


def time_steady(fn: Callable, *args, repeats: int = 20, warmup: int = 2, **kwargs) -> float:
  """Median seconds per call of ``fn`` after ``warmup`` calls, blocking on outputs."""
  for _ in range(warmup):
    block(fn(*args, **kwargs))
  samples = []
  for _ in range(repeats):
    start = time.perf_counter()
    block(fn(*args, **kwargs))
    samples.append(time.perf_counter() - start)
  samples.sort()
  return samples[len(samples) // 2]


def environment() -> dict:
  return dict(
      jax=jax.__version__,
      backend=jax.default_backend(),
      devices=[str(d) for d in jax.devices()],
      cpu_count=os.cpu_count(),
      python=platform.python_version(),
      machine=platform.machine(),
  )


def report(name: str, value: float, unit: str, **extra) -> dict:
  """Prints one line for one figure and returns it as a record."""
  details = " ".join(f"{k}={v}" for k, v in extra.items())
  print(f"{name}: {value:.6g} {unit} {details}".rstrip(), flush=True)
  return dict(name=name, value=value, unit=unit, **extra)


def write_results(benchmark: str, records: list[dict], **metadata) -> Path:
  """Writes ``benchmarks/results/<benchmark>.json`` atomically and returns its path."""
  RESULTS_DIR.mkdir(parents=True, exist_ok=True)
  path = RESULTS_DIR / f"{benchmark}.json"
  payload = dict(benchmark=benchmark, timestamp=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                 environment=environment(), records=records, **metadata)
  tmp = path.with_suffix(".json.tmp")
  tmp.write_text(json.dumps(payload, indent=2, default=float))
  os.replace(tmp, path)
  print(f"wrote {path}")
  return path
