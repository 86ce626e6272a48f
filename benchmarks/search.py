"""Receding-horizon search (L = 4, gamma = 0.9): compiled JAX against plain Python.

Figures, each timed in this process next to its reference (compile time and
steady state separately, medians of repeated calls, blocking on every leaf):

- exhaustive search of N = 27 (3x3x3 grid in a 1 m cube, Euclidean) and
  N = 30 (30 equal-area points on a 30 degree cap, angular) against a plain
  Python ``itertools`` brute force, run once in full on the same problem;
- the certified exact search (best-first branch and bound) on the room
  setting, N = 512 (8x8x8 grid in a 6 m cube), with realistic gains (the
  voxelized YCB mustard bottle, uniform uncertainty U = 1, object-balanced
  gain of every candidate, the best candidate already acquired) and with
  random gains, against a plain Python/NumPy depth-first branch and bound;
  the brute force (6.8e10 branches) is extrapolated from the N = 27 run;
- the beam search at N = 512, and how often its result differs from the
  certified optimum over 25 realistic (varying first view) and 25 random
  instances, and over the realistic ones with a stronger exploration
  penalty (lam = 1, ell = 1.5 m);
- the certified search vmapped over a batch of 8 realistic problems.

Run: ``python -m benchmarks.search``.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

import matisse_jax as mj
from benchmarks._common import block, report, time_compile, time_steady, write_results
from tests.reference.search import brute_force, reference_branch_and_bound
from matisse_jax.search import DEFAULT_BEAM_WIDTH, receding_horizon
from matisse_jax.sim.voxelize import load_mesh, voxelize

HORIZON = 4
GAMMA = 0.9
LAM = 0.5  # the provisional default of planner_config
ELL_M = 0.5  # object and room settings (Table 6)
ELL_RAD = math.radians(30.0)  # tabletop setting
TARGET_EXHAUSTIVE_S = 5e-3  # N = 27, L = 4
TARGET_CERTIFIED_S = 0.2  # N = 512, L = 4
INSTANCES = 25  # of each kind, for the beam comparison


def _object_problem(seed=0):
  """N = 27: a 3x3x3 grid in a 1 m cube around an object at the origin."""
  rng = np.random.default_rng(seed)
  positions = np.asarray(mj.cube_grid_positions(center=np.zeros(3), size=1.0, per_axis=3))
  valid = np.linalg.norm(positions, axis=1) > 0.25  # the centre is inside the object
  gains = rng.uniform(0.05, 0.4, len(positions)).astype(np.float32)
  acquired = positions[[int(np.argmax(np.where(valid, gains, -1)))]]
  return (gains, positions, acquired, np.array([True]), valid), dict(metric="euclidean",
                                                                     ell=ELL_M)


def _tabletop_problem(seed=1):
  """N = 30: equal-area points on a 30 degree cap, angular distances."""
  rng = np.random.default_rng(seed)
  center = np.zeros(3, np.float32)
  positions = np.asarray(mj.spherical_cap_positions(center=center, radius=1.0,
                                                    half_angle_deg=30.0, count=30))
  gains = rng.uniform(0.05, 0.4, len(positions)).astype(np.float32)
  valid = np.ones(len(positions), bool)
  acquired = positions[[0]]
  return (gains, positions, acquired, np.array([True]), valid), dict(metric="angular",
                                                                     ell=ELL_RAD,
                                                                     center=center)


def room_gains():
  """Realistic room-setting gains: the mustard bottle seen from an 8x8x8 grid.

  Returns:
    ``(gains [512], positions [512, 3], valid [512])`` as NumPy arrays.
  """
  obj = voxelize(load_mesh("006_mustard_bottle"))
  positions = mj.cube_grid_positions(center=obj.center, size=6.0, per_axis=8)
  intrinsics = mj.pinhole_intrinsics(640, 480, fov_x_deg=60)
  cameras = mj.cameras_looking_at(positions, obj.center, intrinsics=intrinsics, width=640,
                                  height=480)
  occupied = obj.occupied_tokens
  valid = mj.valid_positions(positions, obj.token_centers, occupied, token_size=obj.token_size,
                             min_distance=0.3)
  uncertainty = np.ones((1, occupied.size), np.float32)
  gains = mj.scene_gains(cameras, obj.token_centers[None], occupied[None], uncertainty,
                         np.array([True]), token_size=obj.token_size)
  return np.asarray(gains), np.asarray(positions), np.asarray(valid)


def _planner(**options):
  """A planner over (problem arrays, gamma, lam, ell[, center]); jit or vmap it."""

  def plan(gains, candidates, acquired, mask, valid, gamma, lam, ell, center=None):
    return receding_horizon(gains, candidates, acquired, mask, valid, horizon=HORIZON,
                            gamma=gamma, lam=lam, ell=ell, center=center, **options)

  return plan


def _args(problem, params):
  scalars = tuple(jnp.float32(v) for v in (GAMMA, params.get("lam", LAM), params["ell"]))
  extra = () if params.get("center") is None else (jnp.asarray(params["center"]),)
  return tuple(jnp.asarray(x) for x in problem) + scalars + extra


def _reference_kwargs(params):
  return dict(horizon=HORIZON, gamma=GAMMA, lam=LAM, ell=params["ell"],
              metric=params["metric"], center=params.get("center"))


def _exhaustive_figures(name, problem, params):
  metric = params["metric"]
  plan = jax.jit(_planner(method="exhaustive", metric=metric))
  args = _args(problem, params)
  compile_s = time_compile(plan, *args)
  steady_s = time_steady(plan, *args, repeats=50)
  result = block(plan(*args))
  start = time.perf_counter()
  best, best_branch, _ = brute_force(*problem, **_reference_kwargs(params))
  reference_s = time.perf_counter() - start
  num = len(problem[0])
  valid = int(np.sum(problem[4]))
  branches = math.perm(valid, HORIZON)
  same = (tuple(int(c) for c in np.asarray(result.branch)) == best_branch
          and abs(float(result.score) - best) <= 1e-5 * best)
  if not same:
    raise AssertionError(f"{name}: exhaustive search differs from the brute force")
  shape = dict(N=num, valid=valid, L=HORIZON, metric=metric)
  target = {}
  if num == 27:
    target = dict(target_s=TARGET_EXHAUSTIVE_S, meets_target=bool(steady_s <= TARGET_EXHAUSTIVE_S))
  records = [
      report(f"search.{name}.compile", compile_s, "s", **shape),
      report(f"search.{name}.steady", steady_s, "s", **shape, **target),
      report(f"search.{name}.python_brute_force", reference_s, "s", **shape,
             branches=branches, note="itertools over all branches, run once in full"),
      report(f"search.{name}.speedup_vs_python", reference_s / steady_s, "x", **shape,
             identical=same),
  ]
  return records, reference_s / branches


def _room_instances(gains, positions, valid, rng):
  """Realistic instances (the first view varies) and random-gain instances."""
  choices = rng.choice(np.flatnonzero(valid), INSTANCES, replace=False)
  realistic = [(gains, positions, positions[[c]], np.array([True]), valid) for c in choices]
  random = [(rng.uniform(0.0, 1.0, len(gains)).astype(np.float32), positions,
             positions[[c]], np.array([True]), valid)
            for c in rng.choice(np.flatnonzero(valid), INSTANCES, replace=False)]
  return realistic, random


def measure() -> list[dict]:
  records = []
  problem, params = _object_problem()
  object_records, seconds_per_branch = _exhaustive_figures("exhaustive_n27", problem, params)
  records += object_records
  problem, params = _tabletop_problem()
  records += _exhaustive_figures("exhaustive_n30", problem, params)[0]

  # --- certified exact search, room setting -------------------------------------
  gains, positions, valid = room_gains()
  start_view = int(np.argmax(np.where(valid, gains, -1.0)))
  realistic = (gains, positions, positions[[start_view]], np.array([True]), valid)
  rng = np.random.default_rng(0)
  random_gains = (rng.uniform(0.0, 1.0, len(gains)).astype(np.float32),) + realistic[1:]
  room = dict(metric="euclidean", ell=ELL_M)
  exact = jax.jit(_planner(method="auto"))
  beam = jax.jit(_planner(method="beam"))
  num = len(gains)
  shape = dict(N=num, valid=int(valid.sum()), L=HORIZON)
  brute_force_branches = math.perm(int(valid.sum()), HORIZON)
  for label, problem in (("realistic", realistic), ("random", random_gains)):
    args = _args(problem, room)
    compile_s = time_compile(exact, *args)
    steady_s = time_steady(exact, *args, repeats=20)
    result = block(exact(*args))
    start = time.perf_counter()
    best, best_branch, nodes = reference_branch_and_bound(*problem, **_reference_kwargs(room))
    reference_s = time.perf_counter() - start
    certified = bool(result.certified)
    same = abs(float(result.score) - best) <= 1e-5 * best
    if not (certified and same):
      raise AssertionError(f"certified search on {label} gains: certified={certified}, "
                           f"score {float(result.score)} vs reference {best}")
    if label == "realistic":  # the random instance runs the same compiled program
      records.append(report("search.certified_n512.compile", compile_s, "s", **shape))
    records += [
        report(f"search.certified_n512_{label}.steady", steady_s, "s", **shape,
               certified=certified, target_s=TARGET_CERTIFIED_S,
               meets_target=bool(steady_s <= TARGET_CERTIFIED_S),
               branch=[int(c) for c in np.asarray(result.branch)]),
        report(f"search.certified_n512_{label}.python_branch_and_bound", reference_s, "s",
               **shape, expanded_prefixes=nodes,
               note="depth-first, float64, includes its 512x512 factor table"),
        report(f"search.certified_n512_{label}.speedup_vs_python_branch_and_bound",
               reference_s / steady_s, "x", **shape, same_score=same,
               same_branch=tuple(int(c) for c in np.asarray(result.branch)) == best_branch),
        report(f"search.certified_n512_{label}.python_brute_force_extrapolated",
               seconds_per_branch * brute_force_branches, "s", **shape,
               branches=brute_force_branches,
               note="seconds per branch of the N = 27 brute force times the branch count"),
        report(f"search.certified_n512_{label}.speedup_vs_brute_force_extrapolated",
               seconds_per_branch * brute_force_branches / steady_s, "x", **shape),
    ]
    if label == "realistic":
      beam_args = args
  compile_s = time_compile(beam, *beam_args)
  steady_s = time_steady(beam, *beam_args, repeats=20)
  records += [
      report("search.beam_n512.compile", compile_s, "s", **shape, width=DEFAULT_BEAM_WIDTH),
      report("search.beam_n512.steady", steady_s, "s", **shape, width=DEFAULT_BEAM_WIDTH),
  ]

  # --- beam against the certified optimum ----------------------------------------
  realistic_set, random_set = _room_instances(gains, positions, valid,
                                              np.random.default_rng(1))
  strong = dict(lam=1.0, ell=1.5)  # a stronger, longer-range exploration penalty
  for label, instances, config in (("realistic", realistic_set, {}),
                                   ("random", random_set, {}),
                                   ("realistic_lam1_ell1.5", realistic_set, strong)):
    differ, regrets, certified, beam_certified, seconds = 0, [], 0, 0, []
    for problem in instances:
      args = _args(problem, dict(room, **config))
      start = time.perf_counter()
      optimum = block(exact(*args))
      seconds.append(time.perf_counter() - start)
      approx = beam(*args)
      certified += bool(optimum.certified)
      beam_certified += bool(approx.certified)
      regret = (float(optimum.score) - float(approx.score)) / float(optimum.score)
      regrets.append(regret)
      differ += regret > 1e-6
    records.append(report(
        f"search.beam_n512_vs_certified_{label}", differ / len(instances), "fraction",
        **shape, lam=config.get("lam", LAM), ell=config.get("ell", ELL_M),
        width=DEFAULT_BEAM_WIDTH, instances=len(instances), differ=differ,
        exact_certified=certified, beam_certified=beam_certified,
        max_relative_regret=max(regrets), mean_relative_regret=float(np.mean(regrets)),
        certified_median_s=float(np.median(seconds)), certified_max_s=max(seconds)))

  # --- a batch of planning problems in one call ------------------------------------
  batch = [_args(p, room) for p in realistic_set[:8]]
  stacked = tuple(jnp.stack(column) for column in zip(*batch))
  batched = jax.jit(jax.vmap(_planner(method="auto")))
  time_compile(batched, *stacked)
  batch_s = time_steady(batched, *stacked, repeats=5)
  all_certified = bool(np.all(np.asarray(batched(*stacked).certified)))
  records.append(report("search.certified_n512_vmap_per_problem", batch_s / len(batch), "s",
                        **shape, batch=len(batch), all_certified=all_certified))
  return records


if __name__ == "__main__":
  write_results("search", measure())
