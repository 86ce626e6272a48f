"""`matisse report`: paired bootstrap differences and docs regenerated from the JSON."""

import json
from pathlib import Path

import hypothesis
import hypothesis.strategies as st
import numpy as np
import pytest

from matisse_jax.app import cli, report, result_format


def _runs(values: dict, scenes=("a", "b"), seeds=(0, 1)):
  """Runs of each planner: values[planner](scene index, seed) is the metric."""
  runs = []
  for planner, value in values.items():
    for i, scene in enumerate(scenes):
      for seed in seeds:
        v = value(i, seed)
        runs.append(dict(planner=planner, scene=scene, seed=seed, plan_time_s=0.01,
                         views=list(range(3 + seed)),
                         metrics=dict(chamfer_mm=v, iou=1.0 - v / 10, coverage=0.5)))
  return runs


def _payload(runs, tau_occ=0.1, **extra):
  summary = {}
  for run in runs:
    row = summary.setdefault(run["planner"], dict(chamfer_mm=[], iou=[], coverage=[],
                                                  plan_time_s=[], runs=0))
    for name in ("chamfer_mm", "iou", "coverage"):
      row[name].append(run["metrics"][name])
    row["plan_time_s"].append(run["plan_time_s"])
    row["runs"] += 1
  summary = {p: {k: (float(np.mean(v)) if isinstance(v, list) else v) for k, v in row.items()}
             for p, row in summary.items()}
  header = result_format.result_header(sorted({run["planner"] for run in runs}))
  return dict(**header, setting="object", budget=5, tau_occ=tau_occ,
              generator="test generator", runs=runs, summary=summary, **extra)


def _bootstrap_loop(difference, resamples, seed):
  """The reference: one resample at a time, with the same generator draws."""
  rng = np.random.default_rng(seed)
  draws = rng.integers(0, len(difference), (resamples, len(difference)))
  means = [np.mean([difference[j] for j in row]) for row in draws]
  return np.percentile(means, [2.5, 97.5])


@hypothesis.given(st.lists(st.floats(-5, 5), min_size=1, max_size=12), st.integers(0, 3))
@hypothesis.settings(max_examples=25, deadline=None)
def test_the_paired_difference_matches_a_plain_bootstrap_loop(values, seed):
  values = np.asarray(values)
  reference = np.linspace(0.0, 1.0, values.size)
  result = report.paired_difference(values, reference, resamples=200, seed=seed)
  low, high = _bootstrap_loop(values - reference, 200, seed)
  assert result["pairs"] == values.size
  np.testing.assert_allclose(result["mean"], np.mean(values - reference), atol=1e-12)
  np.testing.assert_allclose([result["low"], result["high"]], [low, high], atol=1e-12)
  assert result["low"] - 1e-12 <= result["mean"] <= result["high"] + 1e-12


def _cluster_bootstrap_loop(difference, groups, resamples, seed):
  """The reference: scenes drawn with replacement, each with all its pairs."""
  names = list(dict.fromkeys(groups))
  rng = np.random.default_rng(seed)
  draws = rng.integers(0, len(names), (resamples, len(names)))
  means = []
  for row in draws:
    values = [d for j in row for d, g in zip(difference, groups) if g == names[j]]
    means.append(np.mean(values))
  return np.percentile(means, [2.5, 97.5])


@hypothesis.given(st.lists(st.tuples(st.floats(-5, 5), st.integers(0, 3)), min_size=1,
                           max_size=12), st.integers(0, 3))
@hypothesis.settings(max_examples=25, deadline=None)
def test_the_scene_bootstrap_matches_a_plain_loop_over_scenes(pairs, seed):
  difference = np.asarray([d for d, _ in pairs])
  groups = [("scene", g) for _, g in pairs]
  result = report.paired_difference(difference, np.zeros_like(difference), groups=groups,
                                    resamples=200, seed=seed)
  low, high = _cluster_bootstrap_loop(difference, groups, 200, seed)
  assert result["pairs"] == len(pairs) and result["groups"] == len(set(groups))
  np.testing.assert_allclose(result["mean"], difference.mean(), atol=1e-12)
  np.testing.assert_allclose([result["low"], result["high"]], [low, high], atol=1e-9)


