"""Result tables from the JSON of the ``matisse`` commands, with paired bootstrap intervals.

``matisse report benchmarks/results`` rewrites every generated block of the
docs (``docs/results.md`` by default): a block starts with a line
``<!-- report: NAME.json -->`` (or ``<!-- report: DIR/ -->``) and ends with
``<!-- /report -->``, and its body is the table of that result, so no
result table is edited by hand. ``--check`` only says whether the docs are
up to date (for CI). A result is an ``evaluate`` JSON (:func:`evaluation_table`),
a ``sweep`` JSON (:func:`sweep_table`), a directory of ``keyframes`` JSONs
(:func:`keyframe_table`), a directory of ``evaluate`` JSONs that differ in
their configuration (:func:`sensitivity_table`), or a directory of ``evaluate``
JSONs of several settings, generators or protocols (:func:`paired_table`, the
reference minus every baseline in one table).

The table gives, per planner, the means over scenes x seeds (x objects) of
Chamfer distance, IoU, coverage and the time per planning step, and the
paired difference to the reference planner (Matisse-G): the mean over the
(scene, seed) pairs both planners ran of ``metric(planner) -
metric(reference)``, with a 95% percentile-bootstrap interval that resamples
scenes, each with all its seeds (:func:`paired_difference`): the seeds of one
scene are not independent. An interval that excludes 0 is what "better" or
"worse" means in the docs. Every table gives the mean number of views each
planner took.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from matisse_jax.app import result_format
from matisse_jax.config import DEFAULT_LAM
from matisse_jax.sim.io import atomic_write

REFERENCE_PLANNER = "matisse-g"
HEADLINE_BASELINES = ("random", "random-walk", "occupancy-f", "occupancy-rh", "coverage-f")
"""The baselines of the paired table: the paper's, and the coverage planner. The ablations
(``no-ig``, ``no-exploration``, ...) and the oracle are in each result's own table."""
RESAMPLES = 10_000
BLOCK = re.compile(r"(<!-- report: (?P<name>[^ ]+(\.json|/)) -->\n)(?P<body>.*?)(<!-- /report -->)",
                   re.DOTALL)


def paired_difference(values, reference, *, groups=None, resamples: int = RESAMPLES,
                      seed: int = 0) -> dict:
  """Mean of ``values - reference`` over pairs with a 95% percentile-bootstrap interval.

  With ``groups`` (e.g. the scene of every (scene, seed) pair) the bootstrap
  resamples groups, each with all its pairs (a cluster bootstrap): the seeds of
  one scene share the scene, so they are not independent draws. Without it,
  pairs are resampled one by one.

  Args:
    values: [n] a planner's metric on n pairs.
    reference: [n] the reference planner's metric on the same pairs.
    groups: optional [n] hashable group label of every pair.
    resamples: bootstrap resamples (with replacement) of the groups, or pairs.
    seed: the resampling seed (the interval is reproducible).

  Returns:
    ``{"mean", "low", "high", "pairs", "groups"}``: the mean over the pairs, the
    interval, and how many pairs and groups (= pairs without ``groups``) there
    were. With one group the interval is the mean itself: there is nothing to
    resample.
  """
  difference = np.asarray(values, np.float64) - np.asarray(reference, np.float64)
  if difference.ndim != 1 or difference.size == 0:
    raise ValueError(f"need one value per pair and at least one pair, got shape "
                     f"{difference.shape}")
  if groups is None:
    sums, counts = difference, np.ones_like(difference)
  else:
    if len(groups) != difference.size:
      raise ValueError(f"groups must have one label per pair ({difference.size}), got "
                       f"{len(groups)}")
    labels = {}
    index = np.asarray([labels.setdefault(repr(g), len(labels)) for g in groups], np.int64)
    sums = np.bincount(index, weights=difference)
    counts = np.bincount(index).astype(np.float64)
  rng = np.random.default_rng(seed)
  draws = rng.integers(0, sums.size, (resamples, sums.size))
  means = sums[draws].sum(1) / counts[draws].sum(1)
  low, high = np.percentile(means, [2.5, 97.5])
  return dict(mean=float(difference.mean()), low=float(low), high=float(high),
              pairs=int(difference.size), groups=int(sums.size))


