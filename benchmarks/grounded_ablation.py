"""Short-run ablations of the grounded generator on held-out procedural solids (issue 26).

Run: ``python -m benchmarks.grounded_ablation WEIGHTS.pt [...] [--entries 24]``.
For every weights file (``.pt`` with its manifest, or a training ``--work``
directory's ``checkpoint.pt`` with ``--architecture`` and ``--model``): on the
first ``--entries`` solids of the training command's validation set (its
seed stream, never trained on), two view orders (views 0, 1, 2 and 3, 4, 5
of each solid's 8), the evidence statistics of
:mod:`benchmarks._evidence_metrics` (labels from the exact rendering of the
true token cubes by the crop cameras at 256 x 256) and the IoU of the 64^3
occupancy, after 1, 2 and 3 views. Prints one line per file and writes
``benchmarks/results/grounded_ablation.json`` with ``--write``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from benchmarks._common import write_results
from benchmarks._evidence_metrics import (exact_visibility, mean_statistics, surface_tokens,
                                          view_set_statistics)
from bridges.learned import architectures, load_generator
from bridges.reference import token_centers
from matisse_jax.app import training

ORDERS = ((0, 1, 2), (3, 4, 5))
LABEL_UPSCALE = 4  # labels rendered at 4 x the 64 x 64 crop's resolution


def validation_data(cache: Path, count: int) -> dict:
  """The default training command's validation set (rendered if missing)."""
  recipe = training.DataRecipe()
  validation = dataclasses.replace(recipe, shapes=64, ycb_poses=0,
                                   seed=recipe.seed + training.VALIDATION_SEED_OFFSET)
  data = training.load_or_build(validation, cache, workers=1, procedural_only=True,
                                progress=False, label="validation")
  return {key: value[:count] for key, value in data.items()}


def entry_labels(data: dict, index: int, views) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """``(visible [K, Q], surface [Q], token occupancy [Q])`` of entry ``index``'s views."""
  occupancy = training.target_occupancy(data, index).numpy() > 0.5
  tokens = occupancy.reshape(16, 4, 16, 4, 16, 4).any(axis=(1, 3, 5))
  size = 64 * LABEL_UPSCALE
  cameras = []
  for view in views:
    k = np.array(data["intrinsics"][index, view], np.float64)
    k[:2] *= LABEL_UPSCALE
    cameras.append((k, np.asarray(data["pose"][index, view], np.float64), size, size))
  visible = exact_visibility(token_centers(16).numpy(), tokens.reshape(-1), 1.0 / 16, cameras)
  return visible, surface_tokens(tokens), tokens.reshape(-1)


def evaluate(model, data: dict) -> dict:
  """Evidence statistics and IoU per view count (1, 2, 3), means over entries and orders."""
  rows, ious = [], {str(k): [] for k in (1, 2, 3)}
  with torch.no_grad():
    for index in range(len(data["depth"])):
      for order in ORDERS:
        visible, surface, _ = entry_labels(data, index, order)
        target = training.target_occupancy(data, index) > 0.5
        evidence = []
        for k in (1, 2, 3):
          output = model(training.view_batch(data, index, order[:k]))
          evidence.append(output.evidence.numpy())
          predicted = output.occupancy_logits > 0
          ious[str(k)].append(float((predicted & target).sum() / (predicted | target).sum()))
        rows.append(view_set_statistics(evidence, visible, surface))
  statistics = mean_statistics(rows)
  for k, values in ious.items():
    statistics[k]["iou"] = float(np.mean(values))
  return statistics


def load(path: str, architecture: str | None, options: dict):
  path = Path(path)
  if path.suffix == ".pt" and path.with_suffix(".json").is_file():
    return load_generator(path)
  state = torch.load(path, map_location="cpu", weights_only=False)
  options = dict(state.get("model_config") or {}, **options)
  model = architectures()[architecture or state.get("architecture", "learned-small")](**options)
  model.load_state_dict(state["model"])
  model.manifest = dict(name=str(path), step=state.get("step"))
  return model.eval()


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("weights", nargs="+", help=".pt weights or checkpoint.pt files")
  parser.add_argument("--entries", type=int, default=24)
  parser.add_argument("--architecture", default=None)
  parser.add_argument("--model", default="{}", help="JSON constructor arguments (checkpoints)")
  parser.add_argument("--cache", default="~/.cache/matisse_jax/training")
  parser.add_argument("--write", action="store_true")
  args = parser.parse_args(argv)
  torch.set_num_threads(max(torch.get_num_threads(), 1))
  data = validation_data(Path(args.cache).expanduser(), args.entries)
  results = {}
  for weights in args.weights:
    model = load(weights, args.architecture, json.loads(args.model))
    statistics = evaluate(model, data)
    results[weights] = statistics
    print(weights, " ".join(
        f"k={k}: view {s['per_view_auc']:.3f} acc {s['accumulated_auc']:.3f} "
        f"frozen {s['accumulated_auc_frozen']:.3f} IoU {s['iou']:.3f};"
        for k, s in statistics.items()), flush=True)
  if args.write:
    write_results("grounded_ablation", [], entries=args.entries, orders=ORDERS, results=results)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
