"""Sweeps: one sharded jit/vmap call against two Python-driven ways of doing the same work.

The work: 64 configurations (8 alpha x 8 lambda) x the 30 single-object
development objects x 1 seed, Matisse-G, 5 views per episode (1920
episodes), with the metrics of every episode. Three ways:

(a) :func:`matisse_jax.sim.sweep.sweep`: one call, sharded over the available
    devices, in chunks of 320 episodes (6 runs of one compiled program; all
    1920 episodes in one chunk would need ~29 GB at Q = 4096); also timed
    with ``max_occupied="auto"`` (a smaller depth buffer with an exact
    fallback; the ``matisse sweep`` default);
(b) a Python loop over configurations and scenes calling
    :func:`~matisse_jax.episode.run_episode` and
    :func:`~matisse_jax.sim.episode_metrics` (each jit-compiled once and
    cached), one episode per call;
(c) a Python-driven step loop, the way an eager torch implementation runs:
    one jit-compiled planning step (choose, observe, test stability) per
    call, with a host round trip (``jax.device_get`` of the whole state)
    after every step; then the metrics.

(d) the same step loop run eagerly, op by op (``jax.disable_jit()``): what
    an eager implementation without any compilation does; timed on a few
    episodes only (``--eager-episodes``).

(b), (c) and (d) are timed on a subset of the episodes (``--loop-episodes``,
``--step-episodes``: the first configurations, all scenes) and extrapolated
linearly to the 1920 episodes; the JSON says so. Compile time (first call
chunk minus a steady chunk) is reported apart from the steady state, and
the first-call time of a fresh process with a cold and then a warm
persistent compilation cache is measured on a small sweep in subprocesses.

Scaling: the steady-state time per episode of (a) against the number of
candidates N (cube grid 2^3, 3^3, 4^3), tokens Q (8^3, 16^3, with
G = 4 T), the horizon L of Matisse-RH (1 to 4) and the number of objects O
(tabletop scenes of 1 to 4 objects), each on a small batch.

Processes (``--processes 1,2``, alone): one sweep (``--process-objects``
objects x ``--process-configs`` alpha values, Matisse-G, chunks of
``--process-chunk``) in 1, then 2, ... local processes of one CPU device
each (``jax.distributed``, gloo; ``benchmarks/_sweep_worker.py``), in one
run: episodes per second for each count and its ratio to the first, the
compile time apart, the seconds of every checkpoint save (per chunk) and of
the final gather (once per sweep); writes ``sweep_processes.json``.

All numbers come from the geometric stand-in generator on this machine's
CPU. Run: ``python -m benchmarks.sweep`` (writes
``benchmarks/results/sweep.json`` and ``sweep.png``).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import RESULTS_DIR, block, report, write_results
from matisse_jax import episode as episode_lib
from matisse_jax import as_planner
from matisse_jax import planner_config
from matisse_jax import sim
from matisse_jax.sim import sweep as sweep_lib
from matisse_jax.episode import run_episode
from matisse_jax.sim.metrics import episode_metrics

ALPHAS = (0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
LAMS = (0.0, 0.15, 0.3, 0.45, 0.6, 0.75, 0.9, 1.0)


def _object_arrays(names, *, resolution, grid_size, token_grid, per_axis=3):
  return [sim.precompute(sim.object_scene(name, width=resolution, height=resolution,
                                          grid_size=grid_size, token_grid=token_grid,
                                          per_axis=per_axis), progress=False)
          for name in names]


def _configs(base, count):
  configs, points = sweep_lib.config_grid(base, alpha=ALPHAS, lam=LAMS)
  return jax.tree_util.tree_map(lambda x: x[:count], configs), points[:count]


def _time_sweep(scenes, configs, **options):
  """(first call s, steady s, result) of one sweep."""
  start = time.perf_counter()
  sweep_lib.sweep(scenes, configs, **options)
  first = time.perf_counter() - start
  start = time.perf_counter()
  result = sweep_lib.sweep(scenes, configs, **options)
  return first, time.perf_counter() - start, result


def _time_chunks(scenes, configs, chunk_size):
  """Seconds of every chunk of one sweep call (the first includes the compilation)."""
  stamps = [time.perf_counter()]
  result = sweep_lib.sweep(scenes, configs, chunk_size=chunk_size,
                           progress=lambda count: stamps.append(time.perf_counter()))
  return np.diff(stamps), result


def _loop(scenes, base, points, seed=0):
  """(b): run_episode + episode_metrics per episode; returns the views [C, S, B]."""
  views = []
  for point in points:
    config = planner_config(**{**_statics(base), **point})
    row = []
    for arrays in scenes:
      result = run_episode(arrays, config, initial_view=sweep_lib.initial_view(arrays, seed),
                           planner="matisse-g")
      block(episode_metrics(arrays, result))
      row.append(np.asarray(result.views))
    views.append(row)
  return np.asarray(views)


def _statics(config):
  return dict(budget=config.budget, horizon=config.horizon)


@functools.partial(jax.jit, static_argnames=("planner",))
def _STEP(state, arrays, config, key, *, planner):
  return episode_lib.episode_step(state, arrays, config, key, planner=planner)



_INIT = jax.jit(episode_lib.initial_state)


def _step_loop(scenes, base, points, seed=0, *, eager=False):
  """(c): one jitted planning step per call, a host round trip after every step.

  With ``eager``, (d): the same loop with every operation dispatched eagerly (no jit).
  """
  key = jax.random.PRNGKey(seed)
  init, step = (episode_lib.initial_state, episode_lib.episode_step) if eager else (_INIT, _STEP)
  views = []
  with jax.disable_jit(eager):
    for point in points:
      config = planner_config(**{**_statics(base), **point})
      row = []
      for arrays in scenes:
        state = jax.device_get(init(arrays, config, sweep_lib.initial_view(arrays, seed)))
        for _ in range(config.budget - 1):
          state = jax.device_get(step(
              jax.tree_util.tree_map(jnp.asarray, state), arrays, config, key,
              planner=as_planner("matisse-g",
                                 max_occupied=arrays.num_objects * arrays.num_tokens)))
        result = episode_lib.episode_result(jax.tree_util.tree_map(jnp.asarray, state))
        block(episode_metrics(arrays, result))
        row.append(np.asarray(result.views))
      views.append(row)
  return np.asarray(views)


def _step_loops_only(args):
  """(c) and (d) on the same few episodes, in one process (their ratio only)."""
  scenes = _object_arrays(sim.SINGLE_OBJECT_DEV_SET[:args.eager_episodes],
                          resolution=args.resolution, grid_size=args.grid_size,
                          token_grid=args.token_grid)
  base = planner_config(budget=5)
  _, points = _configs(base, 1)
  records = [report("load average at start (1 min)", os.getloadavg()[0], "",
                    note="other processes share this machine's 2 cores")]
  _, per_c, views_c = _time_loop(_step_loop, scenes, base, points)
  start = time.perf_counter()
  views_d = _step_loop(scenes, base, points, eager=True)
  per_d = (time.perf_counter() - start) / len(scenes)
  np.testing.assert_array_equal(views_c, views_d)
  records.append(report("c/step loop with host round trips", per_c, "s per episode",
                        timed_episodes=len(scenes)))
  records.append(report("d/eager step loop (no jit)", per_d, "s per episode",
                        timed_episodes=len(scenes)))
  records.append(report("ratio d/c (seconds per episode)", per_d / per_c, "x"))
  write_results("sweep_step_loops", records, load_average=os.getloadavg(),
                resolution=args.resolution, grid_size=args.grid_size,
                token_grid=args.token_grid, planner="matisse-g",
                note="geometric stand-in generator; (c) and (d) on the same episodes")


def _time_loop(fn, scenes, base, points):
  """(first call s, steady s per episode, views) of a Python-driven loop."""
  start = time.perf_counter()
  fn(scenes[:1], base, points[:1])
  first = time.perf_counter() - start
  start = time.perf_counter()
  views = fn(scenes, base, points)
  return first, (time.perf_counter() - start) / (len(points) * len(scenes)), views


_SECOND_PROCESS = """
import json, pickle, sys, time
t0 = time.perf_counter()
from matisse_jax.sim import sweep as sweep_lib
sweep_lib.enable_compilation_cache(sys.argv[1])
with open(sys.argv[2], "rb") as stream:
  scenes, configs, chunk = pickle.load(stream)
