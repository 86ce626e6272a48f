"""The dtype policy: results follow the inputs' float dtype, the memory keeps its own."""

import jax
import jax.numpy as jnp
import numpy as np

import matisse_jax as mj


def _chain(dtype):
  memory = mj.memory_init(6, 3, dtype=dtype)
  evidence = jnp.asarray(np.linspace(0.0, 1.0, 6)[None], dtype)
  memory = mj.memory_update(memory, evidence, jnp.array([2]))
  uncertainty = mj.evidential_uncertainty(mj.accumulated_evidence(memory), 1.0)
  positions = jnp.asarray(np.eye(3), dtype)
  factor = mj.exploration_factor(positions, positions[:1], jnp.ones(1, bool), lam=0.5, ell=0.5)
  return memory, uncertainty, factor


def test_float32_stays_float32_even_with_x64_on():
  with jax.enable_x64(True):
    memory, uncertainty, factor = _chain(jnp.float32)
    # float64 evidence into a float32 memory is cast to the memory's dtype.
    memory = mj.memory_update(memory, jnp.ones((1, 6), jnp.float64), jnp.array([4]))
  assert memory.evidence.dtype == uncertainty.dtype == factor.dtype == jnp.float32


def test_float64_follows_the_input_with_x64_on():
  with jax.enable_x64(True):
    memory, uncertainty, factor = _chain(jnp.float64)
  assert memory.evidence.dtype == uncertainty.dtype == factor.dtype == jnp.float64


def test_a_scan_carry_keeps_its_dtype():
  def step(memory, frame):
    evidence = jnp.full((1, 4), 0.5, jnp.float64) * (frame + 1)
    return mj.memory_update(memory, evidence, frame[None]), None

  with jax.enable_x64(True):
    for dtype in (jnp.float32, jnp.float64):
      memory, _ = jax.lax.scan(step, mj.memory_init(4, 2, dtype=dtype), jnp.arange(3))
      assert memory.evidence.dtype == dtype
