"""The ``matisse`` command: both demo generators run and report; the core stays torch-free."""

import functools
import json
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from matisse_jax.app import cli, evaluation
from tests._fixtures import GRID, OBJECT_SAMPLES, object_case

ROOT = Path(__file__).resolve().parents[2]


def _matisse(*args, timeout=300):
  return subprocess.run([sys.executable, "-m", "matisse_jax.app.cli", *args], cwd=ROOT,
                        capture_output=True, text=True, timeout=timeout, check=False)


def _run_example(monkeypatch, capsys, module, *args):
  """Runs ``python -m module args`` in this process; returns its stdout.

  In-process, the script skips a fresh interpreter's imports and shares the
  programs this session has compiled; it still runs as ``__main__``.
  """
  monkeypatch.chdir(ROOT)
  monkeypatch.setattr(sys, "argv", [module, *args])
  capsys.readouterr()
  runpy.run_module(module, run_name="__main__")
  return capsys.readouterr().out


# The scene sizes of the other tests (tests/_fixtures.py) for the commands that build an
# object scene: what these tests check is the command and its outputs, not the scene size.
SMALL_SCENE = dict(width=64, height=64, **GRID)
_SMALL_SCENES = (
    "import functools; from matisse_jax import sim; "
    f"sim.object_scene = functools.partial(sim.object_scene, **{SMALL_SCENE!r}); "
    f"sim.precompute = functools.partial(sim.precompute, num_samples={OBJECT_SAMPLES}); ")


@pytest.fixture
def small_scenes(monkeypatch):
  """``sim.object_scene`` and ``sim.precompute`` (and evaluate's own names of them) at the
  small sizes, for this test: the fork is then the session's fork scene."""
  from matisse_jax import sim  # pylint: disable=import-outside-toplevel

  scene = functools.partial(sim.object_scene, **SMALL_SCENE)
  precompute_small = functools.partial(sim.precompute, num_samples=OBJECT_SAMPLES)
  for module in (sim, evaluation):
    monkeypatch.setattr(module, "object_scene", scene)
    monkeypatch.setattr(module, "precompute", precompute_small)


def test_demo_with_the_geometric_stand_in_writes_its_outputs(tmp_path):
  out = tmp_path / "out"
  argv = ["demo", "--object", "030_fork", "--tabletop", "-1", "--planners",
          "matisse-g,oracle", "--out", str(out)]
  code = (f"import sys; {_SMALL_SCENES}import matisse_jax.app.cli as cli; "
          f"rc = cli.main({argv!r}); "
          "assert 'torch' not in sys.modules, 'torch was imported'; sys.exit(rc)")
  result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, check=False)
  assert result.returncode == 0, result.stderr
  assert "stand-in" in result.stdout
  names = {"object_views.png", "object_metrics.png", "object_uncertainty.png", "object.glb",
           "results.json"}
  assert {p.name for p in out.iterdir()} == names
  runs = json.loads((out / "results.json").read_text())["runs"]
  assert [run["planner"] for run in runs] == ["matisse-g", "oracle"]
  assert runs[0]["views"][0] == runs[1]["views"][0]
  for run in runs:
    assert len(set(run["views"])) == len(run["views"]) >= 2
    assert len(run["metrics_per_view"]["chamfer_mm"]) == len(run["views"])
    assert run["metrics"]["chamfer_mm"] == run["metrics_per_view"]["chamfer_mm"][-1]


_BROKEN_SWEEP = """
import sys

class BrokenSweepModule:
  \"\"\"Makes the import of the sweep command fail, as a broken module or dependency would.\"\"\"

  def find_spec(self, name, path=None, target=None):
    if name == "matisse_jax.app.sweep_command":
      raise ImportError("simulated: the sweep command is broken")
    return None

sys.meta_path.insert(0, BrokenSweepModule())
from matisse_jax.app import cli
sys.exit(cli.main(sys.argv[1:]))
"""


