"""Sweeps: equal to a Python loop over run_episode (views, memory, metrics),
independent of the chunk size, padded tabletop scenes, sharded over 4 CPU
devices equal to one device, the persistent compilation cache, the
configuration grid, the seeded initial view, and the ``matisse sweep``
command (JSON, table, PNG, exit code 2 without output on bad input)."""

import functools
import json
import os
import pickle
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import matisse_jax as mj
from matisse_jax.sim import sweep as sweep_lib
from matisse_jax.app import sweep_command
from matisse_jax.episode import run_episode
from matisse_jax.sim.metrics import episode_metrics
from matisse_jax.sim import object_scene, precompute
from tests._fixtures import object_case, without_test_cache

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
OBJECTS = ("030_fork", "013_apple")
TINY = dict(grid_size=32, token_grid=8)
GRID = dict(alpha=(0.1, 1.0), lam=(0.0, 0.5))
PLANNERS = ("matisse-g", "random")
SEEDS = (0, 1)
METRICS = ("chamfer_mm", "iou", "coverage")


def _object(name):
  return object_case(name)[1]  # the session's scenes (tests/_fixtures.py), TINY sizes


def _scenes():
  return [_object(name) for name in OBJECTS]


def write_scenes(path):
  """Pickles the precomputed scenes for a subprocess (which then skips the precompute)."""
  with open(path, "wb") as stream:
    pickle.dump([jax.device_get(arrays) for arrays in _scenes()], stream)
  return path


def _base(**overrides):
  options = dict(horizon=2, budget=4)
  options.update(overrides)
  return mj.planner_config(**options)


@functools.lru_cache(maxsize=None)
def _sweep(chunk_size=5, keep_memory=False, planners=PLANNERS):
  configs, _ = sweep_lib.config_grid(_base(), **GRID)
  return sweep_lib.sweep(_scenes(), configs, planners=planners, seeds=SEEDS,
                         chunk_size=chunk_size, keep_memory=keep_memory)


@functools.lru_cache(maxsize=None)
def _loop():
  """The reference: (planner, c, s, k) -> (EpisodeResult, metrics) by run_episode."""
  _, points = sweep_lib.config_grid(_base(), **GRID)
  episodes, metrics = {}, {}
  for p, planner in enumerate(PLANNERS):
    for c, point in enumerate(points):
      config = _base(**point)
      for s, arrays in enumerate(_scenes()):
        for k, seed in enumerate(SEEDS):
          view = sweep_lib.initial_view(arrays, seed)
          episode = run_episode(arrays, config, initial_view=view, planner=planner,
                                key=jax.random.PRNGKey(seed))
          # The reconstruction is a function of the scene and the views (the grid moves
          # alpha and lam only), so episodes with the same views share their metrics.
          views = (s, tuple(np.asarray(episode.views).tolist()))
          if views not in metrics:
            metrics[views] = episode_metrics(arrays, episode, masks=False)
          episodes[p, c, s, k] = episode, metrics[views]
  return episodes


def test_sweep_equals_a_loop_over_run_episode():
  result = _sweep()
  assert result.views.shape == (2, 4, 2, 2, 4) and result.memory is None
  for index, (episode, metrics) in _loop().items():
    np.testing.assert_array_equal(result.views[index], episode.views)
    np.testing.assert_array_equal(result.num_views[index], episode.num_views)
    for name in METRICS:
      np.testing.assert_array_equal(getattr(result.object_metrics, name)[index],
                                    getattr(metrics, name))
      np.testing.assert_array_equal(getattr(result.metrics, name)[index],
                                    np.mean(getattr(metrics, name)))
  summary = sweep_lib.summary(result)
  np.testing.assert_allclose(summary["iou"], result.metrics.iou.mean(axis=(2, 3)))


def test_the_chunk_size_does_not_change_the_results_and_memory_is_kept():
  small, whole = _sweep(), _sweep(2, True, PLANNERS[:1])  # test_checkpoint's program
  np.testing.assert_array_equal(whole.views, small.views[:1])
  for name in METRICS:
    np.testing.assert_array_equal(getattr(whole.object_metrics, name),
                                  getattr(small.object_metrics, name)[:1])
  for index, (episode, _) in _loop().items():
    if index[0] == 0:
      np.testing.assert_array_equal(whole.memory.evidence[index], episode.memory.evidence)
      np.testing.assert_array_equal(whole.memory.frames[index], episode.memory.frames)


