"""The trained generator: shipped weights, quality against carving, evidence, training, the loop."""

import functools
import json

import jax
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import bridges  # noqa: E402
from bridges.learned import LearnedGenerator, load_generator, state_checksum  # noqa: E402
from bridges.scenes import ball_depth_views  # noqa: E402
import matisse_jax as mj  # noqa: E402
from matisse_jax import sim  # noqa: E402
from matisse_jax.app import cli, learned, training  # noqa: E402
from matisse_jax.sim.metrics import frames_metrics, reconstruction_metrics  # noqa: E402
from tests._fixtures import object_case, tabletop_case  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def generator():
  return load_generator()


def test_the_shipped_weights_load_with_their_checksum_and_recorded_outputs(generator):
  manifest = generator.manifest
  state = {name: value.to(torch.float16) for name, value in generator.state_dict().items()}
  assert state_checksum(state) == manifest["checksum"]
  assert manifest["data"]["ycb"] == list(training.TRAINING_YCB)
  output = generator(ball_depth_views(3))
  recorded = manifest["fixed_input"]
  logits = output.occupancy_logits
  assert float((logits > 0).float().mean()) == pytest.approx(recorded["occupied_fraction"],
                                                             abs=1e-4)
  assert float(logits.mean()) == pytest.approx(recorded["logits_mean"], abs=1e-3)
  assert float(output.evidence.sum()) == pytest.approx(recorded["evidence_sum"], rel=1e-4)


def test_a_changed_weight_fails_the_checksum(tmp_path, generator):
  path = tmp_path / "w.pt"
  manifest = dict(generator.manifest)
  bridges.learned.save_weights(generator, path, {"name": "w"})
  assert load_generator(path).manifest["checksum"] == manifest["checksum"]
  state = torch.load(path, weights_only=True)
  first = next(iter(state))
  state[first] = state[first] + 1
  torch.save(state, path)
  with pytest.raises(ValueError, match="checksum"):
    load_generator(path)
  with pytest.raises(ValueError, match="no generator weights"):
    load_generator("no-such-weights")


def test_the_trained_generator_fills_in_what_carving_cannot(generator):
  # A held-out dev mesh seen from two fixed views: carving keeps every unseen
  # cell, the generator completes the shape.
  scene = sim.object_scene("013_apple", width=128, height=128)
  arrays = sim.precompute(scene, num_samples=512, progress=False)
  views = [0, 26]
  render = learned.view_renderer(scene)
  batch = learned.view_batch(scene, [render(v) for v in views], views)
  occupancy = generator(batch).occupancy_logits.numpy().reshape(1, -1) > 0
  acquired = np.zeros(arrays.num_candidates, bool)
  acquired[views] = True
  ours = float(reconstruction_metrics(arrays, occupancy, acquired).iou[0])
  _, carved, _ = frames_metrics(arrays, np.asarray(views, np.int32))
  assert ours > float(carved) + 0.05, (ours, float(carved))


def test_its_evidence_is_the_hooked_attention_of_its_own_cross_attention(generator):
  views = ball_depth_views(2)
  module = bridges.find_cross_attention(generator, block=0)
  assert module is generator.cross_attention
  generator.batch_invariant = False  # the V views in one attention call, one recording
  try:
    with bridges.CrossAttentionRecorder(module, patch_start=generator.patch_start,
                                        patch_end=generator.patch_start + 64,
                                        keep_logits=True) as recorder:
      recorder.start_view(0)
      output = generator(views)
  finally:
    generator.batch_invariant = True
  raw = LearnedGenerator(**generator.manifest["config"], return_logits=True)
  raw.load_state_dict(generator.state_dict())
  logits = raw.eval()(views).attention_logits  # [V, heads, Q, L]
  # The hook recomputes q k^T / sqrt(d) from the module's inputs: the same logits.
  torch.testing.assert_close(recorder.result().logits[0], logits, rtol=1e-5, atol=1e-5)
  expected = bridges.mass_relative_evidence(logits, patch_start=5, patch_end=69)
  torch.testing.assert_close(output.evidence, expected)
  # One view at a time (the default): the same evidence up to the matmuls' rounding.
  torch.testing.assert_close(generator(views).evidence, expected)


def test_it_needs_depth_inputs_and_crops_of_its_size():
  model = LearnedGenerator(**training.TINY_MODEL)
  with pytest.raises(ValueError, match="depths"):
    model(bridges.scenes.views_on_a_circle(2))
  with pytest.raises(ValueError, match="64 x 64"):
    model(ball_depth_views(2, size=32))


