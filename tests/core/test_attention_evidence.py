"""The JAX attention evidence is core code: it imports and runs where torch cannot be imported.

Its numbers are checked against torch and a NumPy loop in
tests/bridges/test_evidence.py (which needs torch).
"""

import pathlib
import subprocess
import sys

from matisse_jax import attention_evidence

ROOT = pathlib.Path(__file__).resolve().parents[2]

_WITHOUT_TORCH = """
import sys
sys.modules["torch"] = None  # any `import torch` now raises ImportError
import numpy as np
from matisse_jax import attention_evidence as ae
logits = np.random.default_rng(0).normal(size=(3, 2, 5, 9)).astype(np.float32)  # [V, H, Q, L]
evidence = np.asarray(ae.mass_relative_evidence_jax(logits, patch_start=1, patch_end=9))
assert evidence.shape == (3, 5) and np.all(np.isfinite(evidence)) and np.all(evidence >= 0)
mass, confidence = ae.patch_attention_statistics_jax(logits, patch_start=1, patch_end=9)
np.testing.assert_allclose(ae.evidence_from_statistics_jax(mass, confidence), evidence,
                           rtol=1e-6)
assert not any(name == "torch" or name.startswith("torch.") or name.startswith("bridges")
               for name, module in sys.modules.items() if module is not None)
print("ok")
"""


def test_it_imports_and_runs_with_torch_blocked():
  result = subprocess.run([sys.executable, "-c", _WITHOUT_TORCH], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, check=False)
  assert result.returncode == 0, result.stderr
  assert result.stdout.strip() == "ok"


def test_its_source_imports_no_torch_and_no_bridges():
  source = pathlib.Path(attention_evidence.__file__).read_text()
  for forbidden in ("import torch", "from torch", "import bridges", "from bridges"):
    assert forbidden not in source, forbidden
