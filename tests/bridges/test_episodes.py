"""The batched driver of a torch generator: cached encodings, lockstep episodes, bad outputs."""

import dataclasses
import json

import jax
import numpy as np
import pytest

torch = pytest.importorskip("torch")

import bridges  # noqa: E402
from bridges.learned import LearnedGenerator, load_generator  # noqa: E402
from bridges.scenes import ball_depth_views  # noqa: E402
import matisse_jax as mj  # noqa: E402
from matisse_jax.app import cli, learned  # noqa: E402
from tests._fixtures import object_case, tabletop_case  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def small_generator():
  """An untrained generator of the test scenes' grid sizes (T = 8, G = 32, 32-pixel crops)."""
  torch.manual_seed(0)
  return LearnedGenerator(token_grid=8, grid_size=32, channels=16, crop_size=32).eval()


def test_decoding_cached_encodings_gives_the_forward_outputs_bit_for_bit(small_generator):
  views = ball_depth_views(3, size=32)
  forward = small_generator(views)
  encoded = small_generator.encode_views(views)
  assert encoded["rays"].dtype == torch.uint8 and encoded["hidden"].shape[0] == 3
  # Three view sets side by side: the first is the forward's; the others must not change it.
  order = [torch.tensor(o) for o in ([0, 1, 2], [2, 0, 1], [1, 1, 0])]
  stacked = {name: torch.stack([value[o] for o in order]) for name, value in encoded.items()}
  batched = small_generator.decode_views(stacked)
  assert torch.equal(batched.evidence[0], forward.evidence)
  assert torch.equal(batched.occupancy_logits[0], forward.occupancy_logits)
  # The evidence is mass-relative within each set: a set's order permutes its rows.
  torch.testing.assert_close(batched.evidence[1], forward.evidence[order[1]])
  # The pooled ray states are the ray features of the same views.
  pooled = small_generator.ray_channels(encoded["rays"][None])[0]
  assert torch.equal(pooled, small_generator.cell_ray_features(views))


def _play(generator, batch, planner="matisse-g", tau_occ=0.0, seeds=(0, 1, 2), case=object_case):
  scene, arrays = case()
  valid = np.flatnonzero(np.asarray(arrays.valid))
  episodes = [bridges.Episode(scene=0, first=int(valid[s]), key=jax.random.PRNGKey(s),
                              label=f"seed {s}") for s in seeds]
  return learned.play([scene], [arrays], generator,
                      [mj.planner_config(tau_occ=tau_occ, budget=3)], episodes,
                      planner=planner, batch=batch)


@pytest.mark.parametrize("planner", ["matisse-g", "random"])
def test_lockstep_batches_choose_the_views_of_episodes_played_one_by_one(small_generator,
                                                                          planner):
  alone, _ = _play(small_generator, 1, planner)
  together, timings = _play(small_generator, 2, planner)  # a full chunk and a padded one
  assert timings["compile_s"] > 0 and timings["steps"] > 0
  for one, other in zip(alone, together):
    assert one.views == other.views and len(one.views) == 3
    np.testing.assert_array_equal(one.occupancy, other.occupancy)
    np.testing.assert_array_equal(one.uncertainty, other.uncertainty)


def test_the_driver_equals_the_per_step_rebuild_of_every_objects_memory(small_generator):
  """Reference: every step reruns the generator on all views of each object and rebuilds
  the memory with memory_update, as the driver before the batched loop did."""
  scene, arrays = tabletop_case()
  config = mj.planner_config(tau_occ=0.0, budget=3)
  first = int(np.flatnonzero(np.asarray(arrays.valid))[0])
  result = learned.plan_scene(scene, arrays, small_generator, config, planner="matisse-g",
                              first=first, key=jax.random.PRNGKey(0))
  objects = learned.SceneGenerator(scene, small_generator)
  for o in range(scene.num_objects):
    evidence, occupancy, _ = objects(o, result["views"])
    np.testing.assert_array_equal(result["occupancy"][-1][o], occupancy)
    memory = mj.memory_init(arrays.num_tokens, config.memory_depth)
    for row, frame in zip(evidence, result["views"]):
      memory = mj.memory_update(memory, row[None], np.array([frame]))
    expected = mj.evidential_uncertainty(mj.accumulated_evidence(memory), config.alpha)
    np.testing.assert_allclose(result["uncertainty"][o], np.asarray(expected), rtol=1e-6)


