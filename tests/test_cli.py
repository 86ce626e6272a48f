"""The ``matisse`` command: both demo generators run and report; the core stays torch-free."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _matisse(*args, timeout=300):
  return subprocess.run([sys.executable, "-m", "matisse_jax.cli", *args], cwd=ROOT,
                        capture_output=True, text=True, timeout=timeout, check=False)


def test_demo_with_the_geometric_stand_in_does_not_import_torch():
  code = ("import sys, matisse_jax.cli as cli; cli.main(['demo', '--object', '030_fork', "
          "'--budget', '2']); assert 'torch' not in sys.modules, 'torch was imported'")
  result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, check=False)
  assert result.returncode == 0, result.stderr
  assert "stand-in" in result.stdout
  assert "views chosen: [" in result.stdout


def test_demo_with_the_torch_reference_generator():
  pytest.importorskip("torch")
  result = _matisse("demo", "--generator", "torch-reference", "--budget", "2")
  assert result.returncode == 0, result.stderr
  assert "transfers:" in result.stdout and "copies: 0" in result.stdout
  assert "selected [" in result.stdout


def test_bad_arguments_exit_with_usage():
  result = _matisse("demo", "--generator", "sam3d")
  assert result.returncode == 2
  assert "invalid choice" in result.stderr
  result = _matisse("demo", "--object", "no_such_object", "--budget", "1")
  assert result.returncode == 2
  assert "matisse: error" in result.stderr and "no_such_object" in result.stderr
  assert "Traceback" not in result.stderr


def test_episode_example_runs_each_planner():
  result = subprocess.run([sys.executable, "-m", "examples.episode", "--object", "030_fork",
                           "--planners", "matisse-g,oracle"], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, check=False)
  assert result.returncode == 0, result.stderr
  rows = [line.split() for line in result.stdout.splitlines()
          if line.strip().startswith(("matisse-g", "oracle"))]
  assert [row[0] for row in rows] == ["matisse-g", "oracle"]
  assert "stand-in" in result.stdout
