"""The planner inside a JAX robotics loop: a velocity-limited drone, one jit call.

A point "drone" carries the camera (always looking at the scene target). Its
closed loop runs as one ``lax.scan`` over control steps of ``dt`` seconds,
with no host round trip: each step it flies toward its goal view, and when
it arrives it observes (the candidate's precomputed evidence and free cells
from :class:`~matisse_jax.sim.SceneArrays`), updates the evidence memory and
the carving, freezes objects whose occupancy is stable, and replans.

Motion. The drone flies around the target, not through the object: between
two positions ``p = t + r u`` and ``q = t + r' u'`` (``t`` the target, ``u``
unit directions) its path turns ``u`` toward ``u'`` along the great circle
and changes ``r`` linearly. The path length is bounded by
``D(p, q) = sqrt((max(r, r') theta)^2 + (r' - r)^2)``, ``theta`` the angle
between ``u`` and ``u'``; each control step advances the fraction
``min(1, v_max dt / D)`` of the remaining path, so the distance flown per
step is at most ``v_max dt`` (the velocity limit) and the radius never drops
below the smaller of the two ends (the clearance of the candidates).

Replanning. The next goal maximizes, over the valid candidates not yet
visited, ``s(c) = IG_scene(c) * w(c; S) / (1 + beta * tau(c))``, the
Matisse one-step score divided by a travel-time penalty with
``tau(c) = D(p, c) / v_max`` seconds from the current position
(``beta`` in 1/s; ``beta = 0`` is the plain matisse-g choice).

Run: ``python -m examples.robot_loop``. Everything runs on the geometric
stand-in (depth rendering, space carving, geometric evidence), not on a
generative model; the drone is a kinematic point with a speed limit.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import matisse_jax as mj
from matisse_jax import sim


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class RobotParams:
  """The drone and its planner's travel penalty (array leaves: vmap over them).

  Attributes:
    max_speed: [] metres per second.
    dt: [] control period in seconds.
    beta: [] travel-time penalty in 1/s.
  """

  max_speed: jax.Array  # []
  dt: jax.Array  # []
  beta: jax.Array  # []


def robot_params(*, max_speed=0.5, dt=0.1, beta=0.5) -> RobotParams:
  """Builds :class:`RobotParams` (float32 leaves), checking their signs."""
  values = {k: jnp.asarray(v, jnp.float32) for k, v in
            dict(max_speed=max_speed, dt=dt, beta=beta).items()}
  for name in ("max_speed", "dt"):
    if not float(values[name]) > 0:
      raise ValueError(f"{name} must be > 0, got {float(values[name])}")
  if not float(values["beta"]) >= 0:
    raise ValueError(f"beta must be >= 0, got {float(values['beta'])}")
  return RobotParams(**values)


class LoopState(NamedTuple):
  """The closed loop's carry: the drone and the planner. B = budget."""

  position: jax.Array  # [3] drone (camera) position
  goal: jax.Array  # [] int32 candidate flown to (-1: none)
  planner: mj.PlannerState  # memory, reconstruction, views, freezing
  arrival: jax.Array  # [B] int32 control step of each observation (0: the initial one)
  tick: jax.Array  # [] int32 control steps taken

  @property
  def done(self) -> jax.Array:
    return self.goal < 0


class StepRecord(NamedTuple):
  """What one control step logs."""

  position: jax.Array  # [3] position after the step
  goal: jax.Array  # [] int32 goal during the step
  observed: jax.Array  # [] int32 candidate observed at the end of the step (-1: none)


def _polar(point, target):
  offset = point - target
  radius = jnp.sqrt(jnp.sum(offset * offset))
  return offset / jnp.maximum(radius, 1e-12), radius


