"""Test configuration: XLA flags and a hypothesis profile sized for the 2-core CI machine."""

import os

from hypothesis import HealthCheck, settings

# The tests compile far more than they compute: LLVM's lowest optimization level takes
# about a sixth off the suite's CPU time. Set before any test starts a JAX backend, and
# inherited by the subprocesses the tests start (which add their flags to it).
os.environ["XLA_FLAGS"] = " ".join(
    filter(None, [os.environ.get("XLA_FLAGS"), "--xla_backend_optimization_level=0"]))

settings.register_profile(
    "ci", max_examples=int(os.environ.get("HYPOTHESIS_MAX_EXAMPLES", "30")), deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("thorough", max_examples=300, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


import pytest  # noqa: E402


@pytest.fixture(scope="module")
def one_torch_thread():
  """Pins torch to one intra-op thread for a module (small tensors; a loaded 2-core box)."""
  torch = pytest.importorskip("torch")
  threads = torch.get_num_threads()
  torch.set_num_threads(1)
  yield
  torch.set_num_threads(threads)
