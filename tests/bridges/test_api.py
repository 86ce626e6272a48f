"""The bridges package's curated API, and the torch boundary of matisse_jax."""

import inspect
import pathlib
import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")

import bridges  # noqa: E402


pytestmark = pytest.mark.usefixtures("one_torch_thread")


CONTRACT = ("to_jax", "to_torch", "TransferReport", "transfer_stats", "mass_relative_evidence",
            "mass_relative_evidence_jax", "SparseStructureGenerator", "GeneratorOutput",
            "ViewBatch", "ReferenceGenerator", "plan_with_generator", "attention_evidence",
            "CrossAttentionRecorder", "find_cross_attention")


def test_the_jax_evidence_is_the_cores_re_exported():
  from matisse_jax import attention_evidence
  for name in ("evidence_from_statistics_jax", "mass_relative_evidence_jax",
               "patch_attention_statistics_jax"):
    assert getattr(bridges, name) is getattr(attention_evidence, name)


def test_all_is_sorted_unique_and_documented():
  assert list(bridges.__all__) == sorted(set(bridges.__all__))
  for name in bridges.__all__:
    assert inspect.getdoc(getattr(bridges, name)), f"{name} has no docstring"


def test_the_issue_contract_is_exported():
  assert not [name for name in CONTRACT if name not in bridges.__all__]


# That matisse_jax imports without torch is checked in a fresh interpreter by
# tests/app/test_plots.py::test_importing_the_package_does_not_import_matplotlib (which imports
# matisse_jax, matisse_jax.app.plots and matisse_jax.sim.export and asserts that neither torch
# nor matplotlib was imported): one interpreter start for both boundaries.


def test_the_gpu_check_script_dry_runs_on_the_cpu(capsys):
  # The CUDA checks themselves need a GPU; this runs the same script on the
  # CPU so that its own code is exercised (the CUDA-only checks are skipped).
  from bridges import gpu_check
  assert gpu_check.main(["--device", "cpu"]) == 0
  assert "skipped" in capsys.readouterr().out


def test_shipped_code_never_imports_the_tests():
  root = pathlib.Path(__file__).resolve().parents[2]
  shipped = [*root.joinpath("bridges").rglob("*.py"), *root.joinpath("matisse_jax").rglob("*.py")]
  offenders = [str(path.relative_to(root)) for path in shipped
               if "from tests" in path.read_text() or "import tests" in path.read_text()]
  assert not offenders
