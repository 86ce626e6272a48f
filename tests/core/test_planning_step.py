"""One greedy planning step composed from the public API: jit, no retrace, reference."""

import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import matisse_jax as mj
from matisse_jax import visibility
from tests.reference.visibility import sampled_visible_numpy
from matisse_jax.sim.voxelize import load_mesh, voxelize

ROOT = Path(__file__).resolve().parents[2]


def _setup():
  obj = voxelize(load_mesh("030_fork"))
  k = mj.pinhole_intrinsics(256, 256, fov_x_deg=60.0)
  positions = mj.cube_grid_positions(center=obj.center, size=1.0, per_axis=3)
  cameras = mj.cameras_looking_at(positions, obj.center, intrinsics=k, width=256, height=256)
  valid = mj.valid_positions(positions, obj.token_centers, obj.occupied_tokens,
                             token_size=obj.token_size, min_distance=0.05)
  return obj, k, positions, cameras, valid


def test_planning_step_matches_a_numpy_pipeline_and_does_not_retrace():
  obj, k, positions, cameras, valid = _setup()
  occupied = jnp.asarray(obj.occupied_tokens)
  traces = []

  @jax.jit
  def step(evidence, acquired_mask, lam):
    traces.append(None)
    uncertainty = mj.evidential_uncertainty(evidence, 1.0)
    gains = mj.scene_gains(cameras, obj.token_centers[None], occupied[None], uncertainty[None],
                           jnp.ones(1, bool), token_size=obj.token_size)
    factor = mj.exploration_factor(positions, positions, acquired_mask, lam=lam, ell=0.5)
    return mj.greedy_select(gains * factor, valid & ~acquired_mask), gains * factor

  # The visibility in plain NumPy (it does not depend on the evidence). Inside
  # the jitted step the occupancy is traced, so every token enters the buffer
  # (bound P) and the splats are the default for P.
  poses = np.asarray(cameras.world_from_camera)
  splats = visibility.resolve_splats(None, obj.occupied_tokens.size)
  visible = np.stack([sampled_visible_numpy(np.asarray(k), pose, 256, 256, obj.token_centers,
                                            obj.occupied_tokens, obj.token_size, splats=splats)
                      for pose in poses])
  rng = np.random.default_rng(0)
  for trial in range(3):
    evidence = rng.exponential(1.0, occupied.shape).astype(np.float32)
    acquired = np.zeros(len(positions), bool)
    acquired[rng.choice(np.flatnonzero(valid), size=trial + 1, replace=False)] = True
    choice, scores = step(evidence, acquired, 0.5)

    # The same step in plain NumPy.
    u = 1.0 / (1.0 + evidence)
    gains = (visible & obj.occupied_tokens) @ u / obj.occupied_tokens.sum()
    p, a = np.asarray(positions, np.float64), np.asarray(positions, np.float64)[acquired]
    rho = np.min(np.linalg.norm(p[:, None] - a[None], axis=-1), axis=1)
    expected_scores = gains * (1 - 0.5 * np.exp(-rho ** 2 / (2 * 0.25)))
    np.testing.assert_allclose(scores, expected_scores, rtol=1e-4, atol=1e-7)
    masked = np.where(np.asarray(valid) & ~acquired, expected_scores, -np.inf)
    assert int(choice) == int(np.argmax(masked))
  assert len(traces) == 1


# The greedy demo script (``python -m examples.greedy_demo --object 030_fork
# --budget 3``) runs once, in tests/app/test_cli.py::test_greedy_demo_example_prints_each_step,
# which checks this module's former assertions too (the stand-in note, three distinct views).