def test_padded_tabletop_scenes_report_their_real_objects():
  from matisse_jax.sim.batch import stack_scenes
  from tests.sim.test_batch import _config, _tabletop  # shares scenes and compiled programs

  arrays = _tabletop()
  base = _config(arrays)
  configs, _ = sweep_lib.config_grid(base, alpha=(1.0,))
  stacked = stack_scenes([arrays], num_objects=arrays.num_objects + 1)
  result = sweep_lib.sweep(stacked, configs, planners=("matisse-g",), seeds=(0,))
  np.testing.assert_array_equal(result.object_mask, [[True, True, False]])
  episode = run_episode(arrays, base, initial_view=sweep_lib.initial_view(arrays, 0),
                        planner="matisse-g")
  metrics = episode_metrics(arrays, episode, masks=False)
  np.testing.assert_array_equal(result.views[0, 0, 0, 0], episode.views)
  for name in METRICS:
    values = getattr(result.object_metrics, name)[0, 0, 0, 0]
    np.testing.assert_array_equal(values[:2], getattr(metrics, name))
    assert np.isnan(values[2])
    np.testing.assert_allclose(getattr(result.metrics, name)[0, 0, 0, 0],
                               np.mean(getattr(metrics, name)), rtol=1e-6)


_SHARDED = textwrap.dedent("""
    import json, pickle, sys
    import jax, numpy as np
    counts = dict(hits=0)
    def listen(event, **kwargs):
      if event == "/jax/compilation_cache/cache_hits":
        counts["hits"] += 1
    jax.monitoring.register_event_listener(listen)
    from matisse_jax.sim import sweep as sweep_lib
    from tests.sim import test_sweep as t
    sweep_lib.enable_compilation_cache(sys.argv[1])
    configs, _ = sweep_lib.config_grid(t._base(), **t.GRID)
    with open(sys.argv[3], "rb") as stream:
      scenes = pickle.load(stream)
    result = sweep_lib.sweep(scenes, configs, planners=t.PLANNERS[:1], seeds=t.SEEDS,
                             chunk_size=8)
    np.savez(sys.argv[2], views=result.views, chamfer=result.object_metrics.chamfer_mm, iou=result.object_metrics.iou,
             coverage=result.object_metrics.coverage)
    print(json.dumps(dict(devices=len(jax.devices()), hits=counts["hits"])))
""")