def test_seeds_of_one_scene_are_resampled_together():
  # Two scenes whose seeds agree: by scene the interval spans both scenes' values; pair by
  # pair (as if the six runs were independent) it is much narrower.
  difference = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0])
  scenes = ["a", "a", "a", "b", "b", "b"]
  by_scene = report.paired_difference(difference, np.zeros(6), groups=scenes)
  by_pair = report.paired_difference(difference, np.zeros(6))
  assert by_scene["low"] == pytest.approx(-1.0) and by_scene["high"] == pytest.approx(1.0)
  assert by_pair["high"] - by_pair["low"] < 0.8 * (by_scene["high"] - by_scene["low"])
  # One scene: nothing to resample, and the table says so instead of an interval.
  one = report.paired_difference([2.0, 3.0], [0.0, 0.0], groups=["a", "a"])
  assert one["groups"] == 1 and report._interval(one, 1) == "+2.5 (1 scene)"


def test_pairs_are_matched_by_scene_and_seed_and_a_constant_shift_is_exact():
  runs = _runs({"matisse-g": lambda i, s: 2.0 + i + 0.1 * s,
                "random": lambda i, s: 2.5 + i + 0.1 * s})
  diff = report.paired_differences(runs)
  assert set(diff) == {"random"}
  cd = diff["random"]["chamfer_mm"]
  assert cd["pairs"] == 4
  np.testing.assert_allclose([cd["mean"], cd["low"], cd["high"]], [0.5] * 3, atol=1e-12)
  # A planner that ran other scenes only has no pair.
  other = _runs({"oracle": lambda i, s: 1.0}, scenes=("c",))
  assert "oracle" not in report.paired_differences(runs + other)


def test_the_table_marks_intervals_that_exclude_zero():
  rng = np.random.default_rng(0)
  noise = rng.normal(size=(2, 2))
  runs = _runs({"matisse-g": lambda i, s: 2.0, "random": lambda i, s: 3.0,
                "no-ig": lambda i, s: 2.0 + noise[i, s]})
  table = report.evaluation_table(_payload(runs, tau_occ=0.0))
  assert "fixed budget, termination off" in table and "test generator" in table
  random_row = next(line for line in table.splitlines() if line.startswith("| random "))
  noisy_row = next(line for line in table.splitlines() if line.startswith("| no-ig "))
  assert "**+1.00 [+1.00, +1.00]**" in random_row
  assert "**" not in noisy_row.split("|")[6]  # the interval of a zero-mean noise holds 0
  assert "split" not in table and "initial views" not in table  # the defaults go unsaid
  other = report.evaluation_table(_payload(runs, tau_occ=0.0, split="test",
                                           initial_views="sees-every-object"))
  assert "test split, initial views: sees-every-object" in other


def test_regenerate_rewrites_only_the_blocks_and_check_writes_nothing(tmp_path, capsys):
  results = tmp_path / "results"
  results.mkdir()
  payload = _payload(_runs({"matisse-g": lambda i, s: 2.0, "random": lambda i, s: 3.0}))
  (results / "evaluate_x.json").write_text(json.dumps(payload))
  docs = tmp_path / "results.md"
  docs.write_text("# Title\n\nhand text\n\n<!-- report: evaluate_x.json -->\nstale\n"
                  "<!-- /report -->\n\nmore hand text\n")
  assert cli.main(["report", str(results), "--docs", str(docs), "--check"]) == 1
  assert "stale" in docs.read_text()
  assert cli.main(["report", str(results), "--docs", str(docs)]) == 0
  text = docs.read_text()
  assert "stale" not in text and "| random | 3.50 | 3.00 |" in text
  assert text.startswith("# Title\n\nhand text\n") and text.endswith("more hand text\n")
  assert cli.main(["report", str(results), "--docs", str(docs), "--check"]) == 0
  capsys.readouterr()


def test_a_missing_result_file_leaves_the_docs_untouched(tmp_path, capsys):
  docs = tmp_path / "results.md"
  original = ("<!-- report: a.json -->\nold\n<!-- /report -->\n"
              "<!-- report: missing.json -->\nold\n<!-- /report -->\n")
  docs.write_text(original)
  payload = _payload(_runs({"matisse-g": lambda i, s: 2.0}))
  (tmp_path / "a.json").write_text(json.dumps(payload))
  with pytest.raises(SystemExit) as raised:
    cli.main(["report", str(tmp_path), "--docs", str(docs)])
  assert raised.value.code == 2
  assert "missing.json" in capsys.readouterr().err
  assert docs.read_text() == original


