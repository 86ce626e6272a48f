"""The repository's docs are self-contained and the README's code runs."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TEXT_FILES = [p for p in ROOT.rglob("*") if p.is_file() and p.suffix in (".py", ".md", ".toml")
              and not any(part.startswith(".") or part in ("build", "dist") or
                          part.endswith(".egg-info") for part in p.relative_to(ROOT).parts)]


def python_blocks(path: Path) -> list[str]:
  return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.S | re.M)


def test_the_readme_shows_the_api_before_the_generators_internals():
  readme = (ROOT / "README.md").read_text()
  assert readme.index("## Quickstart") < readme.index("## API example") < readme.index(
      "token-layout finding")


def test_no_file_points_outside_the_repository():
  pattern = re.compile("DESIGN" + r"\.md|\.\./" + "shared")
  offenders = [str(p.relative_to(ROOT)) for p in TEXT_FILES if pattern.search(p.read_text())]
  assert not offenders


# Runs every block as its own __main__ script, one after the other in one interpreter:
# a block sees none of another's names, and the suite pays for one start-up and one
# import of JAX instead of one per block.
_RUN_BLOCKS = """
import runpy, sys, traceback
for path in sys.argv[1:]:
  try:
    runpy.run_path(path, run_name="__main__")
  except BaseException:
    traceback.print_exc()
    sys.exit(f"{path} failed")
"""


def test_the_code_blocks_of_the_readme_and_the_docs_run(tmp_path):
  blocks = [code for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
            for code in python_blocks(path)]
  assert len(python_blocks(ROOT / "README.md")) >= 1, "the README has an API example"
  scripts = []
  for number, code in enumerate(blocks):
    scripts.append(tmp_path / f"block_{number}.py")
    scripts[-1].write_text(code)
  run = subprocess.run([sys.executable, "-c", _RUN_BLOCKS, *map(str, scripts)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=600)
  assert run.returncode == 0, run.stderr[-2000:]


# Runs every example the way a user runs a script, `python examples/NAME.py --help`, one
# after the other in one interpreter: the script's folder first on the path, the
# repository's root off it, nothing of examples imported before.
_RUN_SCRIPTS = """
import runpy, sys
from pathlib import Path
root = str(Path.cwd())
for path in sys.argv[1:]:
  sys.path[:] = [str(Path(path).parent)] + [p for p in sys.path[1:] if p not in ("", root)]
  for name in [m for m in sys.modules if m == "examples" or m.startswith("examples.")
               or m in ("robot_loop",)]:
    del sys.modules[name]
  sys.argv = [path, "--help"]
  try:
    runpy.run_path(path, run_name="__main__")
  except SystemExit as stop:
    if stop.code not in (0, None):
      sys.exit(f"{path} exited {stop.code}")
  else:
    sys.exit(f"{path} --help did not exit")
"""


def test_every_example_runs_as_a_script():
  scripts = sorted(str(p) for p in (ROOT / "examples").glob("*.py") if p.name != "__init__.py")
  assert len(scripts) >= 7
  run = subprocess.run([sys.executable, "-c", _RUN_SCRIPTS, *scripts], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
  assert run.returncode == 0, run.stderr[-2000:]
  assert run.stdout.count("usage:") == len(scripts)