start = time.perf_counter()
sweep_lib.sweep(scenes, configs, chunk_size=chunk)
print(json.dumps(dict(first_call_s=time.perf_counter() - start)))
"""


def _second_process(scenes, configs, chunk):
  """First-call seconds of the sweep in a fresh process, cold and then with a warm cache."""
  import pickle  # noqa: PLC0415

  with tempfile.TemporaryDirectory() as tmp:
    data = os.path.join(tmp, "inputs.pkl")
    with open(data, "wb") as stream:
      pickle.dump((jax.device_get(scenes), jax.device_get(configs), chunk), stream)
    cache = os.path.join(tmp, "cache")
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    times = []
    for _ in range(2):  # the first fills the cache, the second reads it
      done = subprocess.run([sys.executable, "-c", _SECOND_PROCESS, cache, data], env=env,
                            capture_output=True, text=True, check=True)
      times.append(json.loads(done.stdout.strip().splitlines()[-1])["first_call_s"])
  return times


def _scaling(args):
  """Steady seconds per episode of (a) against N, Q, L and O (small batches)."""
  series = {}
  names = sim.SINGLE_OBJECT_DEV_SET[:2]
  batch = args.scaling_configs

  def per_episode(scenes, base, planner="matisse-g"):
    configs, _ = _configs(base, batch)
    _, steady, _ = _time_sweep(scenes, configs, planners=(planner,), chunk_size=10**6)
    return steady / (batch * len(scenes))

  base_sizes = dict(grid_size=args.grid_size, token_grid=args.token_grid)
  points = []
  for per_axis in (2, 3, 4):
    scenes = _object_arrays(names, resolution=args.scaling_resolution, per_axis=per_axis,
                            **base_sizes)
    points.append((per_axis ** 3, per_episode(scenes, planner_config())))
  series["N candidates"] = points
  points = []
  for token_grid in (8, 16):
    sizes = dict(grid_size=4 * token_grid, token_grid=token_grid)
    scenes = _object_arrays(names, resolution=args.scaling_resolution, **sizes)
    points.append((token_grid ** 3, per_episode(scenes, planner_config())))
  series["Q tokens"] = points
  scenes = _object_arrays(names, resolution=args.scaling_resolution, **base_sizes)
  series["horizon L (matisse-rh)"] = [
      (horizon, per_episode(scenes, planner_config(horizon=horizon),
                            planner="matisse-rh")) for horizon in (1, 2, 3, 4)]
  points = []
  objects = ("025_mug", "011_banana", "061_foam_brick", "005_tomato_soup_can")
  for count in (1, 2, 3, 4):
    scene = sim.tabletop_scene(objects[:count], seed=0, width=args.scaling_resolution,
                               height=args.scaling_resolution * 3 // 4, **base_sizes)
    arrays = sim.precompute(scene, progress=False)
    base = planner_config(ell=float(arrays.ell))
    points.append((count, per_episode([arrays], base)))
  series["O objects (tabletop)"] = points
  return series


def _plot(series, path):
  from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
  from matplotlib.figure import Figure  # noqa: PLC0415

  figure = Figure(figsize=(14, 3.6), dpi=100)
  FigureCanvasAgg(figure)
  for index, (name, points) in enumerate(series.items()):
    axes = figure.add_subplot(1, len(series), index + 1)
    x, y = zip(*points)
    axes.plot(x, np.asarray(y) * 1e3, "o-")
    axes.set_xlabel(name)
    axes.set_ylabel("ms per episode (steady, vmapped)")
    axes.grid(alpha=0.3)
  figure.suptitle("sweep cost scaling on this CPU; geometric stand-in generator", fontsize=9)
  figure.tight_layout(rect=(0, 0, 1, 0.92))
  tmp = path.with_suffix(".png.tmp")
  figure.savefig(tmp, format="png")
  os.replace(tmp, path)
  print(f"wrote {path}")


def _free_port() -> int:
  import socket  # noqa: PLC0415

  with socket.socket() as sock:
    sock.bind(("127.0.0.1", 0))
    return sock.getsockname()[1]


def _run_processes(count: int, spec: dict, tmp: str) -> list[dict]:
  """Runs the sweep of ``spec`` in ``count`` local processes (1 CPU device each)."""
  spec = dict(spec, processes=count, coordinator=f"127.0.0.1:{_free_port()}",
              checkpoints=[os.path.join(tmp, f"{count}-{name}") for name in ("a", "b")])
  spec_path = os.path.join(tmp, f"spec-{count}.json")
  with open(spec_path, "w") as stream:
    json.dump(spec, stream)
  env = {k: v for k, v in os.environ.items()
         if not k.startswith(("JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID",
                              "SLURM_", "OMPI_"))}
  env.update(PYTHONPATH=os.getcwd(), JAX_PLATFORMS="cpu")
  env.pop("XLA_FLAGS", None)
  outs = [os.path.join(tmp, f"out-{count}-{i}.json") for i in range(count)]
  group = [subprocess.Popen([sys.executable, "-m", "benchmarks._sweep_worker", spec_path,
                             str(i), outs[i]], env=env) for i in range(count)]
  codes = [process.wait() for process in group]
  if any(codes):
    raise RuntimeError(f"a process of the {count}-process sweep failed: exit codes {codes}")
  return [json.loads(open(out).read()) for out in outs]


def _processes(args):
  """Episodes per second of one sweep in 1, 2, ... local processes, with the overheads."""
  counts = [int(c) for c in args.processes.split(",")]
  spec = dict(objects=args.process_objects, alphas=list(ALPHAS[:args.process_configs]),
              budget=5, chunk=args.process_chunk, resolution=args.resolution,
              grid_size=args.grid_size, token_grid=args.token_grid)
  episodes = spec["objects"] * len(spec["alphas"])
  records = [report("load average at start (1 min)", os.getloadavg()[0], "",
                    note="other processes share this machine's 2 cores")]
  rates, views = {}, {}
  with tempfile.TemporaryDirectory() as tmp:
    for count in counts:
      workers = _run_processes(count, spec, tmp)
      # The final gather makes every process wait for the slowest: process 0's wall time is
      # the sweep's.
      lead = workers[0]
      chunks = max(w["chunks"] for w in workers)
      rates[count] = episodes / lead["steady_s"]
      views[count] = lead["views"]
      saves = [s for w in workers for s in w["save_s"]]
      gathers = [g for w in workers for g in w["gather_s"]]
      records.append(report(f"processes={count}/episodes per s", rates[count], "episodes/s",
                            episodes=episodes, steady_s=round(lead["steady_s"], 3),
                            chunks_per_process=chunks, chunk_size=spec["chunk"],
                            devices_per_process=1))
      records.append(report(f"processes={count}/compile (first call - steady)",
                            lead["first_call_s"] - lead["steady_s"], "s"))
      records.append(report(f"processes={count}/checkpoint save per chunk",
                            float(np.mean(saves)), "s",
                            max_s=round(max(saves), 4),
                            sweep_with_checkpoints_s=round(lead["checkpointed_s"], 3),
                            extra_per_chunk_s=round(
                                (lead["checkpointed_s"] - lead["steady_s"]) / chunks, 4),
                            share_of_a_steady_chunk=round(
                                float(np.mean(saves)) / (lead["steady_s"] / chunks), 3)))
      records.append(report(f"processes={count}/gather per sweep", float(np.mean(gathers)),
                            "s", per_chunk_s=round(float(np.mean(gathers)) / chunks, 6),
                            share_of_the_sweep=round(float(np.mean(gathers)) / lead["steady_s"],
                                                     4)))
  for count in counts[1:]:
    if views[count] != views[counts[0]]:
      raise AssertionError(f"{count} processes chose other views than {counts[0]}")
    records.append(report(f"ratio processes={count}/processes={counts[0]} (episodes per s)",
                          rates[count] / rates[counts[0]], "x"))
  write_results("sweep_processes", records, load_average=os.getloadavg(), planner="matisse-g",
                sweep=spec, process_counts=counts,
                note=("geometric stand-in generator; local processes of 1 CPU device each "
                      "on one 2-core machine, gloo collectives; no cluster"))


def main(argv=None):
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--resolution", type=int, default=128, help="image width and height")
  parser.add_argument("--grid-size", type=int, default=64)
  parser.add_argument("--token-grid", type=int, default=16)
  parser.add_argument("--configs", type=int, default=64)
  parser.add_argument("--chunk-size", type=int, default=320,
                      help="episodes per compiled call in (a) (~15 MB each at Q = 4096)")
  parser.add_argument("--loop-configs", type=int, default=8,
                      help="configurations timed in (b), extrapolated")
  parser.add_argument("--step-configs", type=int, default=2,
                      help="configurations timed in (c), extrapolated")
  parser.add_argument("--scaling-configs", type=int, default=8)
  parser.add_argument("--scaling-resolution", type=int, default=64)
  parser.add_argument("--no-scaling", action="store_true")
  parser.add_argument("--eager-episodes", type=int, default=2,
                      help="episodes timed in (d), the eager step loop")
  parser.add_argument("--step-loops-only", action="store_true",
                      help="only time (c) against (d) on --eager-episodes episodes")
  parser.add_argument("--processes", default=None, metavar="N,M,...",
                      help="only time one sweep in N, M, ... local processes (episodes per "
                           "s, checkpoint and gather overhead); writes sweep_processes.json")
  parser.add_argument("--process-objects", type=int, default=8,
                      help="development objects of the --processes sweep")
  parser.add_argument("--process-configs", type=int, default=4,
                      help="alpha values of the --processes sweep")
  parser.add_argument("--process-chunk", type=int, default=4,
                      help="chunk size of the --processes sweep")
  args = parser.parse_args(argv)
  if args.processes:
    _processes(args)
    return
  if args.step_loops_only:
    _step_loops_only(args)
    return

  records = [report("load average at start (1 min)", os.getloadavg()[0], "",
                    note="other processes share this machine's 2 cores")]
  start = time.perf_counter()
  scenes = _object_arrays(sim.SINGLE_OBJECT_DEV_SET, resolution=args.resolution,
                          grid_size=args.grid_size, token_grid=args.token_grid)
  records.append(report("precompute/30 objects", time.perf_counter() - start, "s",
                        resolution=args.resolution))
  base = planner_config(budget=5)
  configs, points = _configs(base, args.configs)
  episodes = len(points) * len(scenes)

  durations, result = _time_chunks(scenes, configs, args.chunk_size)
  rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
  # Every chunk runs the same program on the same shapes: the steady state of the
  # whole call is the number of chunks times a steady chunk.
  steady_chunk = float(np.median(durations[1:])) if len(durations) > 1 else float(durations[0])
  steady = steady_chunk * len(durations)
  rate_a = episodes / steady
  records.append(report("a/sweep one call", steady, "s (steady)", episodes=episodes,
                        episodes_per_s=round(rate_a, 2), first_call_s=round(durations.sum(), 2),
                        compile_s=round(durations[0] - steady_chunk, 2),
                        chunks=len(durations), chunk_size=args.chunk_size,
                        devices=len(jax.devices()), peak_rss_gb=round(rss_gb, 2)))
  stamps = [time.perf_counter()]
  auto = sweep_lib.sweep(scenes, configs, chunk_size=args.chunk_size, max_occupied="auto",
                         progress=lambda count: stamps.append(time.perf_counter()))
  auto_chunks = np.diff(stamps)
  auto_steady = (float(np.median(auto_chunks[1:])) if len(auto_chunks) > 1
                 else float(auto_chunks[0])) * len(auto_chunks)
  same_views = float(np.mean(np.all(auto.views == result.views, axis=-1)))
  records.append(report("a-auto/sweep one call, max_occupied='auto'", auto_steady,
                        "s (steady)", episodes=episodes,
                        episodes_per_s=round(episodes / auto_steady, 2),
                        first_call_s=round(auto_chunks.sum(), 2),
                        fallback_chunks=auto.fallback_chunks,
                        share_of_episodes_with_the_same_views=round(same_views, 4)))
  small, _ = _configs(base, 2)
  cold, warm = _second_process(scenes[:2], small, 4)
  records.append(report("compile/first call, fresh process, cold cache", cold, "s",
                        episodes=4))
  records.append(report("compile/first call, second process, warm cache", warm, "s",
                        episodes=4, saved_s=round(cold - warm, 2)))

  loop_points = points[:args.loop_configs]
  first_b, per_b, views_b = _time_loop(_loop, scenes, base, loop_points)
  np.testing.assert_array_equal(views_b, result.views[0, :len(loop_points), :, 0])
  rate_b = 1.0 / per_b
  records.append(report("b/loop over run_episode", per_b * episodes, "s (extrapolated)",
                        timed_episodes=len(loop_points) * len(scenes),
                        episodes_per_s=round(rate_b, 2), first_call_s=round(first_b, 2)))
  step_points = points[:args.step_configs]
  first_c, per_c, views_c = _time_loop(_step_loop, scenes, base, step_points)
  np.testing.assert_array_equal(views_c, result.views[0, :len(step_points), :, 0])
  rate_c = 1.0 / per_c
  records.append(report("c/step loop with host round trips", per_c * episodes,
                        "s (extrapolated)", timed_episodes=len(step_points) * len(scenes),
                        episodes_per_s=round(rate_c, 2), first_call_s=round(first_c, 2)))
  eager_scenes = scenes[:args.eager_episodes]
  start = time.perf_counter()
  views_d = _step_loop(eager_scenes, base, points[:1], eager=True)
  per_d = (time.perf_counter() - start) / len(eager_scenes)
  np.testing.assert_array_equal(views_d, result.views[0, :1, :len(eager_scenes), 0])
  rate_d = 1.0 / per_d
  records.append(report("d/eager step loop (no jit)", per_d * episodes, "s (extrapolated)",
                        timed_episodes=len(eager_scenes), episodes_per_s=round(rate_d, 3)))
  records.append(report("ratio a/b (episodes per s)", rate_a / rate_b, "x"))
  records.append(report("ratio a/c (episodes per s)", rate_a / rate_c, "x"))
  records.append(report("ratio a/d (episodes per s)", rate_a / rate_d, "x"))
  records.append(report("ratio a-auto/a (episodes per s)", steady / auto_steady, "x"))
  records.append(report("ratio a-auto/c (episodes per s)", (episodes / auto_steady) / rate_c,
                        "x", note="(c) keeps the full buffer"))

  scaling = {}
  if not args.no_scaling:
    scaling = _scaling(args)
    for name, values in scaling.items():
      for x, seconds in values:
        records.append(report(f"scaling/{name}", seconds, "s per episode", x=x))
    _plot(scaling, RESULTS_DIR / "sweep.png")
  write_results("sweep", records, load_average=os.getloadavg(), resolution=args.resolution, grid_size=args.grid_size,
                token_grid=args.token_grid, configs=len(points), scenes=len(scenes),
                budget=base.budget, planner="matisse-g",
                scaling={k: [list(p) for p in v] for k, v in scaling.items()},
                note=("geometric stand-in generator; (b) and (c) timed on the first "
                      "loop/step configurations x 30 scenes and extrapolated linearly"))


if __name__ == "__main__":
  main()
