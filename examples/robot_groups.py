"""A mobile base reconstructs a room's objects group by group, in one jit call.

The real-robot procedure of docs/robot.md in a JAX control loop: a base with a
camera mast drives through the robot setting's groups in sequence. Its closed
loop is one ``lax.scan`` over control steps of ``dt`` seconds with no host
round trip. Each step drives toward the goal view; on arrival the base
observes (the candidate's precomputed evidence and free cells), the memory
and the reconstruction of every active object take the view, the current
group's stable objects freeze, the loop moves to the next group when the
group is done (:func:`~matisse_jax.next_group`), and it replans among the
group's own candidates.

Motion. The base drives in the plane around the centre ``c`` of the group it
is on: between ``p = c + r u`` and ``q = c + r' u'`` (horizontal unit
directions ``u``, ``u'``) it turns ``u`` toward ``u'`` about the vertical
and changes ``r`` linearly (:func:`examples.robot_loop.advance` in the
plane), while the mast moves the camera height linearly. With ``D_xy`` the
planar path bound and ``dz`` the height change, each control step covers
the fraction ``min(1, v_max dt / sqrt(D_xy^2 + dz^2))`` of both, so the
camera moves at most ``v_max dt`` per step (the velocity limit), and the
base never comes closer to the group's centre than the nearer end (the
clearance of the group's candidates). Other furniture is not avoided: the
base is a kinematic point.

Replanning: the next goal maximizes Matisse-G's score of the group's view
(:func:`~matisse_jax.group_view`) divided by ``1 + beta * tau``, ``tau`` the
travel time to the candidate around the group's centre.

Run: ``python -m examples.robot_groups``. Everything runs on the geometric
stand-in (depth rendering, space carving, geometric evidence), not on a
generative model or a real robot.
"""

from __future__ import annotations

import argparse
import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import matisse_jax as mj
from matisse_jax import sim
from matisse_jax.sim import robot as robot_setting

try:  # python -m examples.robot_groups
  from examples import robot_loop
except ModuleNotFoundError:  # python examples/robot_groups.py: its folder is on the path
  import robot_loop


class BaseState(NamedTuple):
  """The closed loop's carry: the base, the group it is on, the planner. B = budget."""

  position: jax.Array  # [3] camera position (base xy, mast height)
  goal: jax.Array  # [] int32 candidate driven to (-1: none)
  group: jax.Array  # [] int32 group the goal was chosen for (O: all done)
  planner: mj.PlannerState
  view_groups: jax.Array  # [B] int32 group of each observation
  arrival: jax.Array  # [B] int32 control step of each observation (0: the initial one)
  tick: jax.Array  # [] int32 control steps taken

  @property
  def done(self) -> jax.Array:
    return self.goal < 0


class BaseRecord(NamedTuple):
  """What one control step logs."""

  position: jax.Array  # [3] position after the step
  group: jax.Array  # [] int32 group during the step
  observed: jax.Array  # [] int32 candidate observed at the end of the step (-1: none)


class Groups(NamedTuple):
  """The scene's grouping: [O] group of every object, [N] of every candidate."""

  objects: jax.Array
  candidates: jax.Array


def _flat(point):
  return point * jnp.array([1.0, 1.0, 0.0])


def travel_length(start, end, center) -> jax.Array:
  """[] the bound on the camera's path from ``start`` to ``end`` around ``center``'s vertical."""
  planar = robot_loop.path_length(_flat(start), _flat(end), _flat(center))
  return jnp.sqrt(planar ** 2 + (end[2] - start[2]) ** 2)


def drive(position, goal, center, max_step) -> jax.Array:
  """[3] the position after moving at most ``max_step`` along the path to ``goal``."""
  planar = robot_loop.path_length(_flat(position), _flat(goal), _flat(center))
  total = jnp.sqrt(planar ** 2 + (goal[2] - position[2]) ** 2)
  fraction = jnp.minimum(1.0, max_step / jnp.maximum(total, 1e-12))
  moved = robot_loop.advance(_flat(position), _flat(goal), _flat(center), fraction * planar)
  height = position[2] + fraction * (goal[2] - position[2])
  return jnp.where(fraction >= 1.0, goal, moved.at[2].set(height))