def test_the_grounded_generator_plays_through_the_driver_and_loads_by_weights(tmp_path):
  """The same shapes as the lockstep test above (object case, batch 2, budget 3): its
  compiled planning programs are reused."""
  from bridges.grounded import GroundedGenerator  # noqa: PLC0415
  from bridges.learned import save_weights  # noqa: PLC0415
  from matisse_jax.app import training  # noqa: PLC0415

  torch.manual_seed(0)
  tiny = GroundedGenerator(**dict(training.TINY_MODEL, token_grid=8, grid_size=32,
                                  position_frequencies=3)).eval()
  path = tmp_path / "g.pt"
  save_weights(tiny, path, {"name": "g"})
  generator = learned.load_trained_generator(str(path))
  label = learned.generator_label(generator, ["025_mug"])
  assert "'g' (bridges.GroundedGenerator" in label
  scene, arrays = object_case()
  episodes = [bridges.Episode(scene=0, first=s, key=jax.random.PRNGKey(s)) for s in (0, 1)]
  records, _ = learned.play([scene], [arrays], generator, [mj.planner_config(tau_occ=0.0,
                                                                            budget=3)],
                            episodes, planner="matisse-g", batch=2)
  for record, episode in zip(records, episodes):
    assert record.views[0] == episode.first and len(set(record.views)) == 3
    assert record.occupancy.shape == (3, 1, 32 ** 3)
  # --weights belongs to the trained generator: refused elsewhere, before any work.
  out = tmp_path / "x.json"
  for command in (["evaluate", "--mesh", "014_lemon"], ["sweep", "--mesh", "014_lemon"]):
    try:
      code = cli.main(command + ["--weights", str(path), "--json", str(out)])
    except SystemExit as exit_:
      code = exit_.code
    assert code == 2 and not out.exists()


class _PerPairOnly:
  """The small generator without encode_views/decode_views: the driver calls it per pair."""

  def __init__(self, generator):
    self.generator, self.token_grid, self.grid_size = generator, 8, 32
    self.crop_size = generator.crop_size

  def __call__(self, views):
    return self.generator(views)


def test_a_generator_without_the_cached_methods_is_called_per_pair(small_generator):
  cached, _ = _play(small_generator, 3, seeds=(0, 1))
  plain, _ = _play(_PerPairOnly(small_generator), 3, seeds=(0, 1))
  for one, other in zip(cached, plain):
    assert one.views == other.views
    np.testing.assert_array_equal(one.occupancy, other.occupancy)


class _Broken(_PerPairOnly):
  def __init__(self, generator, how):
    super().__init__(generator)
    self.how, self.calls = how, 0

  def __call__(self, views):
    output = self.generator(views)
    self.calls += 1
    if self.how == "nan" and self.calls == 2:
      return dataclasses.replace(output, occupancy_logits=output.occupancy_logits * np.nan)
    if self.how == "probabilities":
      return dataclasses.replace(output, occupancy_logits=torch.sigmoid(
          output.occupancy_logits) * 0 + 0.5)
    return output


def test_non_finite_outputs_stop_the_run_naming_the_episode_and_view(small_generator):
  finished = []
  with pytest.raises(bridges.GeneratorOutputError, match=r"seed 0, object 0, after view 2"):
    scene, arrays = object_case()
    episodes = [bridges.Episode(scene=0, first=3, key=jax.random.PRNGKey(0), label="seed 0")]
    learned.play([scene], [arrays], _Broken(small_generator, "nan"),
                 [mj.planner_config(tau_occ=0.0, budget=3)], episodes, planner="matisse-g",
                 on_done=lambda i, r: finished.append(i))
  assert not finished


def test_an_all_full_grid_warns_naming_the_generator(small_generator):
  with pytest.warns(RuntimeWarning, match="decodes all full"):
    _play(_Broken(small_generator, "probabilities"), 1, seeds=(0,))


def test_a_batch_of_zero_or_too_large_is_refused_before_any_work(small_generator, tmp_path):
  with pytest.raises(ValueError, match="batch must be a positive int"):
    _play(small_generator, 0)
  scene, arrays = object_case()
  many = [bridges.Episode(scene=0, first=0, key=jax.random.PRNGKey(0))] * 10 ** 5
  with pytest.raises(ValueError, match="more than half of this machine"):
    learned.play([scene], [arrays], small_generator, [mj.planner_config(budget=3)], many,
                 planner="matisse-g", batch=10 ** 5)
  out = tmp_path / "x.json"
  with pytest.raises(SystemExit) as exit_:
    cli.main(["evaluate", "--generator", "trained", "--mesh", "014_lemon", "--batch", "0",
              "--json", str(out)])
  assert exit_.value.code == 2 and not out.exists()


def test_a_truncated_weights_file_is_one_value_error_naming_it(tmp_path):
  for name in ("learned-small.pt", "learned-small.json"):
    (tmp_path / name).write_bytes((bridges.learned.WEIGHTS_DIR / name).read_bytes())
  weights = tmp_path / "learned-small.pt"
  weights.write_bytes(weights.read_bytes()[:1000])
  with pytest.raises(ValueError, match=r"learned-small.pt: the weights file is truncated"):
    load_generator(weights)
  weights.write_bytes(b"")
  with pytest.raises(ValueError, match="restore it"):
    load_generator(weights)


def test_the_label_names_the_evaluated_meshes_the_generator_was_trained_on():
  generator = type("G", (), {"manifest": json.loads(
      (bridges.learned.WEIGHTS_DIR / "learned-small.json").read_text())})()
  assert "none of the evaluated meshes" in learned.generator_label(generator, ["025_mug"])
  label = learned.generator_label(generator, ["tabletop0:025_mug+065-b_cups"])
  assert "trained on 065-b_cups" in label and "none of" not in label


