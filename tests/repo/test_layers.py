"""The layers import in one direction: core <- sim <- app, and core <- bridges.

The core (``matisse_jax/*.py``) may import jax, numpy, chex, the standard
library and other core modules (optax only inside the function that uses
it); ``matisse_jax.sim`` also the third-party simulator packages; the app
(``matisse_jax.app``) anything of the project; ``bridges`` the core and torch.
Shipped code never imports ``tests`` or ``benchmarks``.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "matisse_jax"
STDLIB = set(sys.stdlib_module_names)
CORE_THIRD_PARTY = {"jax", "jaxlib", "numpy", "chex"}
HEAVY = ("trimesh", "scipy", "embreex", "matplotlib", "orbax", "torch", "optax")


def _layer(path: Path) -> str:
  relative = path.relative_to(ROOT)
  if relative.parts[0] == "bridges":
    return "bridges"
  if relative.parts[1] in ("sim", "app"):
    return relative.parts[1]
  return "core"


def _imports(path: Path):
  """(module, top_level) of every import of a file; relative imports resolved."""
  tree = ast.parse(path.read_text(), filename=str(path))
  top_level = set(map(id, tree.body))
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      for alias in node.names:
        yield alias.name, id(node) in top_level
    elif isinstance(node, ast.ImportFrom):
      module = node.module or ""
      if node.level:
        package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-node.level])
        module = f"{package}.{module}" if module else package
      yield module, id(node) in top_level


def _layer_of_module(module: str) -> str | None:
  parts = module.split(".")
  if parts[0] == "bridges":
    return "bridges"
  if parts[0] in ("tests", "benchmarks"):
    return parts[0]
  if parts[0] != "matisse_jax":
    return None
  return parts[1] if len(parts) > 1 and parts[1] in ("sim", "app") else "core"


ALLOWED = {
    "core": {"core"},
    "sim": {"core", "sim"},
    "app": {"core", "sim", "app", "bridges"},
    "bridges": {"core", "bridges"},
}

FILES = sorted(PACKAGE.rglob("*.py")) + sorted((ROOT / "bridges").glob("*.py"))


def _violations(path: Path, layer: str) -> list[str]:
  """The imports of ``path`` that a module of ``layer`` may not make."""
  found = []
  for module, top_level in _imports(path):
    target = _layer_of_module(module)
    if target is not None:
      if target not in ALLOWED[layer]:
        found.append(f"{layer} module imports {module}")
    elif layer == "core" and top_level:
      root = module.split(".")[0]
      if not (root in STDLIB or root in CORE_THIRD_PARTY or root == "__future__"):
        found.append(f"core module imports {module} at import time")
  return found


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_follow_the_layers(path):
  assert not _violations(path, _layer(path))


def test_the_layer_rules_catch_imports_against_the_direction(tmp_path):
  module = tmp_path / "bad.py"
  module.write_text("import optax\nfrom matisse_jax.sim import scene\nimport tests.reference\n"
                    "def lazy():\n  import optax\n")
  assert _violations(module, "core") == [
      "core module imports optax at import time", "core module imports matisse_jax.sim",
      "core module imports tests.reference"]
  assert _violations(module, "sim") == ["sim module imports tests.reference"]
  assert _violations(module, "bridges") == ["bridges module imports matisse_jax.sim",
                                            "bridges module imports tests.reference"]


def test_import_matisse_jax_loads_no_heavy_dependency():
  code = ("import sys, matisse_jax; "
          f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       check=True).stdout.strip()
  assert out == "", f"import matisse_jax loaded {out}"


def test_the_moved_names_still_import_with_a_warning():
  code = ("import warnings, matisse_jax as mj\n"
          "with warnings.catch_warnings(record=True) as caught:\n"
          "  warnings.simplefilter('always')\n"
          "  fn = mj.greedy_keyframes\n"
          "from matisse_jax.sim import greedy_keyframes\n"
          "assert fn is greedy_keyframes and caught[0].category is DeprecationWarning\n")
  subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