def _choose(planner: mj.PlannerState, group, position, arrays, config, params, groups):
  """The next goal in ``group``: Matisse-G's score over the travel time (-1: none)."""
  view_state, view_scene = mj.group_view(planner, arrays, groups.objects, groups.candidates,
                                         group)
  scores, _ = mj.candidate_scores(view_state, view_scene, config, planner="matisse-g",
                                  max_occupied=arrays.num_objects * arrays.num_tokens)
  travel = jax.vmap(travel_length, in_axes=(None, 0, None))(
      position, arrays.positions, view_scene.target) / params.max_speed
  goal = mj.greedy_select(scores / (1.0 + params.beta * travel),
                          view_scene.valid & ~planner.acquired)
  return jnp.where(group < arrays.num_objects, goal, -1)


def _arrive(state: BaseState, arrays, config, params, groups) -> BaseState:
  """Observe the goal for the current group, move on when the group is done, replan."""
  view = state.goal
  row = jnp.minimum(state.planner.step, state.planner.budget - 1)
  planner = mj.observe(state.planner, view, arrays.evidence[view],
                       mj.carve(state.planner.occupancy, arrays.free_bits[view]),
                       pose=arrays.positions[view], tau_occ=config.tau_occ,
                       freezable=groups.objects == state.group, scene=arrays)
  deadlines = mj.group_deadlines(groups.objects, planner.budget)
  group = mj.next_group(planner, arrays, groups.objects, groups.candidates, state.group,
                        deadlines=deadlines)
  goal = _choose(planner, group, state.position, arrays, config, params, groups)
  return state._replace(planner=planner, group=group, arrival=state.arrival.at[row].set(state.tick),
                        view_groups=state.view_groups.at[row].set(state.group),
                        goal=jnp.where(planner.done, -1, goal))


def base_step(state: BaseState, arrays, config, params, groups: Groups):
  """One control step of the closed loop (pure; the body of the scan).

  Returns:
    ``(state, record)``: the next :class:`BaseState` and its :class:`BaseRecord`.
  """
  goal_position = arrays.positions[jnp.maximum(state.goal, 0)]
  center = mj.group_center(arrays, groups.objects, state.group)
  moving = ~state.done
  position = jnp.where(moving, drive(state.position, goal_position, center,
                                     params.max_speed * params.dt), state.position)
  state = state._replace(position=position, tick=state.tick + moving.astype(jnp.int32))
  arrived = moving & jnp.all(position == goal_position)
  goal, group = state.goal, state.group
  state = jax.lax.cond(arrived, lambda s: _arrive(s, arrays, config, params, groups),
                       lambda s: s, state)
  observed = jnp.where(arrived, goal, -1).astype(jnp.int32)
  return state, BaseRecord(position=position, group=group, observed=observed)


@jax.jit
def init_base(arrays, config, params, groups: Groups, initial_view) -> BaseState:
  """The loop's state after observing ``initial_view`` for the first group, and planning."""
  planner = mj.init_state(arrays, memory_depth=config.memory_depth, budget=config.budget)
  deadlines = mj.group_deadlines(groups.objects, config.budget)
  first = mj.next_group(planner, arrays, groups.objects, groups.candidates, 0,
                        deadlines=deadlines)
  state = BaseState(position=arrays.positions[initial_view],
                    goal=jnp.asarray(initial_view, jnp.int32), group=first, planner=planner,
                    view_groups=jnp.full(config.budget, -1, jnp.int32),
                    arrival=jnp.full(config.budget, -1, jnp.int32), tick=jnp.int32(0))
  return _arrive(state, arrays, config, params, groups)