@pytest.mark.parametrize("argv", [["sweep", "--help"], ["demo", "--help"]])
def test_a_broken_sweep_module_fails_loudly_instead_of_dropping_the_command(argv):
  result = subprocess.run([sys.executable, "-c", _BROKEN_SWEEP, *argv], cwd=ROOT,
                          capture_output=True, text=True, timeout=300, check=False)
  assert result.returncode == 1, result.stdout
  assert "ImportError: simulated: the sweep command is broken" in result.stderr
  assert "invalid choice" not in result.stderr


def test_demo_with_the_torch_reference_generator(capsys):
  # In-process: test_torch_bridge_demo_example_runs reuses its compiled programs.
  pytest.importorskip("torch")
  capsys.readouterr()
  assert cli.main(["demo", "--generator", "torch-reference", "--budget", "2"]) == 0
  out = capsys.readouterr().out
  assert "transfers:" in out and "copies: 0" in out
  assert "selected [" in out


def test_a_planner_registered_later_stays_out_of_the_demo_default(monkeypatch):
  """The demo's default is the built-in compiled planners, whatever was registered since
  (a registered name made every later `matisse demo` in the process exit 2)."""
  from matisse_jax import planning  # noqa: PLC0415

  monkeypatch.setitem(planning._REGISTRY, "test-later", planning.PLANNERS["random"])  # pylint: disable=protected-access
  default = cli.build_parser().parse_args(["demo"]).planners.split(",")
  assert "test-later" not in default and "matisse-g" in default
  assert evaluation.parse_planners(",".join(default)) == default


def test_bad_arguments_exit_with_usage(capsys):
  # The one run of ``python -m matisse_jax.cli`` as a process (its exit code).
  result = _matisse("demo", "--generator", "no-such-generator")
  assert result.returncode == 2
  assert "invalid choice" in result.stderr
  with pytest.raises(SystemExit) as raised:
    cli.main(["demo", "--object", "no_such_object", "--budget", "1"])
  assert raised.value.code == 2
  err = capsys.readouterr().err
  assert "matisse: error" in err and "no_such_object" in err
  assert "Traceback" not in err


def test_episode_example_runs_each_planner(monkeypatch, capsys, small_scenes):
  out = _run_example(monkeypatch, capsys, "examples.episode", "--object", "030_fork",
                     "--planners", "matisse-g,oracle")
  rows = [line.split() for line in out.splitlines()
          if line.strip().startswith(("matisse-g", "oracle"))]
  assert [row[0] for row in rows] == ["matisse-g", "oracle"]
  assert "stand-in" in out


def test_evaluate_writes_runs_and_summary(tmp_path, capsys, small_scenes):
  out = tmp_path / "eval.json"
  assert cli.main(["evaluate", "--setting", "object", "--mesh", "030_fork", "--planners",
                   "random,matisse-g", "--seeds", "0,1", "--json", str(out),
                   "--no-progress"]) == 0
  stdout = capsys.readouterr().out
  payload = json.loads(out.read_text())
  assert payload["format_version"] == 2
  assert payload["planner_definitions"] == {"random": 1, "matisse-g": 1}
  runs = payload["runs"]
  assert [(r["planner"], r["seed"]) for r in runs] == [
      ("random", 0), ("random", 1), ("matisse-g", 0), ("matisse-g", 1)]
  arrays = object_case("030_fork")[1]  # the scene the command built, at the same sizes
  for run in runs:
    assert run["scene"] == "030_fork" and run["setting"] == "object"
    assert run["views"][0] == evaluation.initial_view(arrays, run["seed"])
    assert all(bool(arrays.valid[v]) for v in run["views"])
    assert set(run["metrics"]) == {"chamfer_mm", "iou", "coverage", "mask_iou"}
  for planner in ("random", "matisse-g"):
    mine = [r for r in runs if r["planner"] == planner]
    for metric in ("chamfer_mm", "iou", "coverage"):
      expected = np.mean([r["metrics"][metric] for r in mine])
      assert payload["summary"][planner][metric] == pytest.approx(expected)
  assert "matisse-g" in stdout and "stand-in" in stdout


