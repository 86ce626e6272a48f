"""The DLPack and bridge checks on a CUDA device (prepared; NOT run in this project yet).

Run on a machine with a CUDA build of torch and a CUDA build of jax
(``jax[cuda12]``), from the repository root::

    python -m bridges.gpu_check            # prints one line per check
    python -m bridges.gpu_check --json out.json
    python -m bridges.gpu_check --device cpu   # a dry run of the script on the CPU

It exits with status 0 when every check passes, 1 when one fails, and 2
when torch or JAX cannot see a GPU (nothing is checked then). The checks:

* contiguous, transposed and bfloat16 CUDA tensors reach JAX's GPU device
  zero-copy (``data_ptr() == unsafe_buffer_pointer()``), and back;
* a strided slice is copied explicitly, with the reason reported;
* values written by a torch kernel on a side stream are what JAX reads
  (DLPack stream synchronization), and a JAX result is what torch reads;
* ``to_jax(..., device=cpu)`` and a CUDA array moved to torch's CPU are
  requested copies;
* the reference generator on CUDA gives the CPU's evidence, and a short
  ``plan_with_generator`` run on CUDA chooses the same views as on the CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
import traceback

import numpy as np


class Skipped(Exception):
  """A check that does not apply to the device (a CPU dry run)."""


def _checks(device: str):
  import jax
  import jax.numpy as jnp
  import torch

  import bridges
  import matisse_jax as mj
  from bridges import scenes

  gpu = torch.device(device)
  on_cuda = gpu.type == "cuda"

  def ptr_equal(array, tensor):
    return array.unsafe_buffer_pointer() == tensor.data_ptr()

  def contiguous():
    t = torch.randn(256, 128, device=gpu)
    a, r = bridges.to_jax(t, return_report=True, on_copy="raise")
    assert not r.copied and ptr_equal(a, t), r
    if on_cuda:
      assert "cuda" in r.device.lower() or "gpu" in r.device.lower(), r.device
    np.testing.assert_array_equal(np.asarray(a), t.cpu().numpy())

  def transposed_and_bf16():
    for t in (torch.randn(64, 32, device=gpu).T, torch.randn(64, device=gpu).bfloat16()):
      a, r = bridges.to_jax(t, return_report=True)
      assert not r.copied and ptr_equal(a, t), r

  def strided_copy():
    t = torch.randn(64, 64, device=gpu)[:, ::2]
    a, r = bridges.to_jax(t, return_report=True, on_copy="allow")
    assert r.copied and "strides" in r.reasons, r
    np.testing.assert_array_equal(np.asarray(a), t.cpu().numpy())

  def jax_to_torch():
    a = jnp.arange(4096.0).reshape(64, 64) * 2  # a fresh result of an async computation
    t, r = bridges.to_torch(a, return_report=True, on_copy="raise")
    assert not r.copied and t.device.type == gpu.type and ptr_equal(a, t), r
    np.testing.assert_array_equal(t.cpu().numpy(), np.asarray(a))

  def side_stream_sync():
    if not on_cuda:
      raise Skipped
    stream = torch.cuda.Stream()
    with torch.cuda.stream(stream):
      t = torch.zeros(1 << 22, device=gpu)
      for _ in range(20):
        t.add_(1.0)
      a = bridges.to_jax(t)
      total = float(jnp.sum(a))
    assert total == 20.0 * (1 << 22), total

  def requested_device_copies():
    if not on_cuda:
      raise Skipped
    t = torch.randn(32, device=gpu)
    a, r = bridges.to_jax(t, device=jax.devices("cpu")[0], return_report=True)
    assert r.copied and "device_requested" in r.reasons, r
    a = jnp.ones(16)
    t, r = bridges.to_torch(a, device="cpu", return_report=True)
    assert r.copied and t.device.type == "cpu", r

  def generator_on_cuda():
    views = scenes.views_on_a_circle(8)
    cpu = bridges.ReferenceGenerator()(views).evidence
    views_gpu = bridges.ViewBatch(**{k: (v.to(gpu) if isinstance(v, torch.Tensor) else v)
                                     for k, v in vars(views).items()})
    gen = bridges.ReferenceGenerator().to(gpu)
    out = gen(views_gpu)
    torch.testing.assert_close(out.evidence.cpu(), cpu, rtol=1e-3, atol=1e-4)
    evidence, report = bridges.to_jax(out.evidence, return_report=True, on_copy="raise")
    assert not report.copied and evidence.shape == (8, 4096)

  def planner_on_cuda():
    cameras = scenes.candidate_cameras()
    options = dict(cube_center=np.zeros(3), cube_edge=0.3,
                   config=mj.planner_config(budget=4, ell=0.3, tau_occ=0.0))
    cpu = bridges.plan_with_generator(bridges.ReferenceGenerator(), scenes.render, cameras,
                                      **options)
    cuda = bridges.plan_with_generator(bridges.ReferenceGenerator().to(gpu), scenes.render,
                                       cameras, **options)
    assert cpu.selected == cuda.selected, (cpu.selected, cuda.selected)

  return [contiguous, transposed_and_bf16, strided_copy, jax_to_torch, side_stream_sync,
          requested_device_copies, generator_on_cuda, planner_on_cuda]


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description="bridge checks on a CUDA device")
  parser.add_argument("--json", help="write the results to this file")
  parser.add_argument("--device", default="cuda:0",
                      help="torch device; 'cpu' is a dry run of the script itself")
  options = parser.parse_args(argv)
  import jax
  import torch
  if options.device != "cpu":
    has_jax_gpu = any(d.platform in ("gpu", "cuda") for d in jax.devices())
    if not torch.cuda.is_available() or not has_jax_gpu:
      print(f"no GPU: torch.cuda.is_available()={torch.cuda.is_available()}, "
            f"jax devices={jax.devices()}")
      return 2
  results = {}
  for check in _checks(options.device):
    try:
      check()
      results[check.__name__] = "ok"
    except Skipped:
      results[check.__name__] = "skipped"
    except Exception:  # report every check, keep going
      results[check.__name__] = traceback.format_exc(limit=3)
    print(f"{check.__name__}: {results[check.__name__].splitlines()[-1]}", flush=True)
  if options.json:
    name = torch.cuda.get_device_name(0) if options.device != "cpu" else "cpu"
    with open(options.json, "w") as f:
      json.dump(dict(torch=torch.__version__, jax=jax.__version__, device=name,
                     results=results), f, indent=2)
  return 0 if all(v in ("ok", "skipped") for v in results.values()) else 1


if __name__ == "__main__":
  sys.exit(main())