def _turn(u, v):
  """Angle [] between unit vectors and the unit tangent [3] at ``u`` toward ``v``."""
  cross = jnp.cross(u, v)
  angle = jnp.arctan2(jnp.sqrt(jnp.sum(cross * cross)), u @ v)
  tangent = v - (u @ v) * u
  # Antipodal (or equal) directions: any perpendicular is a shortest way round.
  helper = jnp.where(jnp.abs(u[2]) < 0.9, jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0, 0.0]))
  perpendicular = helper - (helper @ u) * u
  tangent = jnp.where(jnp.sum(tangent * tangent) < 1e-12, perpendicular, tangent)
  return angle, tangent / jnp.sqrt(jnp.maximum(jnp.sum(tangent * tangent), 1e-24))


def path_length(start, end, target) -> jax.Array:
  """[] the bound ``D`` on the flight path length from ``start`` to ``end`` (metres)."""
  u, r = _polar(start, target)
  v, r_end = _polar(end, target)
  angle, _ = _turn(u, v)
  return jnp.sqrt((jnp.maximum(r, r_end) * angle) ** 2 + (r_end - r) ** 2)


def advance(position, goal, target, max_step) -> jax.Array:
  """[3] the position after flying at most ``max_step`` along the path to ``goal``."""
  u, r = _polar(position, target)
  v, r_goal = _polar(goal, target)
  angle, tangent = _turn(u, v)
  remaining = jnp.sqrt((jnp.maximum(r, r_goal) * angle) ** 2 + (r_goal - r) ** 2)
  fraction = jnp.where(remaining > max_step, max_step / jnp.maximum(remaining, 1e-12), 1.0)
  direction = jnp.cos(fraction * angle) * u + jnp.sin(fraction * angle) * tangent
  moved = target + (r + fraction * (r_goal - r)) * direction
  return jnp.where(fraction >= 1.0, goal, moved)


def _choose(planner: mj.PlannerState, position, arrays, config, params):
  """The next goal: Matisse-G's score over the travel time (-1 when none is left)."""
  scores, _ = mj.candidate_scores(planner, arrays, config, planner="matisse-g",
                                  max_occupied=arrays.num_objects * arrays.num_tokens)
  travel = jax.vmap(path_length, in_axes=(None, 0, None))(
      position, arrays.positions, arrays.target) / params.max_speed
  return mj.greedy_select(scores / (1.0 + params.beta * travel),
                          arrays.valid & ~planner.acquired)


def _arrive(state: LoopState, arrays, config, params) -> LoopState:
  """Observe the goal (memory, carving, freezing) and replan."""
  view = state.goal
  planner = mj.observe(state.planner, view, arrays.evidence[view],
                       mj.carve(state.planner.occupancy, arrays.free_bits[view]),
                       pose=arrays.positions[view], tau_occ=config.tau_occ, scene=arrays)
  index = jnp.minimum(state.planner.step, planner.budget - 1)
  goal = _choose(planner, state.position, arrays, config, params)
  return state._replace(planner=planner, arrival=state.arrival.at[index].set(state.tick),
                        goal=jnp.where(planner.done, -1, goal))


def robot_step(state: LoopState, arrays, config, params: RobotParams):
  """One control step of the closed loop (pure; the body of the scan).

  Args:
    state: the :class:`LoopState`.
    arrays: the scene's :class:`~matisse_jax.sim.SceneArrays`.
    config: scalar :class:`~matisse_jax.PlannerConfig`.
    params: :class:`RobotParams`.

  Returns:
    ``(state, record)``: the next :class:`LoopState` and its :class:`StepRecord`.
  """
  goal_position = arrays.positions[jnp.maximum(state.goal, 0)]
  flying = ~state.done
  position = jnp.where(flying, advance(state.position, goal_position, arrays.target,
                                       params.max_speed * params.dt), state.position)
  state = state._replace(position=position, tick=state.tick + flying.astype(jnp.int32))
  arrived = flying & jnp.all(position == goal_position)
  goal = state.goal
  state = jax.lax.cond(arrived, lambda s: _arrive(s, arrays, config, params), lambda s: s, state)
  observed = jnp.where(arrived, goal, -1).astype(jnp.int32)
  return state, StepRecord(position=position, goal=goal, observed=observed)


