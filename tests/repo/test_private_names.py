"""No shipped module reaches into another module's underscore names.

Shipped code is ``matisse_jax/``, ``bridges/``, ``benchmarks/`` and
``examples/``. A name with a leading underscore belongs to its module; a
package-private helper module (``matisse_jax._checks``,
``benchmarks._common``) may be imported inside its own top-level package
only, so ``bridges`` uses ``matisse_jax.checks``. Read by the AST: imports,
and attribute chains on imported modules, aliases included.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("matisse_jax", "bridges", "benchmarks", "examples")
FILES = sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))


def _is_module(dotted: str) -> bool:
  path = ROOT.joinpath(*dotted.split("."))
  return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def _private(name: str) -> bool:
  return name.startswith("_") and not name.startswith("__")


def _module_of(path: Path) -> str:
  parts = path.relative_to(ROOT).with_suffix("").parts
  return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def violations(path: Path, source: str | None = None) -> list[str]:
  """Uses of another module's underscore names in one file (or ``source`` as that file)."""
  own, package = _module_of(path), path.relative_to(ROOT).parts[0]
  tree = ast.parse(path.read_text() if source is None else source)
  found, modules = [], {}  # modules: local name -> dotted module it is bound to

  def check_dotted(dotted: str, line: int):
    parts = dotted.split(".")
    for index, part in enumerate(parts[1:], start=1):
      prefix = ".".join(parts[:index + 1])
      if _private(part):
        if _is_module(prefix) and parts[0] == package:
          continue  # a package-private module, inside its own package
        if ".".join(parts[:index]) != own:
          found.append(f"{line}: {prefix}")
        return
      if not _is_module(prefix):
        return  # an attribute of a module: not a module name any more

  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      for alias in node.names:
        if alias.name.split(".")[0] in PACKAGES:
          check_dotted(alias.name, node.lineno)
          modules[alias.asname or alias.name.split(".")[0]] = (
              alias.name if alias.asname else alias.name.split(".")[0])
    elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
      if node.module.split(".")[0] not in PACKAGES:
        continue
      for alias in node.names:
        dotted = f"{node.module}.{alias.name}"
        check_dotted(dotted, node.lineno)
        if _is_module(dotted):
          modules[alias.asname or alias.name] = dotted
  for node in ast.walk(tree):
    if isinstance(node, ast.Attribute):
      chain, base = [], node
      while isinstance(base, ast.Attribute):
        chain.append(base.attr)
        base = base.value
      if isinstance(base, ast.Name) and base.id in modules:
        check_dotted(".".join([modules[base.id], *reversed(chain)]), node.lineno)
  return sorted(set(found))


def test_no_module_uses_another_modules_underscore_names():
  assert len(FILES) > 50
  offenders = {str(path.relative_to(ROOT)): found for path in FILES if (found := violations(path))}
  assert not offenders


def test_the_scan_finds_what_it_forbids():
  # Each form on a file of bridges/ (a package of its own): a private function through an
  # alias, an imported private name, and matisse_jax's private helper module.
  source = ("from matisse_jax import memory as memory_lib\n"
            "from matisse_jax.scoring import exploration_factor\n"
            "from matisse_jax.visibility import default_compaction\n"
            "import matisse_jax._checks\n"
            "from matisse_jax import _checks\n"
            "from matisse_jax.planning import _static_items\n"
            "x = memory_lib._retained\n"
            "y = memory_lib.memory_update\n")
  got = violations(ROOT / "bridges" / "probe.py", source)
  assert got == sorted(["7: matisse_jax.memory._retained", "4: matisse_jax._checks",
                        "5: matisse_jax._checks", "6: matisse_jax.planning._static_items"])