def test_sharded_over_four_devices_equals_one_device_and_the_cache_is_reused(tmp_path):
  env = dict(without_test_cache(os.environ), PYTHONPATH=ROOT, XLA_FLAGS=" ".join(filter(None, [
      os.environ.get("XLA_FLAGS"), "--xla_force_host_platform_device_count=4"])))
  cache = tmp_path / "cache"
  scenes = write_scenes(tmp_path / "scenes.pkl")
  reports = []
  for run in range(2):
    out = tmp_path / f"run{run}.npz"
    done = subprocess.run([sys.executable, "-c", _SHARDED, str(cache), str(out), str(scenes)], env=env,
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    reports.append(json.loads(done.stdout.strip().splitlines()[-1]))
    single = _sweep()  # one device, chunks of 5
    saved = np.load(out)
    np.testing.assert_array_equal(saved["views"], single.views[:1])
    np.testing.assert_array_equal(saved["chamfer"], single.object_metrics.chamfer_mm[:1])
    np.testing.assert_array_equal(saved["iou"], single.object_metrics.iou[:1])
    np.testing.assert_array_equal(saved["coverage"], single.object_metrics.coverage[:1])
  assert reports[0]["devices"] == 4
  assert any(cache.iterdir())
  # The second process loads the compiled programs from the cache.
  assert reports[0]["hits"] == 0 and reports[1]["hits"] > 0


def test_config_grid_is_the_cartesian_product():
  configs, points = sweep_lib.config_grid(_base(gamma=0.8), alpha=(1.0, 2.0, 3.0),
                                          tau_occ=(0.0, 0.2))
  expected = [dict(alpha=a, tau_occ=t) for a in (1.0, 2.0, 3.0) for t in (0.0, 0.2)]
  assert points == expected
  assert configs.batch_shape == (6,)
  np.testing.assert_allclose(configs.alpha, [p["alpha"] for p in expected])
  np.testing.assert_allclose(configs.tau_occ, [p["tau_occ"] for p in expected])
  np.testing.assert_allclose(configs.gamma, 0.8)
  assert configs.budget == 4
  with pytest.raises(ValueError, match="horizon"):
    sweep_lib.config_grid(_base(), horizon=(1, 2))
  with pytest.raises(ValueError, match="alpha"):
    sweep_lib.config_grid(_base(), alpha=())
  with pytest.raises(ValueError, match="alpha"):
    sweep_lib.config_grid(_base(), alpha=(-1.0,))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_initial_view_is_the_seeded_draw_among_valid_candidates(seed):
  arrays = _object(OBJECTS[0])
  valid = np.flatnonzero(np.asarray(arrays.valid))
  view = sweep_lib.initial_view(arrays, seed)
  assert bool(arrays.valid[view])
  assert view == valid[np.random.default_rng(seed).integers(len(valid))]


def test_bad_arguments_raise():
  scenes, configs = _scenes(), _base()
  with pytest.raises(ValueError, match="planners"):
    sweep_lib.sweep(scenes, configs, planners=("greedy",))
  with pytest.raises(ValueError, match="chunk_size"):
    sweep_lib.sweep(scenes, configs, chunk_size=0)
  with pytest.raises(ValueError, match="checkpoint_dir"):
    sweep_lib.sweep(scenes, configs, resume=True)
  with pytest.raises(ValueError, match="seed"):
    sweep_lib.initial_view(scenes[0], -1)


def _cli(tmp_path, *extra):
  argv = ["--mesh", OBJECTS[0], "--mesh", OBJECTS[1], "--grid", "alpha=0.1,1", "--grid",
          "lam=0,0.5", "--planners", ",".join(PLANNERS), "--seeds", "0,1", "--chunk-size", "5",
          "--resolution", "64", "--grid-size", "32", "--token-grid", "8", "--samples", "256",
          "--budget", "4", "--horizon", "2", "--no-progress", "--no-compile-cache",
          "--json", str(tmp_path / "out.json"), *extra]
  return sweep_command.main(argv)


def test_the_sweep_command_writes_runs_summary_table_and_plot(tmp_path, capsys):
  assert _cli(tmp_path) == 0
  payload = json.loads((tmp_path / "out.json").read_text())
  assert payload["format_version"] == 2
  assert set(payload["planner_definitions"]) == set(payload["planners"])
  assert (tmp_path / "out.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  assert len(payload["runs"]) == 2 * 4 * 2 * 2  # planners x configurations x scenes x seeds
  _, points = sweep_lib.config_grid(_base(), **GRID)
  for run in payload["runs"]:
    index = (PLANNERS.index(run["planner"]), points.index(run["config"]),
             OBJECTS.index(run["scene"]), SEEDS.index(run["seed"]))
    episode, metrics = _loop()[index]
    assert run["views"] == [int(v) for v in np.asarray(episode.views) if v >= 0]
    assert run["views"][0] == sweep_lib.initial_view(_object(run["scene"]), run["seed"])
    for name in METRICS:
      np.testing.assert_allclose(run["metrics"][name], np.mean(getattr(metrics, name)),
                                 rtol=1e-6)
  for entry in payload["summary"]:
    runs = [r for r in payload["runs"]
            if r["config"] == entry["config"] and r["planner"] == entry["planner"]]
    for name in METRICS:
      np.testing.assert_allclose(entry[name], np.mean([r["metrics"][name] for r in runs]),
                                 rtol=1e-6)
  table = capsys.readouterr().out
  assert "alpha" in table and "CD (mm)" in table and "stand-in" in table


@pytest.mark.parametrize("extra, message", [
    (("--grid", "beta=1,2"), "beta"),
    (("--grid", "alpha=1,x"), "numbers"),
    (("--planners", "greedy"), "greedy"),
    (("--mesh", "/nonexistent/mesh.stl"), "mesh"),
    (("--resume",), "--checkpoint"),
    (("--json", "out.png"), ".png"),
])
def test_the_sweep_command_rejects_bad_input_without_output(tmp_path, capsys, extra, message):
  if extra[0] == "--grid":
    code = sweep_command.main(["--mesh", OBJECTS[0], *extra, "--json",
                               str(tmp_path / "out.json"), "--no-progress"])
  else:
    code = _cli(tmp_path, *extra)
  assert code == 2
  err = capsys.readouterr().err
  assert message in err and err.count("error") == 1
  assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("extra, message", [
    (("--grid", "alpha=1,-1"), "alpha"),
    (("--grid", "ell=0"), "ell"),
    (("--grid", "lam=0,1.5"), "lam"),
    (("--grid", "gamma=0"), "gamma"),
    (("--grid", "gamma=1.5"), "gamma"),
    (("--grid", "tau_occ=-0.1"), "tau_occ"),
    (("--grid", "alpha=1", "--mesh", "/nonexistent/mesh.stl"), "mesh.stl"),
    (("--grid", "alpha=1", "--mesh", OBJECTS[0]), "twice"),
    (("--grid", "alpha=1", "--setting", "tabletop", "--mesh", " , "), "group"),
])
def test_the_sweep_command_checks_every_argument_before_building_a_scene(
    tmp_path, capsys, monkeypatch, extra, message):
  from matisse_jax import sim

  def never(*args, **kwargs):
    raise AssertionError("a scene was built or precomputed before the arguments were checked")

  for name in ("precompute", "object_scene", "tabletop_scene"):
    monkeypatch.setattr(sim, name, never)
  code = sweep_command.main(["--mesh", OBJECTS[0], *extra, "--no-progress",
                             "--no-compile-cache", "--json", str(tmp_path / "out.json")])
  err = capsys.readouterr().err
  assert code == 2, err
  assert message in err and err.count("error") == 1
  assert list(tmp_path.iterdir()) == []


def test_the_sweep_outputs_are_written_all_or_none(tmp_path, monkeypatch):
  payload = dict(value=1.0)
  json_path = tmp_path / "out.json"

  def broken_plot(payload, stream):
    stream.write(b"\x89PNG")
    raise RuntimeError("plot failed")

  monkeypatch.setattr(sweep_command, "_render_plot", broken_plot)
  with pytest.raises(RuntimeError, match="plot failed"):
    sweep_command._write_outputs(payload, json_path)
  assert list(tmp_path.iterdir()) == []
  monkeypatch.setattr(sweep_command, "_render_plot", lambda payload, stream: stream.write(b"png"))
  with pytest.raises(ValueError):  # NaN is not JSON (allow_nan=False)
    sweep_command._write_outputs(dict(value=float("nan")), json_path)
  assert list(tmp_path.iterdir()) == []
  assert sweep_command._write_outputs(payload, json_path) == tmp_path / "out.png"
  assert json.loads(json_path.read_text()) == payload
  assert (tmp_path / "out.png").read_bytes() == b"png"


def test_the_sweep_command_rejects_a_degenerate_mesh(tmp_path, capsys):
  bad = tmp_path / "flat.obj"
  bad.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")  # a zero-area face
  out = tmp_path / "out"
  out.mkdir()
  code = sweep_command.main(["--mesh", str(bad), "--grid", "alpha=1", "--no-progress",
                             "--no-compile-cache", "--json", str(out / "out.json")])
  assert code == 2 and "flat" in capsys.readouterr().err
  assert list(out.iterdir()) == []


@pytest.mark.parametrize("share", [0.01, 1.0, sweep_lib.AUTO_OCCLUDER_SHARE])
def test_auto_buffer_bound_falls_back_and_equals_the_full_bound(share, monkeypatch):
  monkeypatch.setattr(sweep_lib, "AUTO_OCCLUDER_SHARE", share)
  configs, _ = sweep_lib.config_grid(_base(), **GRID)
  auto = sweep_lib.sweep(_scenes(), configs, planners=("matisse-g",), seeds=SEEDS,
                         chunk_size=5, max_occupied="auto")
  exact = _sweep(planners=PLANNERS)
  np.testing.assert_array_equal(auto.views[0], exact.views[0])
  for name in METRICS:
    np.testing.assert_array_equal(getattr(auto.metrics, name)[0],
                                  getattr(exact.metrics, name)[0])
  chunks = -(-auto.views[0].size // auto.views.shape[-1] // 5)
  if share == 0.01:  # 64 buffer slots per object: every chunk overflows and reruns
    assert auto.fallback_chunks == chunks
  elif share == 1.0:  # the full bound: nothing to fall back to
    assert auto.fallback_chunks == 0
  with pytest.raises(ValueError, match="max_occupied"):
    sweep_lib.sweep(_scenes(), configs, max_occupied="small")