@jax.jit
def init_loop(arrays, config, params, initial_view) -> LoopState:
  """The loop's state after observing ``initial_view`` (the drone sits there) and planning."""
  planner = mj.init_state(arrays, memory_depth=config.memory_depth, budget=config.budget)
  state = LoopState(position=arrays.positions[initial_view],
                    goal=jnp.asarray(initial_view, jnp.int32), planner=planner,
                    arrival=jnp.full(config.budget, -1, jnp.int32), tick=jnp.int32(0))
  return _arrive(state, arrays, config, params)


@functools.partial(jax.jit, static_argnames=("control_steps",))
def run_robot_loop(arrays, config, params, initial_view, *, control_steps: int):
  """The whole closed loop as one compiled scan of ``control_steps`` steps.

  Returns:
    ``(state, records)``: the final :class:`LoopState` and the
    :class:`StepRecord` of every step (leading axis ``control_steps``).
  """
  state = init_loop(arrays, config, params, initial_view)
  body = functools.partial(robot_step, arrays=arrays, config=config, params=params)
  return jax.lax.scan(lambda s, _: body(s), state, None, length=control_steps)


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--object", default="006_mustard_bottle", help="YCB name or mesh path")
  parser.add_argument("--resolution", type=int, default=96)
  parser.add_argument("--max-speed", type=float, default=0.5, help="m/s")
  parser.add_argument("--dt", type=float, default=0.1, help="s")
  parser.add_argument("--beta", type=float, default=0.5, help="travel penalty, 1/s")
  parser.add_argument("--budget", type=int, default=5)
  parser.add_argument("--control-steps", type=int, default=300)
  args = parser.parse_args(argv)

  print("Stand-in: a kinematic point drone on the geometric simulator (depth rendering, "
        "space carving, geometric evidence), not a real robot or generator.")
  scene = sim.object_scene(args.object, width=args.resolution, height=args.resolution,
                           grid_size=32, token_grid=8)
  arrays = sim.precompute(scene, num_samples=1024, progress=False)
  config = mj.planner_config(budget=args.budget)
  params = robot_params(max_speed=args.max_speed, dt=args.dt, beta=args.beta)
  first = int(np.flatnonzero(scene.valid)[0])
  start = time.perf_counter()
  state, records = jax.block_until_ready(
      run_robot_loop(arrays, config, params, first, control_steps=args.control_steps))
  elapsed = time.perf_counter() - start
  positions = np.asarray(records.position)
  flown = np.linalg.norm(np.diff(np.concatenate([np.asarray(arrays.positions[first])[None],
                                                 positions]), axis=0), axis=1)
  count = int(state.planner.step)
  print(f"{args.object}: {count} views in {int(state.tick)} control steps "
        f"({int(state.tick) * args.dt:.1f} s simulated), one jit call {elapsed:.2f} s "
        "(compile included)")
  for view, tick in zip(np.asarray(state.planner.views)[:count], np.asarray(state.arrival)[:count]):
    where = np.asarray(arrays.positions[view], np.float64).round(3).tolist()
    print(f"  view {int(view):2d} at {where} reached at t = {int(tick) * args.dt:.1f} s")
  print(f"path flown {flown.sum():.2f} m, fastest step {flown.max() / args.dt:.3f} m/s "
        f"(limit {args.max_speed} m/s)")
  metrics = sim.reconstruction_metrics(arrays, state.planner.occupancy, state.planner.acquired)
  print(f"final Chamfer {float(metrics.chamfer_mm[0]):.2f} mm, IoU {float(metrics.iou[0]):.3f}, "
        f"coverage {float(metrics.coverage[0]):.3f}")


if __name__ == "__main__":
  main()