def test_training_runs_a_few_steps_and_the_loss_falls(tmp_path):
  recipe = training.DataRecipe(shapes=3, ycb_poses=0, views=3)
  data = training.build_dataset(recipe, workers=1, progress=False)
  train = training.TrainRecipe(steps=16, batch=2, learning_rate=3e-3, warmup=2,
                               model=training.TINY_MODEL)
  straight, history = training.train(data, train, directory=tmp_path / "a", progress=False)
  assert history[-1] < history[0]
  # Stopped after 8 steps and resumed from its checkpoint, it ends where the straight run did.
  training.train(data, train, directory=tmp_path / "b", progress=False, stop_after=8)
  resumed, again = training.train(data, train, directory=tmp_path / "b", progress=False)
  assert again == history
  for a, b in zip(resumed.state_dict().values(), straight.state_dict().values()):
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_the_training_command_writes_weights_and_a_manifest(tmp_path):
  out = tmp_path / "tiny.pt"
  assert training.main(["--tiny", "--shapes", "2", "--ycb-poses", "0", "--views", "2",
                        "--steps", "3", "--batch", "1", "--validation", "1", "--cache", "",
                        "--workers", "1", "--work", str(tmp_path / "work"), "--out", str(out),
                        "--no-progress"]) == 0
  manifest = json.loads(out.with_suffix(".json").read_text())
  assert manifest["training"]["steps"] == 3 and manifest["data"]["entries"] == 2
  assert set(manifest["validation"]["per_view_count"]) == {"1", "2"}
  assert load_generator(out).manifest["checksum"] == manifest["checksum"]


def test_an_episode_with_the_trained_generator_runs_from_the_cli(tmp_path, capsys):
  out = tmp_path / "eval.json"
  assert cli.main(["evaluate", "--generator", "trained", "--mesh", "014_lemon", "--planners",
                   "matisse-g", "--budget", "3", "--seeds", "0", "--json", str(out),
                   "--no-progress"]) == 0
  payload = json.loads(out.read_text())
  assert "trained generator 'learned-small'" in payload["generator"]
  (run,) = payload["runs"]
  assert 1 <= len(run["views"]) <= 3 and len(run["metrics_per_view"]["iou"]) == len(run["views"])
  assert 0.0 < run["metrics"]["iou"] <= 1.0
  assert "trained generator" in capsys.readouterr().out


@pytest.fixture(scope="module")
def small_generator():
  """An untrained generator of the test scenes' grid sizes (T = 8, G = 32, 32-pixel crops)."""
  torch.manual_seed(0)
  return LearnedGenerator(token_grid=8, grid_size=32, channels=16, crop_size=32).eval()


@pytest.mark.parametrize("planner", ["matisse-g", "oracle"])
def test_the_scene_driver_equals_the_bridge_planner_on_one_object(small_generator, planner):
  scene, arrays = object_case()
  config = mj.planner_config(tau_occ=0.0, budget=3)
  first = int(np.flatnonzero(np.asarray(arrays.valid))[0])
  result = learned.plan_scene(scene, arrays, small_generator, config, planner=planner,
                              first=first, key=jax.random.PRNGKey(0))
  obj = scene.objects[0]
  bridge = bridges.plan_with_generator(
      small_generator, learned.view_renderer(scene, crop_size=32), arrays.cameras,
      cube_center=obj.center, cube_edge=obj.edge, config=config, first=first,
      valid=arrays.valid, metric=scene.metric, center=scene.target, planner=planner,
      scene=arrays, on_copy="allow")
  assert result["views"] == list(bridge.selected) and len(result["views"]) == 3
  for occupancy, step in zip(result["occupancy"], bridge.steps):
    np.testing.assert_array_equal(occupancy[0], np.reshape(step.occupancy, -1))


def test_the_scene_driver_runs_every_object_and_freezes_them_one_by_one(small_generator):
  scene, arrays = tabletop_case()
  first = int(np.flatnonzero(np.asarray(arrays.valid))[0])
  run = functools.partial(learned.plan_scene, scene, arrays, small_generator,
                          planner="matisse-g", first=first, key=jax.random.PRNGKey(0))
  fixed = run(mj.planner_config(tau_occ=0.0, budget=3))
  assert fixed["stop_reason"] == "budget" and len(fixed["views"]) == 3
  assert fixed["updated"].shape == (3, 2) and fixed["updated"].all()
  # Every object's reconstruction is its own generator call on its own crops.
  for o in range(2):
    _, occupancy, _ = learned.SceneGenerator(scene, small_generator)(o, fixed["views"])
    np.testing.assert_array_equal(fixed["occupancy"][-1][o], occupancy)
  # A threshold no change reaches from below freezes everything at the second view.
  frozen = run(mj.planner_config(tau_occ=1e6, budget=3))
  assert frozen["stop_reason"] == "stable" and len(frozen["views"]) == 2
  record = learned.run_episode(scene, arrays, small_generator,
                               mj.planner_config(tau_occ=0.0, budget=2), planner="occupancy-f",
                               seed=0)
  assert len(record["metrics_per_view"]["iou"]) == len(record["views"]) == 2
  assert all(np.isfinite(v) for v in record["metrics"].values())


