"""Test configuration: XLA flags and a hypothesis profile sized for the 2-core CI machine."""

import os
import shutil
import tempfile

from hypothesis import HealthCheck, settings

# The tests compile far more than they compute: LLVM's lowest optimization level takes
# about a sixth off the suite's CPU time. Set before any test starts a JAX backend, and
# inherited by the subprocesses the tests start (which add their flags to it).
os.environ["XLA_FLAGS"] = " ".join(
    filter(None, [os.environ.get("XLA_FLAGS"), "--xla_backend_optimization_level=0"]))

# One persistent compilation cache per test run, for the processes the tests start (the
# CLI, the examples, the docs' commands, killed and resumed sweeps): they inherit it through
# the environment, so a program one of them compiled is loaded, not compiled again, by the
# next. The run deletes it at its end. The pytest processes themselves do not use it: their
# tests rarely build the same program twice, and JAX's in-memory cache already serves those
# (a shared cache measured about 1% hits there, at the cost of writing every program).
# Tests of the cache itself start their processes without it.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
  os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="matisse-test-jax-cache-")
  os.environ["MATISSE_TEST_CACHE_OWNER"] = str(os.getpid())
  os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
  os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"

import jax  # noqa: E402

jax.config.update("jax_enable_compilation_cache", False)

settings.register_profile(
    "ci", max_examples=int(os.environ.get("HYPOTHESIS_MAX_EXAMPLES", "30")), deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("thorough", max_examples=300, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


import pytest  # noqa: E402


def pytest_unconfigure(config):
  """The process that made the run's compilation cache deletes it (not the workers)."""
  del config
  if os.environ.get("MATISSE_TEST_CACHE_OWNER") == str(os.getpid()):
    shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


# Every compiled XLA:CPU program keeps its machine code in about three memory mappings per
# kernel (a small jitted function measured 37 mappings), and JAX's caches keep every program
# a process compiled. A test process that ran three quarters of the suite reached Linux's
# default limit of 65,530 mappings per process, and its next compilation crashed in XLA (a
# segmentation fault). So a test process drops its compiled programs when it moves on to
# another test file while it holds more than _MAX_MAPPINGS mappings (read from /proc, where
# there is one); the largest file measured adds about 9,000. The bound trades CPU time for
# memory: programs that several files share (a scene's, say) are compiled again after a
# drop. Measured on the whole suite, two workers, in one sitting: a bound of 20,000 (the
# files in another order too) took 10% more CPU time than keeping every program, for a peak
# of 3.5 GB per process instead of at least 5.2 GB. 40,000 leaves room for the largest file
# and should drop the programs about once per worker in a two-worker run (not measured so).
_MAX_MAPPINGS = int(os.environ.get("MATISSE_TEST_MAX_MAPPINGS", "40000"))


def _mappings() -> int:
  try:
    with open("/proc/self/maps", "rb") as maps:
      return sum(1 for _ in maps)
  except OSError:
    return 0


def pytest_runtest_teardown(item, nextitem):
  """Between two test files: drops the compiled programs past _MAX_MAPPINGS mappings."""
  if nextitem is not None and nextitem.path != item.path and _mappings() > _MAX_MAPPINGS:
    jax.clear_caches()


@pytest.fixture(scope="module")
def one_torch_thread():
  """Pins torch to one intra-op thread for a module (small tensors; a loaded 2-core box)."""
  torch = pytest.importorskip("torch")
  threads = torch.get_num_threads()
  torch.set_num_threads(1)
  yield
  torch.set_num_threads(threads)


# MATISSE_TEST_COMPILES=DIR: each pytest process writes, per test, the XLA backend
# compilations it caused and their seconds to DIR/compiles-<pid>.json (a measurement aid;
# nothing reads it in the suite).
_COMPILES_DIR = os.environ.get("MATISSE_TEST_COMPILES")
if _COMPILES_DIR:
  import json
  import time

  import jax

  _compiles = {"count": 0, "seconds": 0.0}
  _per_test = {}

  def _count_compile(event, duration, **_):
    if event == "/jax/core/compile/backend_compile_duration":
      _compiles["count"] += 1
      _compiles["seconds"] += duration

  jax.monitoring.register_event_duration_secs_listener(_count_compile)

  @pytest.hookimpl(hookwrapper=True)
  def pytest_runtest_protocol(item, nextitem):
    count, seconds, start = _compiles["count"], _compiles["seconds"], time.perf_counter()
    yield
    _per_test[item.nodeid] = {"compiles": _compiles["count"] - count,
                              "compile_s": round(_compiles["seconds"] - seconds, 3),
                              "wall_s": round(time.perf_counter() - start, 3)}

  def pytest_sessionfinish(session):
    os.makedirs(_COMPILES_DIR, exist_ok=True)
    with open(os.path.join(_COMPILES_DIR, f"compiles-{os.getpid()}.json"), "w") as f:
      json.dump(_per_test, f, indent=0)