def paired_differences(runs: Sequence[dict], *, reference: str = REFERENCE_PLANNER,
                       metrics: Sequence[str] = ("chamfer_mm", "iou", "coverage", "mask_iou"),
                       resamples: int = RESAMPLES) -> dict[str, dict[str, dict]]:
  """Per planner and metric, :func:`paired_difference` against ``reference``.

  Runs pair by ``(scene, seed)`` and the bootstrap resamples scenes (each with
  its seeds); planners without a common pair, and the reference itself, are
  left out, and so is a metric that older runs do not record.
  """
  by_planner: dict[str, dict[tuple, dict]] = {}
  # A run whose reconstruction is empty (its views never saw the object) has an infinite
  # Chamfer distance: pairs with a non-finite value are left out of that metric.
  for run in runs:
    by_planner.setdefault(run["planner"], {})[(run["scene"], run["seed"])] = run["metrics"]
  if reference not in by_planner:
    return {}
  base = by_planner[reference]
  result = {}
  for planner, pairs in by_planner.items():
    common = sorted(set(pairs) & set(base))
    if planner == reference or not common:
      continue
    result[planner] = {}
    for metric in metrics:
      finite = [k for k in common
                if np.isfinite(pairs[k].get(metric, np.nan))
                and np.isfinite(base[k].get(metric, np.nan))]
      if finite:
        result[planner][metric] = paired_difference([pairs[k][metric] for k in finite],
                                                    [base[k][metric] for k in finite],
                                                    groups=[k[0] for k in finite],
                                                    resamples=resamples)
  return result


def _milliseconds(seconds: float) -> str:
  ms = 1000.0 * seconds
  return f"{ms:.0f}" if ms >= 10 else f"{ms:.1f}"


def _interval(d: dict, digits: int, unit: str = "scene") -> str:
  if d.get("groups", d["pairs"]) == 1:  # nothing to resample
    return f"{d['mean']:+.{digits}f} (1 {unit})"
  text = f"{d['mean']:+.{digits}f} [{d['low']:+.{digits}f}, {d['high']:+.{digits}f}]"
  return f"**{text}**" if d["low"] > 0 or d["high"] < 0 else text


def mean_views(runs: Sequence[dict], planner: str) -> float:
  """Mean number of views the ``planner``'s runs took (NaN when no run records them)."""
  counts = [len(run["views"]) for run in runs if run["planner"] == planner and "views" in run]
  return float(np.mean(counts)) if counts else float("nan")


def evaluation_table(payload: dict, *, reference: str = REFERENCE_PLANNER) -> str:
  """The Markdown table of one ``matisse evaluate`` JSON payload (see the module docstring)."""
  for key in ("runs", "summary", "generator"):
    if key not in payload:
      raise ValueError(f"not a `matisse evaluate` result: no {key!r} field")
  paired = paired_differences(payload["runs"], reference=reference)
  scenes = len({run["scene"] for run in payload["runs"]})
  seeds = len({run["seed"] for run in payload["runs"]})
  tau = payload.get("tau_occ")
  protocol = ("fixed budget, termination off" if tau == 0 else
              f"termination at tau_occ = {tau:g}" if tau is not None else "termination")
  if payload.get("split", "dev") != "dev":
    protocol += f", {payload['split']} split"
  if payload.get("initial_views", "uniform") != "uniform":
    protocol += f", initial views: {payload['initial_views']}"
  if "centre" in payload:
    protocol += f", centre {payload['centre']}"
  masks = all("mask_iou" in row for row in payload["summary"].values())
  lines = [
      f"*{payload.get('setting', '?')}: {scenes} scenes x {seeds} seeds, budget "
      f"{payload.get('budget', '?')}, {protocol}; generator: {payload['generator']}. "
      f"Differences are planner minus {reference} over the paired (scene, seed) runs, "
      f"with 95% bootstrap intervals that resample scenes, each with its seeds (CD above 0 "
      f"or IoU below 0: worse than {reference}); bold: the interval excludes 0. views: the "
      "mean number of views taken." + (" mask IoU: the silhouettes from the held-out "
                                       "candidates." if masks else "")
      + (f" {payload['timing_note']}" if "timing_note" in payload else "") + "*",
      "",
      f"| planner | views | CD (mm) | IoU |{' mask IoU |' if masks else ''} coverage | ms/step | "
      f"CD - {reference} (mm) | IoU - {reference} |"
      + (f" mask IoU - {reference} |" if masks else ""),
      "| --- | --- | --- | --- | --- | --- | --- | --- |" + (" --- | --- |" if masks else ""),
  ]
  empty_note = False
  for planner, row in payload["summary"].items():
    diff = paired.get(planner, {})
    cd = (_interval(diff["chamfer_mm"], 2) if "chamfer_mm" in diff else
          "reference" if planner == reference else "")
    iou = _interval(diff["iou"], 3) if "iou" in diff else ""
    chamfer = [run["metrics"]["chamfer_mm"] for run in payload["runs"]
               if run["planner"] == planner]
    empty = int(np.sum(~np.isfinite(chamfer)))
    mean_cd = f"{row['chamfer_mm']:.2f}"
    if empty:
      empty_note = True
      mean_cd = f"{np.mean([c for c in chamfer if np.isfinite(c)]):.2f} ({empty} empty)"
    views = mean_views(payload["runs"], planner)
    mask = f" {row['mask_iou']:.3f} |" if masks else ""
    mask_diff = (f" {_interval(diff['mask_iou'], 3)} |" if "mask_iou" in diff else " |"
                 ) if masks else ""
    lines.append(f"| {planner} | {'-' if np.isnan(views) else f'{views:.2f}'} | {mean_cd} | "
                 f"{row['iou']:.3f} |{mask} {row['coverage']:.3f} | "
                 f"{_milliseconds(row['plan_time_s'])} | {cd} | {iou} |{mask_diff}")
  if empty_note:
    lines.append("")
    lines.append("*(k empty): k runs reconstructed nothing (their views never saw the object), "
                 "so their Chamfer distance is infinite; the CD mean and the CD intervals leave "
                 "them out, IoU (0 there) and coverage keep them.*")
  return "\n".join(lines) + "\n"