def test_the_scene_driver_plays_groups_in_sequence_and_freezes_only_the_current_group(
    small_generator):
  scene, arrays = tabletop_case()
  groups = dict(object_groups=np.array([0, 1]), candidate_groups=np.array([0] * 5 + [1] * 5))
  run = functools.partial(learned.plan_scene, scene, arrays, small_generator, planner="random",
                          first=2, key=jax.random.PRNGKey(0), **groups)
  fixed = run(mj.planner_config(tau_occ=0.0, budget=5))
  # The shares of 5 views by group size (3 then 2), each view among its group's candidates.
  assert fixed["view_groups"] == [0, 0, 0, 1, 1] and fixed["updated"].all()
  assert groups["candidate_groups"][fixed["views"]].tolist() == fixed["view_groups"]
  # Object 1 cannot freeze during group 0; it freezes at group 1's first view.
  frozen = run(mj.planner_config(tau_occ=1e6, budget=5))
  assert frozen["stop_reason"] == "stable" and frozen["view_groups"] == [0, 0, 1]
  assert frozen["updated"].tolist() == [[True, True], [True, True], [False, True]]


def _ray_features_numpy(views, grid):
  """Straightforward per-view reference of LearnedGenerator.cell_ray_features."""
  axis = (np.arange(grid) + 0.5) / grid - 0.5
  cells = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
  free, surface, unknown, behind = [], [], [], []
  for v in range(views.depths.shape[0]):
    pose = views.world_from_camera[v].numpy().astype(np.float64)
    k = views.intrinsics[v].numpy().astype(np.float64)
    local = (cells - pose[:3, 3]) @ pose[:3, :3]
    z = local[:, 2]
    u = np.floor(k[0, 0] * local[:, 0] / z + k[0, 2]).astype(int)
    w = np.floor(k[1, 1] * local[:, 1] / z + k[1, 2]).astype(int)
    size = views.depths.shape[-1]
    inside = (z > 0) & (u >= 0) & (u < size) & (w >= 0) & (w < size)
    r, c = np.clip(w, 0, size - 1), np.clip(u, 0, size - 1)
    depth = views.depths[v].numpy()[r, c]
    mask = views.masks[v].numpy()[r, c] & inside
    known = views.known[v].numpy()[r, c] & inside
    margin = 1.0 / grid
    f = known & (~mask | (z < depth - margin))
    s = mask & (np.abs(z - depth) <= margin)
    free.append(f), surface.append(s), unknown.append(~known)
    behind.append(~(f | s | ~known))
  return np.stack([np.any(free, 0), np.mean(surface, 0), np.mean(unknown, 0),
                   np.mean(behind, 0)]).reshape(4, grid, grid, grid)


def test_the_ray_features_match_a_per_view_numpy_reference():
  views = ball_depth_views(3)
  known = views.known.clone()
  known[1, :, :20] = False  # some unknown pixels
  views = bridges.ViewBatch(**{**views.__dict__, "known": known})
  model = LearnedGenerator(**training.TINY_MODEL, grid_size=32, token_grid=8)
  ours = model.cell_ray_features(views).numpy()
  expected = _ray_features_numpy(views, 32)
  # float32 against float64 projections: a cell on a pixel border may flip.
  assert np.mean(np.abs(ours - expected) > 1e-6) < 1e-3
  assert ours[0].mean() > 0.3 and ours[1].sum() > 0 and ours[2].sum() > 0


def test_the_demo_with_the_trained_generator_labels_its_outputs(tmp_path, capsys):
  assert cli.main(["demo", "--generator", "trained", "--object", "014_lemon", "--planners",
                   "matisse-g,random", "--budget", "2", "--out", str(tmp_path)]) == 0
  payload = json.loads((tmp_path / "results.json").read_text())
  assert "trained generator" in payload["generator"]
  assert [r["planner"] for r in payload["runs"]] == ["matisse-g", "random"]
  for name in ("object_views.png", "object_metrics.png", "object_uncertainty.png",
               "object.glb"):
    assert (tmp_path / name).stat().st_size > 0
  assert "trained generator" in capsys.readouterr().out