@functools.partial(jax.jit, static_argnames=("control_steps",))
def run_base_loop(arrays, config, params, groups: Groups, initial_view, *, control_steps: int):
  """The whole closed loop, every group in sequence, as one compiled scan.

  Args:
    arrays: the scene's :class:`~matisse_jax.SceneArrays`.
    config: scalar :class:`~matisse_jax.PlannerConfig` (``budget``: all groups).
    params: :class:`examples.robot_loop.RobotParams` (speed, control period, travel penalty).
    groups: the scene's :class:`Groups`.
    initial_view: a valid candidate of the first group (the base starts there).
    control_steps: static number of control steps.

  Returns:
    ``(state, records)``: the final :class:`BaseState` and the
    :class:`BaseRecord` of every step (leading axis ``control_steps``).
  """
  state = init_base(arrays, config, params, groups, initial_view)
  body = functools.partial(base_step, arrays=arrays, config=config, params=params, groups=groups)
  return jax.lax.scan(lambda s, _: body(s), state, None, length=control_steps)


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--tables", type=int, default=3)
  parser.add_argument("--width", type=int, default=128)
  parser.add_argument("--height", type=int, default=96)
  parser.add_argument("--max-speed", type=float, default=0.5, help="m/s")
  parser.add_argument("--dt", type=float, default=0.1, help="s")
  parser.add_argument("--beta", type=float, default=0.5, help="travel penalty, 1/s")
  parser.add_argument("--budget", type=int, default=robot_setting.ROBOT_BUDGET)
  parser.add_argument("--control-steps", type=int, default=2000)
  args = parser.parse_args(argv)

  print("Stand-in: a kinematic mobile base on the geometric simulator (depth rendering, "
        "space carving, geometric evidence), not a real robot or generator.")
  robot = robot_setting.robot_scene(tables=args.tables, width=args.width, height=args.height,
                                    grid_size=32, token_grid=8)
  arrays = sim.precompute(robot.scene, num_samples=1024, progress=False)
  groups = Groups(jnp.asarray(robot.object_groups), jnp.asarray(robot.candidate_groups))
  config = mj.planner_config(budget=args.budget, ell=float(arrays.ell))
  params = robot_loop.robot_params(max_speed=args.max_speed, dt=args.dt, beta=args.beta)
  first = int(np.flatnonzero(robot.scene.valid & (robot.candidate_groups == 0))[0])
  start = time.perf_counter()
  state, records = jax.block_until_ready(
      run_base_loop(arrays, config, params, groups, first, control_steps=args.control_steps))
  elapsed = time.perf_counter() - start
  path = np.concatenate([np.asarray(arrays.positions[first])[None],
                         np.asarray(records.position)])
  moved = np.linalg.norm(np.diff(path, axis=0), axis=1)
  count = int(state.planner.step)
  print(f"{robot.scene.num_objects} objects in {robot.num_groups} groups: {count} views in "
        f"{int(state.tick)} control steps ({int(state.tick) * args.dt:.1f} s simulated), one jit "
        f"call {elapsed:.2f} s (compile included)")
  views = np.asarray(state.planner.views)[:count]
  for view, group, tick in zip(views, np.asarray(state.view_groups)[:count],
                               np.asarray(state.arrival)[:count]):
    where = np.asarray(arrays.positions[view], np.float64).round(2).tolist()
    print(f"  group {int(group)}: view {int(view):3d} at {where} reached at "
          f"t = {int(tick) * args.dt:.1f} s")
  print(f"path {moved.sum():.2f} m, fastest step {moved.max() / args.dt:.3f} m/s "
        f"(limit {args.max_speed} m/s)")
  metrics = sim.reconstruction_metrics(arrays, state.planner.occupancy, state.planner.acquired)
  print(f"mean Chamfer {float(np.mean(metrics.chamfer_mm)):.2f} mm, IoU "
        f"{float(np.mean(metrics.iou)):.3f}, coverage {float(np.mean(metrics.coverage)):.3f}")


if __name__ == "__main__":
  main()
