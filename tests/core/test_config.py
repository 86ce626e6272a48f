"""PlannerConfig: floats are leaves (vmappable), sizes are static, input is checked."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from matisse_jax import PlannerConfig, exploration_factor, planner_config


def test_paper_defaults():
  config = planner_config()
  assert float(config.alpha) == 1.0 and float(config.tau_occ) == pytest.approx(0.1)
  assert float(config.gamma) == pytest.approx(0.9) and config.horizon == 4
  assert config.budget == 5 and config.memory_depth == 5 and config.num_selected == 8
  assert not hasattr(config, "grid_size")  # the scene's, not configuration


def test_floats_are_leaves_and_sizes_are_static():
  config = planner_config(horizon=3)
  leaves, treedef = jax.tree_util.tree_flatten(config)
  assert len(leaves) == 5
  rebuilt = jax.tree_util.tree_unflatten(treedef, leaves)
  assert isinstance(rebuilt, PlannerConfig) and rebuilt.horizon == 3
  # A static size can drive shapes under jit.
  assert jax.jit(lambda c: jnp.zeros(c.horizon))(config).shape == (3,)


def test_vmap_over_a_batch_of_configurations_equals_a_loop():
  lams = np.array([0.0, 0.3, 0.9], np.float32)
  configs = planner_config(alpha=np.ones(3), lam=lams, ell=np.full(3, 0.5), gamma=np.full(3, 0.9),
                           tau_occ=np.full(3, 0.1))
  assert configs.batch_shape == (3,)
  candidates = jnp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.2, 0.1, 0.0]])
  acquired = jnp.array([[0.1, 0.0, 0.0]])
  mask = jnp.array([True])

  def factor(config):
    return exploration_factor(candidates, acquired, mask, lam=config.lam, ell=config.ell)

  batched = jax.vmap(factor)(configs)
  looped = np.stack([factor(planner_config(lam=lam)) for lam in lams])
  np.testing.assert_allclose(batched, looped, rtol=1e-6)
  assert not np.allclose(batched[0], batched[2])  # lam matters


@pytest.mark.parametrize("kwargs, name", [
    (dict(alpha=0.0), "alpha"), (dict(alpha=-1.0), "alpha"), (dict(lam=1.5), "lam"),
    (dict(ell=0.0), "ell"), (dict(gamma=0.0), "gamma"), (dict(gamma=1.2), "gamma"),
    (dict(tau_occ=-0.1), "tau_occ"), (dict(alpha=np.nan), "alpha"),
    (dict(memory_depth=0), "memory_depth"), (dict(num_selected=0), "num_selected"),
    (dict(horizon=0), "horizon"), (dict(budget=0), "budget"),
    (dict(alpha=np.ones(2), lam=np.ones(3)), "share one shape"),
])
def test_bad_configuration_raises(kwargs, name):
  with pytest.raises(ValueError, match=name):
    planner_config(**kwargs)


def test_scene_sizes_are_deprecated_and_ignored():
  with pytest.warns(DeprecationWarning, match="grid_size"):
    config = planner_config(grid_size=32, token_grid=8, metric="angular", lam=0.5)
  assert float(config.lam) == 0.5 and not hasattr(config, "metric")
  with pytest.raises(TypeError, match="unexpected"):
    planner_config(gird_size=32)