def _after_views(curve: dict, views: int) -> str:
  chamfer = curve["chamfer_mm"]
  return f"{chamfer[views - 1]:.2f}" if len(chamfer) >= views else "-"


def keyframe_table(payloads: Sequence[dict]) -> str:
  """The Markdown table of ``matisse keyframes`` JSONs, one row per mesh."""
  if not payloads:
    raise ValueError("no keyframe results")
  generators = sorted({p["generator"] for p in payloads})
  frames = sorted({p["frames"] for p in payloads})
  lines = [f"*{len(payloads)} meshes, {'/'.join(map(str, frames))}-frame spirals; generator: "
           f"{'; '.join(generators)}. CD in mm.*", "",
           "| mesh | views to plateau: Matisse-G | sequential | CD after 8 views: Matisse-G | "
           "sequential | Matisse-G stops at (tau_occ 0.1) | CD there | Matisse-G fitted plateau | "
           "sequential CD after all frames |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
  for p in sorted(payloads, key=lambda p: p["mesh"]):
    greedy, sequential = p["methods"]["matisse-g"], p["methods"]["sequential"]
    stop = greedy["stop"]
    lines.append(
        f"| {p['mesh']} | {greedy['fit']['views_to_plateau']} | "
        f"{sequential['fit']['views_to_plateau']} | {_after_views(greedy, 8)} | "
        f"{_after_views(sequential, 8)} | "
        f"{stop} | {greedy['chamfer_mm'][stop - 1]:.2f} | {greedy['fit']['plateau']:.2f} | "
        f"{sequential['chamfer_mm'][-1]:.2f} |")
  return "\n".join(lines) + "\n"


def _parameter_label(config: dict) -> str:
  return (", ".join(f"{k} = {v:g}" for k, v in sorted(config.items()))
          or f"the defaults (alpha = 1, lam = {DEFAULT_LAM:g})")


def sweep_table(payload: dict) -> str:
  """The Markdown table of a ``matisse sweep`` JSON: one row per configuration and planner."""
  rows = payload["summary"]
  best = min(r["chamfer_mm"] for r in rows)
  lines = [f"*{payload.get('setting', '?')}: {len(payload.get('scenes', []))} scenes x "
           f"{len(payload.get('seeds', []))} seeds, budget {payload.get('budget', '?')}; "
           f"generator: {payload['generator']}.*", "",
           "| configuration | planner | CD (mm) | CD / best | IoU | coverage |",
           "| --- | --- | --- | --- | --- | --- |"]
  for r in rows:
    lines.append(f"| {_parameter_label(r['config'])} | {r['planner']} | {r['chamfer_mm']:.2f} | "
                 f"{r['chamfer_mm'] / best:.3f} | {r['iou']:.3f} | {r['coverage']:.3f} |")
  return "\n".join(lines) + "\n"


def _generator_name(generator: str) -> str:
  """The short name of a generator description (the quoted weights name, or "stand-in")."""
  match = re.search(r"'([^']+)'", generator)
  return match[1] if match else "stand-in" if "stand-in" in generator else generator


def _protocol(payload: dict) -> str:
  return "fixed budget" if payload.get("tau_occ") == 0 else "termination"


def paired_table(payloads: Sequence[dict], *, reference: str = REFERENCE_PLANNER,
                 baselines: Sequence[str] = HEADLINE_BASELINES) -> str:
  """Matisse-G minus each baseline, one row per generator, setting, protocol and baseline.

  ``baselines``: the planners compared, in the results' order (others are left out).

  The differences are ``reference`` minus the baseline (CD below 0 or IoU
  above 0: the reference is better), paired by (scene, seed), with 95%
  bootstrap intervals that resample scenes with their seeds.
  """
  lines = [f"*{reference} minus each baseline over the paired (scene, seed) runs of each "
           "result, with 95% bootstrap intervals that resample scenes, each with its seeds; "
           f"CD below 0 or IoU above 0: {reference} is better; bold: the interval excludes 0. "
           "views: the mean views the baseline took (the reference's in brackets).*", "",
           f"| generator | setting | split | protocol | baseline | views | {reference} - "
           "baseline, CD (mm) | IoU | mask IoU | scenes x seeds |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
  keyed = sorted(payloads, key=lambda p: (_generator_name(p["generator"]), p.get("setting", ""),
                                          p.get("split", "dev"), _protocol(p)))
  for payload in keyed:
    runs = payload["runs"]
    paired = paired_differences(runs, reference=reference)
    scenes = len({run["scene"] for run in runs})
    seeds = len({run["seed"] for run in runs})
    for planner in payload["summary"]:
      if planner not in paired or planner not in baselines:
        continue
      flipped = {metric: dict(d, mean=-d["mean"], low=-d["high"], high=-d["low"])
                 for metric, d in paired[planner].items()}
      cd = _interval(flipped["chamfer_mm"], 2) if "chamfer_mm" in flipped else ""
      iou = _interval(flipped["iou"], 3) if "iou" in flipped else ""
      mask = _interval(flipped["mask_iou"], 3) if "mask_iou" in flipped else "-"
      lines.append(f"| {_generator_name(payload['generator'])} | {payload.get('setting', '?')} | "
                   f"{payload.get('split', 'dev')} | {_protocol(payload)} | {planner} | "
                   f"{mean_views(runs, planner):.2f} ({mean_views(runs, reference):.2f}) | {cd} | "
                   f"{iou} | {mask} | {scenes} x {seeds} |")
  return "\n".join(lines) + "\n"


def sensitivity_table(payloads: Sequence[dict], *, planner: str = REFERENCE_PLANNER) -> str:
  """One row per ``matisse evaluate`` JSON (its ``config`` overrides) for ``planner``."""
  rows = []
  for p in payloads:
    if planner not in p["summary"]:
      raise ValueError(f"a sensitivity result has no {planner!r} runs")
    rows.append((p.get("config") or {}, p["summary"][planner]))
  rows.sort(key=lambda r: sorted(r[0].items()))
  best = min(row["chamfer_mm"] for _, row in rows)
  generators = sorted({p["generator"] for p in payloads})
  lines = [f"*{planner}, {payloads[0].get('setting', '?')} setting, "
           f"{payloads[0].get('split', 'dev')} split, {_protocol(payloads[0])}, seeds "
           f"{','.join(map(str, payloads[0].get('seeds', [])))}; generator: "
           f"{'; '.join(generators)}. One `matisse evaluate` per row.*", "",
           "| configuration | CD (mm) | CD / best | IoU | coverage | runs |",
           "| --- | --- | --- | --- | --- | --- |"]
  for config, row in rows:
    lines.append(f"| {_parameter_label(config)} | {row['chamfer_mm']:.2f} | "
                 f"{row['chamfer_mm'] / best:.3f} | {row['iou']:.3f} | {row['coverage']:.3f} | "
                 f"{row['runs']} |")
  return "\n".join(lines) + "\n"


def room_chamfer_table(payload: dict) -> str:
  """The one-sided against bidirectional room Chamfer distances of ``benchmarks.fidelity``."""
  prefix = "fidelity.room_chamfer."
  records = [r for r in payload["records"] if r["name"].startswith(prefix)]
  if not records:
    raise ValueError("no room Chamfer records (python -m benchmarks.fidelity --part room-chamfer)")
  lines = ["*Rooms, every run of each room JSON rebuilt from its views; one-sided: the mean "
           "distance from the true surface to the reconstruction (the paper's room metric); "
           "bidirectional: the tables' metric. mm.*", "",
           "| result | planner | one-sided CD | bidirectional CD | runs |",
           "| --- | --- | --- | --- | --- |"]
  for r in records:
    result, planner = r["name"][len(prefix):].split(".", 1)
    empty = f" ({r['empty_runs']} empty left out)" if r.get("empty_runs") else ""
    lines.append(f"| {result} | {planner} | {r['value']:.2f} | {r['bidirectional']:.2f} | "
                 f"{r['runs']}{empty} |")
  return "\n".join(lines) + "\n"


ROBOT_REFERENCE_ARM = "on"


def _finite_chamfer(runs: Sequence[dict], arm: str, planner: str, obj=None) -> str:
  """The mean Chamfer distance over the (run, object) reconstructions that are not empty
  (of object ``obj`` only, or of every object), and how many are empty."""
  values = np.array([v for r in runs if r["grouping"] == arm and r["planner"] == planner
                     for o, v in enumerate(r["per_object"]["chamfer_mm"])
                     if obj is None or o == obj], np.float64)
  finite = values[np.isfinite(values)]
  text = f"{finite.mean():.2f}" if finite.size else "empty"
  empty = values.size - finite.size
  return f"{text} ({empty} empty)" if empty else text


def robot_table(payload: dict) -> str:
  """The Markdown tables of one ``matisse evaluate --setting robot`` JSON payload.

  One row per (planner, grouping arm): object means of CD, IoU and coverage,
  views, frames per group, and the paired difference in CD and IoU to the
  same planner with grouping on over the (layout, seed) runs (95% bootstrap).
  Then per planner, CD, IoU and coverage of every object on every arm (an
  empty reconstruction's CD is "empty"; the CD means leave those out and count them).
  """
  for key in ("runs", "summary", "generator", "scenes"):
    if key not in payload:
      raise ValueError(f"not a `matisse evaluate --setting robot` result: no {key!r} field")
  runs = payload["runs"]
  arms = list(payload["summary"])
  planners = list(dict.fromkeys(run["planner"] for run in runs))
  by_key = {(r["grouping"], r["planner"], r["layout"], r["seed"]): r["metrics"] for r in runs}
  grouped = next(s for s in payload["scenes"] if s["grouping"] == ROBOT_REFERENCE_ARM)
  sizes = [grouped["object_groups"].count(g) for g in range(max(grouped["object_groups"]) + 1)]
  tau = payload.get("tau_occ")
  protocol = ("fixed budget, termination off" if tau == 0 else
              f"termination at tau_occ = {tau:g}" if tau is not None else "termination")
  layouts = len({run["layout"] for run in runs})
  seeds = len({run["seed"] for run in runs})
  lines = [
      f"*robot: {len(grouped['objects'])} objects, {layouts} layout{'s' * (layouts != 1)} x "
      f"{seeds} seed{'s' * (seeds != 1)}, budget "
      f"{payload.get('budget', '?')} frames, {protocol}; generator: {payload['generator']}. "
      f"Grouping on: groups of {', '.join(map(str, sizes))} objects. Means over layouts x "
      "seeds x objects; frames per group: mean views taken for each group. Differences are "
      f"the arm minus grouping {ROBOT_REFERENCE_ARM} (same planner) over the paired "
      "(layout, seed) runs, 95% bootstrap intervals that resample layouts, each with its "
      "seeds (one layout: the mean alone); bold: the interval excludes 0.*",
      "",
      "| planner | grouping | CD (mm) | IoU | coverage | views | frames per group | "
      f"CD - {ROBOT_REFERENCE_ARM} (mm) | IoU - {ROBOT_REFERENCE_ARM} |",
      "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
  ]
  for planner in planners:
    for arm in arms:
      row = payload["summary"][arm].get(planner)
      if row is None:
        continue
      differences = []
      for metric, digits in (("chamfer_mm", 2), ("iou", 3)):
        pairs = [k[2:] for k in by_key if k[:2] == (arm, planner)
                 and (ROBOT_REFERENCE_ARM, planner, *k[2:]) in by_key]
        pairs = [k for k in pairs if np.isfinite(by_key[(arm, planner, *k)][metric])
                 and np.isfinite(by_key[(ROBOT_REFERENCE_ARM, planner, *k)][metric])]
        if arm == ROBOT_REFERENCE_ARM or not pairs:
          differences.append("")
          continue
        d = paired_difference([by_key[(arm, planner, *k)][metric] for k in sorted(pairs)],
                              [by_key[(ROBOT_REFERENCE_ARM, planner, *k)][metric]
                               for k in sorted(pairs)],
                              groups=[k[0] for k in sorted(pairs)])
        differences.append(_interval(d, digits, unit="layout"))
      frames = " / ".join(f"{v:.1f}" for v in row["frames_per_group"])
      lines.append(f"| {planner} | {arm} | {_finite_chamfer(runs, arm, planner)} | "
                   f"{row['iou']:.3f} | "
                   f"{row['coverage']:.3f} | {row['views']:.1f} | {frames} | "
                   f"{differences[0]} | {differences[1]} |")
  if any(not np.isfinite(v) for r in runs for v in r["per_object"]["chamfer_mm"]):
    lines += ["", "*(k empty): k object reconstructions of those runs are empty (infinite "
              "Chamfer distance); CD is the mean over the others. The CD differences leave "
              "out the pairs with an empty object.*"]
  header = " | ".join(f"{label} {arm}" for label in ("CD", "IoU", "cov.") for arm in arms)
  for planner in planners:
    lines += ["", f"*{planner}, per object (CD in mm); group: the object's group with "
              "grouping on.*", "", f"| object | group | {header} |",
              "| --- | --- | " + " | ".join(["---"] * 3 * len(arms)) + " |"]
    for o, name in enumerate(grouped["objects"]):
      cells = []
      for metric, digits in (("chamfer_mm", 2), ("iou", 3), ("coverage", 3)):
        for arm in arms:
          row = payload["summary"][arm].get(planner)
          if row is None:
            cells.append("")
          elif metric == "chamfer_mm":
            cells.append(_finite_chamfer(runs, arm, planner, o))
          else:
            cells.append(f"{row['per_object'][metric][o]:.{digits}f}")
      lines.append(f"| {name} | {grouped['object_groups'][o]} | {' | '.join(cells)} |")
  return "\n".join(lines) + "\n"


def _load(path: Path) -> dict:
  """A result JSON; one with runs must be of this format and definitions (exit 2 otherwise)."""
  try:
    payload = json.loads(path.read_text())
  except FileNotFoundError:
    raise ValueError(f"no result file {path}") from None
  except json.JSONDecodeError as error:
    raise ValueError(f"{path} is not valid JSON: {error}") from None
  if isinstance(payload, dict) and "runs" in payload:
    result_format.check_result(payload, path)
  return payload


def render(path) -> str:
  """The table of one result: an evaluate or sweep JSON, or a directory of keyframe or
  evaluate JSONs (a sensitivity study)."""
  path = Path(path)
  try:
    if path.is_dir():
      payloads = [_load(p) for p in sorted(path.glob("*.json"))]
      if not payloads:
        raise ValueError("the directory holds no JSON")
      if all("methods" in p for p in payloads):
        return keyframe_table(payloads)
      if len({(p.get("setting"), p["generator"], _protocol(p)) for p in payloads}) > 1:
        return paired_table(payloads)
      return sensitivity_table(payloads)
    payload = _load(path)
    if payload.get("command") == "sweep":
      return sweep_table(payload)
    if payload.get("benchmark") == "fidelity":
      return room_chamfer_table(payload)
    if payload.get("setting") == "robot":
      return robot_table(payload)
    return evaluation_table(payload)
  except (KeyError, IndexError, TypeError) as error:
    raise ValueError(f"{path}: not a result this command reads ({error!r})") from None
  except ValueError as error:
    message = str(error)
    raise ValueError(message if str(path) in message else f"{path}: {message}") from None


def regenerate(results_dir, docs, *, check: bool = False) -> list[str]:
  """Rewrites the generated blocks of ``docs`` from the JSON files in ``results_dir``.

  Every block is rendered before anything is written, so a missing or bad
  file leaves the docs untouched.

  Returns:
    The names of the blocks whose body changed (with ``check``, that would
    change; nothing is written then).
  """
  docs = Path(docs)
  text = docs.read_text()
  changed = []

  def replace(match):
    body = render(Path(results_dir) / match["name"])
    if body != match["body"]:
      changed.append(match["name"])
    return match.group(1) + body + match.group(5)

  new_text = BLOCK.sub(replace, text)
  if not BLOCK.search(text):
    raise ValueError(f"{docs} has no generated block (<!-- report: NAME.json --> ... "
                     "<!-- /report -->)")
  if changed and not check:
    atomic_write(docs, lambda stream: stream.write(new_text.encode()))
  return changed
