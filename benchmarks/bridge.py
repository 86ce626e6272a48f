"""Bridge overhead per planning step against the torch generator's own time.

One planning step at V = 8 views, Q = 4096 tokens, C = 8 channels with the
reference torch generator (``bridges.ReferenceGenerator``, 64 x 64 images):

* ``generator_forward``: the generator's forward in torch;
* ``inputs_to_torch``: building the step's ``ViewBatch`` the way the planner
  does (stacking the images, indexing the candidate poses already shared
  with torch);
* ``outputs_to_jax``: moving evidence [V, Q], features [V, Q, C] and the
  occupancy logits [64^3] to JAX (zero-copy DLPack, reports included),
  against an explicit copy (``copy=True``) and the NumPy route
  (``jnp.asarray(tensor.numpy())``) in the same process;
* ``logits_to_evidence``: when the generator returns raw attention logits
  [V, 2, Q, 69]: their transfer plus the mass-relative reduction in JAX, and
  the reduction in torch;
* ``overhead_fraction``: (inputs + outputs) / generator;
* the JAX side of the step for reference: the memory rebuild with
  uncertainty, and the compiled scoring step over N = 27 candidates
  (compile and steady state separately).

Run: ``python -m benchmarks.bridge`` (``--torch-threads N`` to pin torch's
intra-op threads, e.g. 1 on a loaded 2-core machine).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import torch

import bridges
import matisse_jax as mj
from benchmarks._common import block, report, time_compile, time_steady, write_results
from bridges import planner

NUM_VIEWS = 8
TOKEN_GRID = 16
NUM_TOKENS = TOKEN_GRID ** 3
CHANNELS = 8
IMAGE = 64
NUM_CANDIDATES = 27
CUBE_EDGE = 0.3


def _scene():
  positions = mj.cube_grid_positions(center=np.zeros(3), size=1.0, per_axis=3)
  positions = positions + jnp.array([0.0, 0.0, 0.05])  # no candidate at the cube centre
  intrinsics = mj.pinhole_intrinsics(IMAGE, IMAGE, fov_x_deg=50.0)
  cameras = mj.cameras_looking_at(positions, np.zeros(3), intrinsics=intrinsics, width=IMAGE,
                                  height=IMAGE)
  images = [torch.rand(3, IMAGE, IMAGE, generator=torch.Generator().manual_seed(i))
            for i in range(NUM_CANDIDATES)]
  return cameras, images


def measure() -> list[dict]:
  cameras, images = _scene()
  generator = bridges.ReferenceGenerator()
  raw_generator = bridges.ReferenceGenerator(return_logits=True)
  selected = list(range(NUM_VIEWS))
  poses = bridges.to_torch(cameras.world_from_camera, on_copy="allow").clone()
  poses[:, :3, 3] = poses[:, :3, 3] / CUBE_EDGE
  intrinsics = bridges.to_torch(cameras.intrinsics, on_copy="allow")
  shape = dict(V=NUM_VIEWS, Q=NUM_TOKENS, C=CHANNELS, image=IMAGE,
               torch_threads=torch.get_num_threads())
  records = []

  def inputs():
    index = torch.tensor(selected)
    return bridges.ViewBatch(images=torch.stack([images[i] for i in selected]),
                             world_from_camera=poses[index], intrinsics=intrinsics[index],
                             frames=index)

  views = inputs()
  inputs_s = time_steady(inputs, repeats=50)
  generator_s = time_steady(generator, views, repeats=10)
  output = generator(views)
  tensors = (output.evidence, output.token_features, output.occupancy_logits)
  nbytes = sum(t.numel() * t.element_size() for t in tensors)

  def zero_copy():
    return [bridges.to_jax(t, on_copy="raise") for t in tensors]

  def explicit_copy():
    return [bridges.to_jax(t, copy=True) for t in tensors]

  def numpy_route():
    return [jnp.asarray(t.numpy()) for t in tensors]

  bridges.reset_transfer_stats()
  zero_s = time_steady(zero_copy, repeats=50)
  stats = bridges.transfer_stats()
  if stats.copies:
    raise AssertionError(f"the output transfer copied: {stats}")
  copy_s = time_steady(explicit_copy, repeats=20)
  numpy_s = time_steady(numpy_route, repeats=20)
  for a, b in zip(zero_copy(), numpy_route()):
    if not np.array_equal(np.asarray(a), np.asarray(b)):
      raise AssertionError("zero-copy transfer and the NumPy route differ")

  records += [
      report("bridge.generator_forward", generator_s, "s", **shape),
      report("bridge.inputs_to_torch", inputs_s, "s", **shape),
      report("bridge.outputs_to_jax_zero_copy", zero_s, "s", **shape, bytes=nbytes,
             copies=stats.copies),
      report("bridge.outputs_to_jax_copy", copy_s, "s", **shape, bytes=nbytes),
      report("bridge.outputs_to_jax_numpy_route", numpy_s, "s", **shape, bytes=nbytes),
      report("bridge.overhead_fraction", (inputs_s + zero_s) / generator_s, "x", **shape,
             note="(inputs_to_torch + outputs_to_jax_zero_copy) / generator_forward"),
  ]

  # --- raw attention logits: reduction in JAX after a zero-copy move, or in torch --------
  raw = raw_generator(views)
  logits = raw.attention_logits
  span = dict(patch_start=raw.patch_start, patch_end=raw.patch_end)

  def jax_evidence():
    return bridges.mass_relative_evidence_jax(bridges.to_jax(logits, on_copy="raise"), **span)

  def torch_evidence():
    return bridges.to_jax(bridges.mass_relative_evidence(logits, **span), on_copy="raise")

  block(jax_evidence())
  jax_s = time_steady(jax_evidence, repeats=10)
  torch_s = time_steady(torch_evidence, repeats=10)
  if not np.allclose(np.asarray(jax_evidence()), np.asarray(torch_evidence()), rtol=1e-4,
                     atol=1e-6):
    raise AssertionError("JAX and torch evidence differ")
  logit_shape = dict(shape, logits=list(logits.shape))
  records += [
      report("bridge.logits_to_evidence_jax", jax_s, "s", **logit_shape),
      report("bridge.logits_to_evidence_torch", torch_s, "s", **logit_shape),
  ]

  # --- the JAX side of the step, for reference ---------------------------------------
  evidence, _, occupancy_logits = zero_copy()
  frames = jnp.arange(NUM_VIEWS, dtype=jnp.int32)

  def memory_step():
    memory = mj.memory_init(NUM_TOKENS, 5)
    for row in range(NUM_VIEWS):
      memory = mj.memory_update(memory, evidence[row:row + 1], frames[row:row + 1])
    uncertainty = mj.evidential_uncertainty(mj.accumulated_evidence(memory), 1.0)
    return uncertainty, planner.pool_occupancy(occupancy_logits > 0, TOKEN_GRID)

  memory_s = time_steady(memory_step, repeats=10)
  uncertainty, token_occupancy = memory_step()
  centers = planner.world_token_centers(cube_center=np.zeros(3), cube_edge=CUBE_EDGE,
                                        token_grid=TOKEN_GRID)
  acquired = jnp.zeros((NUM_VIEWS + 1, 3)).at[:NUM_VIEWS].set(cameras.center[:NUM_VIEWS])
  mask = jnp.arange(NUM_VIEWS + 1) < NUM_VIEWS
  available = jnp.arange(NUM_CANDIDATES) >= NUM_VIEWS
  args = (cameras, centers, token_occupancy, uncertainty, acquired, mask, available,
          jnp.float32(0.5), jnp.float32(0.3), None)
  static = dict(token_grid=TOKEN_GRID, token_size=CUBE_EDGE / TOKEN_GRID, metric="euclidean",
                visibility=())
  compile_s = time_compile(planner.score_step, *args, **static)
  score_s = time_steady(planner.score_step, *args, **static, repeats=20)
  records += [
      report("bridge.jax_memory_rebuild", memory_s, "s", **shape,
             note="memory_init + V memory_update + uncertainty + token pooling"),
      report("bridge.jax_score_step.compile", compile_s, "s", N=NUM_CANDIDATES, Q=NUM_TOKENS),
      report("bridge.jax_score_step.steady", score_s, "s", N=NUM_CANDIDATES, Q=NUM_TOKENS),
  ]
  return records


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--torch-threads", type=int, default=None,
                      help="torch intra-op threads (default: torch's own choice)")
  options = parser.parse_args(argv)
  if options.torch_threads is not None:
    torch.set_num_threads(options.torch_threads)
  write_results("bridge", measure(), torch_version=torch.__version__,
                jax_device=str(jax.devices()[0]))


if __name__ == "__main__":
  main()