def _specs():
  scene, _ = object_case()
  other, _ = object_case("025_mug")
  from matisse_jax.app.evaluation import SceneSpec  # noqa: PLC0415
  return [SceneSpec("030_fork", lambda: scene), SceneSpec("025_mug", lambda: other)]


def test_an_evaluation_killed_after_a_chunk_resumes_to_the_same_runs(small_generator, tmp_path):
  from matisse_jax.app.journal import Journal, JournalError  # noqa: PLC0415

  specs, options = _specs(), dict(generator=small_generator, budget=2, progress=False,
                                  batch=1, overrides=dict(tau_occ=0.0))
  fingerprint = learned.evaluation_fingerprint(specs, ["matisse-g"], [0], small_generator, 2,
                                               {}, 1)
  whole = learned.evaluate(specs, ["matisse-g"], [0], **options)
  path = tmp_path / "out.json.journal"
  journal = Journal(path, fingerprint, resume=False)
  journal.start()
  played = []
  original = learned.play

  def killed_after_one_chunk(*args, **kwargs):
    if played:
      raise KeyboardInterrupt  # the process dies here: the first chunk is journaled
    played.append(1)
    return original(*args, **kwargs)

  learned.play = killed_after_one_chunk
  try:
    with pytest.raises(KeyboardInterrupt):
      learned.evaluate(specs, ["matisse-g"], [0], journal=journal, **options)
  finally:
    learned.play = original
  with open(path, "ab") as handle:
    handle.write(b'{"chunk": "matisse-g/1", "rec')  # a line torn by SIGKILL
  with pytest.raises(JournalError, match="unfinished run"):
    Journal(path, fingerprint, resume=False)
  with pytest.raises(JournalError, match="batch differs"):
    Journal(path, dict(fingerprint, batch=2), resume=True)
  resumed_journal = Journal(path, fingerprint, resume=True)
  assert len(resumed_journal) == 1
  resumed = learned.evaluate(specs, ["matisse-g"], [0], journal=resumed_journal, **options)
  for one, other in zip(whole["runs"], resumed["runs"]):
    for name in ("compile_s", "plan_time_s", "generator_time_s", "episode_s"):
      one.pop(name), other.pop(name)
    assert one == other


def test_a_sweep_with_the_trained_generator_resumes_after_a_kill(tmp_path, monkeypatch):
  """The journal is the evaluation's (its resumed runs equal an uninterrupted run's,
  tested above); here: the sweep journals chunks, resumes only what is left, and refuses
  other arguments."""
  from matisse_jax.app import sweep_command  # noqa: PLC0415

  arguments = ["--generator", "trained", "--mesh", "014_lemon", "--grid", "alpha=0.1,1",
               "--planners", "matisse-g", "--seeds", "0", "--budget", "2", "--resolution", "64",
               "--samples", "512", "--chunk-size", "1", "--no-progress", "--no-compile-cache"]
  original, calls = learned.play, []

  def killed_in_the_second_chunk(*args, **kwargs):
    calls.append(1)
    if len(calls) == 2:
      raise KeyboardInterrupt
    return original(*args, **kwargs)

  monkeypatch.setattr(learned, "play", killed_in_the_second_chunk)
  out, checkpoint = tmp_path / "out.json", tmp_path / "ck"
  with pytest.raises(KeyboardInterrupt):
    sweep_command.main(arguments + ["--json", str(out), "--checkpoint", str(checkpoint)])
  assert not out.exists()
  (journal,) = checkpoint.glob("generator-journal-*.jsonl")
  first = json.loads(journal.read_text().splitlines()[1])["records"]
  assert sweep_command.main(arguments + ["--json", str(out), "--checkpoint", str(checkpoint),
                                         "--resume", "--budget", "3"]) == 2
  assert sweep_command.main(arguments + ["--json", str(out), "--checkpoint", str(checkpoint),
                                         "--resume"]) == 0
  assert len(calls) == 3 and not journal.exists()  # the resumed run played the second chunk
  payload = json.loads(out.read_text())
  assert "trained generator 'learned-small'" in payload["generator"]
  assert [run["config"]["alpha"] for run in payload["runs"]] == [0.1, 1.0]
  assert payload["runs"][0]["views"] == first[0]["views"]
  assert all(len(run["views"]) == 2 for run in payload["runs"])


def test_a_users_own_generator_plans_a_ycb_object_through_the_driver(capsys):
  from examples import own_generator  # noqa: PLC0415

  results = own_generator.main(["--small", "--seeds", "0", "--planners", "matisse-g"])
  _, arrays = object_case("025_mug")  # the example's scene, at the same small sizes
  for planner in ("matisse-g",):
    run = results[(planner, 0)]
    assert run["views"][0] == learned.initial_view(arrays, 0)
    assert len(set(run["views"])) == 4 and 0.2 < run["iou"] <= 1.0
  assert "matisse-g  seed 0" in capsys.readouterr().out