def _fails_with(argv, capsys, *needles):
  with pytest.raises(SystemExit) as raised:
    cli.main(argv)
  assert raised.value.code == 2
  err = capsys.readouterr().err
  assert "matisse: error" in err or "error:" in err
  for needle in needles:
    assert needle in err, err
  assert "Traceback" not in err


def test_evaluate_and_keyframes_reject_bad_input_and_leave_no_file(tmp_path, capsys):
  out = tmp_path / "out.json"
  flat = tmp_path / "flat.stl"
  trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]],
                  faces=[[0, 1, 2], [1, 3, 2]]).export(flat)
  unreadable = tmp_path / "garbage.obj"
  unreadable.write_text("this is not a mesh\n")
  base = ["evaluate", "--json", str(out), "--no-progress"]
  _fails_with(base + ["--mesh", "no_such_object"], capsys, "no_such_object")
  _fails_with(base + ["--mesh", str(flat)], capsys, "flat.stl")
  _fails_with(base + ["--mesh", str(unreadable)], capsys, "garbage.obj")
  _fails_with(base + ["--mesh", "030_fork", "--planners", "greedy"], capsys, "greedy")
  _fails_with(base + ["--mesh", "030_fork", "--seeds", "x"], capsys, "--seeds")
  _fails_with(base + ["--setting", "kitchen"], capsys, "kitchen")
  _fails_with(["keyframes", "--mesh", "030_fork", "--frames", "20", "--json", str(out)],
              capsys, "--frames")
  _fails_with(["keyframes", "--mesh", str(flat), "--json", str(out)], capsys, "flat.stl")
  assert list(tmp_path.iterdir()) == [flat, unreadable] or set(tmp_path.iterdir()) == {
      flat, unreadable}


def test_keyframes_writes_both_curves_and_a_plot(tmp_path, capsys, monkeypatch):
  """The command's JSON, plot and table; on the small scene sizes of the other tests (a 32^3
  grid, 8^3 tokens, 256 samples): what is checked is the command, not the scene size."""
  from matisse_jax import sim  # pylint: disable=import-outside-toplevel
  from matisse_jax.sim import trajectory  # pylint: disable=import-outside-toplevel

  monkeypatch.setattr(trajectory, "trajectory_scene", functools.partial(
      trajectory.trajectory_scene, **GRID))
  monkeypatch.setattr(sim, "precompute", functools.partial(sim.precompute,
                                                           num_samples=OBJECT_SAMPLES))
  out = tmp_path / "kf.json"
  assert cli.main(["keyframes", "--mesh", "030_fork", "--frames", "96", "--budget", "6",
                   "--width", "64", "--height", "64", "--json", str(out)]) == 0
  payload = json.loads(out.read_text())
  assert (tmp_path / "kf.png").is_file()
  greedy, sequential = payload["methods"]["matisse-g"], payload["methods"]["sequential"]
  assert sequential["views"] == list(range(96)) and len(sequential["chamfer_mm"]) == 96
  assert len(greedy["views"]) == 6 == len(set(greedy["views"]))
  assert greedy["views"][0] == payload["initial_frame"]
  for method in (greedy, sequential):
    assert 1 <= method["fit"]["views_to_plateau"] and 1 <= method["stop"] <= len(method["views"])
  assert "views to plateau" in capsys.readouterr().out


def test_greedy_demo_example_prints_each_step(monkeypatch, capsys):
  # Also the run of test_planning_step (the same command, run once for both).
  out = _run_example(monkeypatch, capsys, "examples.greedy_demo", "--object", "030_fork",
                     "--budget", "3")
  lines = out.splitlines()
  assert any("stand-in" in line for line in lines)
  steps = [line.split() for line in lines if line.strip()[:1].isdigit()]
  assert [int(row[0]) for row in steps] == [0, 1, 2]
  chosen = [int(row[1]) for row in steps]
  assert len(set(chosen)) == 3 and f"views chosen: {sorted(chosen)}" in out


def test_torch_bridge_demo_example_runs(monkeypatch, capsys):
  pytest.importorskip("torch")
  out = _run_example(monkeypatch, capsys, "examples.torch_bridge_demo", "--budget", "2")
  assert "copies: 0" in out and "selected [" in out