def test_a_result_of_another_format_or_planner_definition_exits_2_naming_both(tmp_path,
                                                                             capsys):
  docs = tmp_path / "results.md"
  original = "<!-- report: a.json -->\nold\n<!-- /report -->\n"
  docs.write_text(original)
  payload = _payload(_runs({"matisse-g": lambda i, s: 2.0, "occupancy-f": lambda i, s: 1.0}))
  cases = {
      # Format 1: no header; its occupancy-f was today's coverage-f.
      "result format 1": {k: v for k, v in payload.items()
                          if k not in ("format_version", "planner_definitions")},
      "planner 'occupancy-f' has definition 1 there, definition 2": dict(
          payload, planner_definitions=dict(payload["planner_definitions"], **{"occupancy-f": 1})),
  }
  for expected, bad in cases.items():
    (tmp_path / "a.json").write_text(json.dumps(bad))
    with pytest.raises(SystemExit) as raised:
      cli.main(["report", str(tmp_path), "--docs", str(docs)])
    assert raised.value.code == 2
    message = capsys.readouterr().err
    assert expected in message and "a.json" in message
    assert docs.read_text() == original
  (tmp_path / "a.json").write_text(json.dumps(payload))
  assert cli.main(["report", str(tmp_path), "--docs", str(docs)]) == 0
  assert "| occupancy-f |" in docs.read_text()


ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("docs", cli.REPORT_DOCS)
def test_the_shipped_result_tables_are_up_to_date(docs):
  assert report.regenerate(ROOT / "benchmarks" / "results", ROOT / docs, check=True) == []


def test_keyframe_sweep_and_sensitivity_tables_read_their_json(tmp_path):
  keyframes = report.render(ROOT / "benchmarks" / "results" / "keyframes")
  payload = json.loads((ROOT / "benchmarks" / "results" / "keyframes" / "013_apple.json")
                       .read_text())
  greedy, sequential = payload["methods"]["matisse-g"], payload["methods"]["sequential"]
  row = next(line for line in keyframes.splitlines() if line.startswith("| 013_apple "))
  cells = [c.strip() for c in row.strip("|").split("|")]
  assert cells[1:3] == [str(greedy["fit"]["views_to_plateau"]),
                        str(sequential["fit"]["views_to_plateau"])]
  assert cells[3] == f"{greedy['chamfer_mm'][7]:.2f}" and cells[5] == str(greedy["stop"])
  sweep = report.render(ROOT / "benchmarks" / "results" / "sweep_lam_object.json")
  assert sweep.count("| lam = ") == 5 and "| 1.000 |" in sweep
  # A sensitivity directory: one evaluate JSON per configuration.
  for lam, value in ((0.0, 3.0), (1.0, 2.0)):
    one = _payload(_runs({"matisse-g": lambda i, s, v=value: v}))
    one["config"] = {"lam": lam}
    (tmp_path / f"lam_{lam}.json").write_text(json.dumps(one))
  table = report.render(tmp_path)
  assert "| lam = 0 | 3.00 | 1.500 |" in table and "| lam = 1 | 2.00 | 1.000 |" in table


def test_a_directory_of_settings_gives_one_paired_table_with_the_sign_turned(tmp_path):
  for setting, shift in (("object", 1.0), ("room", -0.5)):
    one = _payload(_runs({"matisse-g": lambda i, s: 2.0, "occupancy-f": lambda i, s, d=shift:
                          2.0 + d, "no-ig": lambda i, s: 9.0}), tau_occ=0.0)
    one["setting"] = setting
    (tmp_path / f"{setting}.json").write_text(json.dumps(one))
  table = report.render(tmp_path)
  rows = [line for line in table.splitlines() if line.startswith("| test generator")]
  assert len(rows) == 2  # the ablation no-ig is not a headline baseline
  # Matisse-G minus the baseline: -1.00 where the baseline is 1 mm worse, exact (a shift).
  assert ("| object | dev | fixed budget | occupancy-f | 3.50 (3.50) | **-1.00 [-1.00, -1.00]** |"
          in rows[0])
  assert "| room | dev | fixed budget | occupancy-f |" in rows[1] and "**+0.50 [+0.50, +0.50]**" in rows[1]


def test_runs_with_an_empty_reconstruction_are_counted_and_left_out_of_the_cd():
  runs = _runs({"matisse-g": lambda i, s: 2.0, "random": lambda i, s: 3.0})
  runs[-1]["metrics"]["chamfer_mm"] = float("inf")  # random, scene b, seed 1
  payload = _payload(runs)
  diff = report.paired_differences(runs)["random"]["chamfer_mm"]
  assert diff["pairs"] == 3 and diff["mean"] == pytest.approx(1.0)
  row = next(line for line in report.evaluation_table(payload).splitlines()
             if line.startswith("| random "))
  assert "| 3.00 (1 empty) |" in row
