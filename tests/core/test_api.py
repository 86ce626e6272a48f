"""The curated public API: every exported name exists, and the list is sorted."""

import inspect

import matisse_jax

CONTRACT = (
    "memory_init", "memory_update", "memory_vote", "accumulated_evidence", "fuse_features",
    "posterior", "evidential_uncertainty", "token_information_gain", "look_at",
    "visible_tokens", "visible_tokens_batched", "scene_information_gain",
    "exploration_factor", "greedy_select", "occupancy_change", "EvidenceMemory", "Camera",
    "PlannerConfig", "cube_grid_positions", "spherical_cap_positions", "valid_positions",
    "receding_horizon", "SearchResult", "PlannerState", "PlanningScene", "PLANNERS", "Planner",
    "register_planner", "init_state", "observe", "select_view", "candidate_scores",
    "candidate_gains", "exploration", "update_active", "SceneArrays")


def test_all_is_sorted_and_unique():
  assert list(matisse_jax.__all__) == sorted(set(matisse_jax.__all__))


def test_every_exported_name_exists_and_is_documented():
  for name in matisse_jax.__all__:
    obj = getattr(matisse_jax, name)
    assert inspect.getdoc(obj), f"{name} has no docstring"


def test_the_issue_contract_is_exported():
  missing = [name for name in CONTRACT if name not in matisse_jax.__all__]
  assert not missing


def test_no_torch_import_in_the_core_or_the_simulator():
  # The app may use torch for the trained generator (--generator trained, training), and
  # only inside functions: tests/repo/test_layers.py checks that importing the package loads
  # no torch.
  import pathlib
  root = pathlib.Path(matisse_jax.__file__).parent
  files = [path for path in root.rglob("*.py") if "app" not in path.relative_to(root).parts]
  offenders = [str(path) for path in files
               if "import torch" in path.read_text() or "from torch" in path.read_text()]
  assert files and not offenders


def test_the_version_is_written_in_one_place():
  import importlib.metadata
  import pathlib
  pyproject = (pathlib.Path(matisse_jax.__file__).parents[1] / "pyproject.toml").read_text()
  assert 'dynamic = ["version"]' in pyproject and '\nversion = "' not in pyproject
  assert importlib.metadata.version("matisse_jax") == matisse_jax.__version__


def test_every_deprecation_goes_through_the_one_helper():
  import pathlib
  root = pathlib.Path(matisse_jax.__file__).parents[1]
  helper = root / "matisse_jax" / "deprecation.py"
  files = [p for package in ("matisse_jax", "bridges") for p in (root / package).rglob("*.py")]
  import ast
  offenders = [str(p.relative_to(root)) for p in files if p != helper
               for node in ast.walk(ast.parse(p.read_text()))
               if isinstance(node, ast.Name) and node.id == "DeprecationWarning"]
  assert not offenders


def test_the_deprecation_helper_names_the_replacement_and_the_callers_line():
  import warnings
  from matisse_jax import deprecation

  def old_function():
    deprecation.warn("old_function()", "use new_function()")

  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    old_function()
    line = inspect.currentframe().f_lineno - 1
  assert len(caught) == 1 and caught[0].category is DeprecationWarning
  assert str(caught[0].message) == (
      "old_function() is deprecated: use new_function() (removed in the next release)")
  assert caught[0].filename == __file__ and caught[0].lineno == line
  getattr_ = deprecation.moved_names("pkg", {"pi": "math"})
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    assert abs(getattr_("pi") - 3.14159) < 1e-5
  assert "pkg.pi is deprecated: import it from math" in str(caught[0].message)
  try:
    getattr_("tau")
  except AttributeError as error:
    assert "'pkg' has no attribute 'tau'" in str(error)
  else:
    raise AssertionError("an unknown name must raise AttributeError")


def test_every_public_function_is_annotated():
  import typing
  missing = []
  for name in matisse_jax.__all__:
    obj = getattr(matisse_jax, name)
    if inspect.isclass(obj) or not callable(obj):
      continue
    function = inspect.unwrap(obj)
    hints = typing.get_type_hints(function)  # every annotation resolves
    parameters = [p.name for p in inspect.signature(function).parameters.values()
                  if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
    missing += [f"{name}({p})" for p in parameters if p not in hints]
    if "return" not in hints:
      missing.append(f"{name} -> ?")
  assert not missing
