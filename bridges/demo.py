"""A torch generator in the planning loop: generator calls in torch, planning in JAX.

Runs :func:`bridges.plan_with_generator` with the reference torch generator
(``bridges.ReferenceGenerator``: real torch code, random untrained weights,
so its occupancy is not a reconstruction) on 30 candidates on a spherical
cap around a ball. The images the generator sees are a shaded ball ray-cast
in NumPy (no simulator is involved). Every step prints the views given to
the generator, the choice, the occupancy change, and where the time went;
the end prints the DLPack transfer counters (all zero-copy on a CPU).

Run: ``matisse demo --generator torch-reference [--budget 5] [--logits]`` (or
``python -m examples.torch_bridge_demo``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import bridges
import matisse_jax as mj

SIZE = 64
BALL_RADIUS = 0.1  # metres; the canonical cube has a 0.3 m edge around it
CUBE_EDGE = 0.3


def render_ball(camera_from_world: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
  """[3, H, W] float32 image of a Lambertian ball at the origin (ray casting)."""
  pixels = np.stack(np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5,
                                indexing="xy"), axis=-1)  # [H, W, 2] (u, v)
  rays = np.concatenate([(pixels - intrinsics[:2, 2]) / np.diag(intrinsics)[:2],
                         np.ones((SIZE, SIZE, 1))], axis=-1)
  rotation = camera_from_world[:3, :3].T  # world from camera
  origin = -rotation @ camera_from_world[:3, 3]
  directions = rays @ rotation.T
  directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
  # |origin + s d|^2 = r^2  ->  s^2 + 2 (o . d) s + |o|^2 - r^2 = 0
  b = directions @ origin
  disc = b * b - (origin @ origin - BALL_RADIUS ** 2)
  hit = disc > 0
  s = -b - np.sqrt(np.where(hit, disc, 0.0))
  normal = (origin + s[..., None] * directions) / BALL_RADIUS
  light = np.array([0.3, -0.4, 0.87]) / np.linalg.norm([0.3, -0.4, 0.87])
  shade = np.clip(normal @ light, 0.05, 1.0)
  color = np.array([0.8, 0.35, 0.2])
  image = np.where(hit[..., None], shade[..., None] * color, 0.5)
  return np.moveaxis(image, -1, 0).astype(np.float32)


def add_arguments(parser: argparse.ArgumentParser) -> None:
  """The demo's command-line options (shared with ``matisse demo``)."""
  parser.add_argument("--logits", action="store_true",
                      help="the generator returns raw attention logits; evidence in JAX")


def run(options: argparse.Namespace, *, generator=None, label: str | None = None) -> None:
  """Runs the torch-in-the-loop demo with parsed options.

  Args:
    options: ``budget`` and ``logits``.
    generator: the generator in the loop (default: the reference generator).
    label: what to call it in the output.
  """

  positions = mj.spherical_cap_positions(center=np.zeros(3), radius=0.6, half_angle_deg=75.0,
                                         count=30)
  intrinsics = mj.pinhole_intrinsics(SIZE, SIZE, fov_x_deg=40.0)
  cameras = mj.cameras_looking_at(positions, np.zeros(3), intrinsics=intrinsics, width=SIZE,
                                  height=SIZE)
  camera_from_world = np.asarray(cameras.camera_from_world)
  k = np.asarray(cameras.intrinsics)
  if generator is None:
    generator = bridges.ReferenceGenerator(return_logits=options.logits)
    label = "the reference torch generator (random, untrained weights)"
  print(f"generator: {label}")

  bridges.reset_transfer_stats()
  start = time.perf_counter()
  result = bridges.plan_with_generator(
      generator, lambda i: render_ball(camera_from_world[i], k[i]), cameras,
      cube_center=np.zeros(3), cube_edge=CUBE_EDGE,
      config=mj.planner_config(budget=options.budget, ell=0.3))
  total = time.perf_counter() - start

  for step in result.steps:
    change = "-" if step.occupancy_change is None else f"{step.occupancy_change:.3f}"
    times = " ".join(f"{name}={seconds * 1e3:.1f}ms" for name, seconds in step.timings.items())
    print(f"views={list(step.views)} -> choice={step.choice} delta={change} {times}")
  stats = bridges.transfer_stats()
  print(f"selected {list(result.selected)} (stop: {result.stop_reason}) in {total:.2f} s "
        "(the first step includes JAX compilation)")
  print(f"transfers: {stats.transfers}, zero-copy: {stats.zero_copy}, copies: {stats.copies}")
  print(f"mean uncertainty of the occupied tokens: "
        f"{float(result.uncertainty[result.token_occupancy].mean()):.3f}")


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--budget", type=int, default=5)
  add_arguments(parser)
  run(parser.parse_args(argv))


if __name__ == "__main__":
  main()
