"""Result plots: valid images of the requested size, written atomically, that
change with their inputs and carry the stand-in caption; bad inputs raise a
ValueError naming the argument and write nothing."""

import subprocess
import sys

import matplotlib
import matplotlib.image
import numpy as np
import pytest

from matisse_jax.app import plots

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SMALL = dict(figsize=(4.0, 3.0), dpi=40)  # 160 x 120 pixels
SMALL_SHAPE = (120, 160, 4)


def _views_args(seed=0):
  rng = np.random.default_rng(seed)
  positions = rng.normal(size=(12, 3))
  valid = np.arange(12) % 5 != 0
  return dict(positions=positions, valid=valid, target=np.zeros(3),
              views_by_planner={"matisse": [1, 3, 7], "random": [2, 4]},
              surface_points=0.1 * rng.normal(size=(50, 3)))


def _metric_args(seed=0):
  rng = np.random.default_rng(seed)
  return dict(curves={"chamfer_mm": {"matisse": list(10 * rng.uniform(size=4)) + [np.nan],
                                     "random": list(10 * rng.uniform(size=5))},
                      "iou": {"matisse": list(rng.uniform(size=5))}})


def _uncertainty_args(seed=0):
  rng = np.random.default_rng(seed)
  return dict(token_centers=rng.uniform(size=(27, 3)), occupied=rng.uniform(size=27) > 0.3,
              uncertainty=rng.uniform(size=27), views_positions=rng.normal(size=(3, 3)))


def _keyframe_args(seed=0):
  rng = np.random.default_rng(seed)
  chamfer = np.sort(10 * rng.uniform(size=5))[::-1]
  return dict(curves={"matisse-g": ([1, 2, 3, 4, 5], chamfer),
                      "sequential": ([1, 2, 3, 4, 5], chamfer + 2)},
              fits={"matisse-g": (chamfer[0], chamfer[-1], 1.2)},
              plateau_views={"matisse-g": 3})


def _sensitivity_args(seed=0):
  rng = np.random.default_rng(seed)
  return dict(parameter="alpha", values=[0.01, 0.1, 1.0, 10.0],
              summary={"iou": rng.uniform(size=4), "views": 1 + 9 * rng.uniform(size=4)})


def _scaling_args(seed=0):
  rng = np.random.default_rng(seed)
  x = np.array([10.0, 100.0, 1000.0])
  return dict(series={"jax": (x, 1e-3 * x * (1 + rng.uniform(size=3))),
                      "numpy": (x, [1e-2, 1e-1, np.nan])})


CASES = {
    "views": (plots.plot_views, _views_args),
    "metric_per_step": (plots.plot_metric_per_step, _metric_args),
    "uncertainty": (plots.plot_uncertainty, _uncertainty_args),
    "keyframe_curves": (plots.plot_keyframe_curves, _keyframe_args),
    "sensitivity": (plots.plot_sensitivity, _sensitivity_args),
    "scaling": (plots.plot_scaling, _scaling_args),
}


def _draw(name, directory, seed=0, filename="plot.png", **overrides):
  function, make_args = CASES[name]
  args = make_args(seed) | SMALL | overrides
  return function(directory / filename, **args)


def _read_png(path):
  assert path.read_bytes()[:8] == PNG_MAGIC
  return matplotlib.image.imread(path)


@pytest.mark.parametrize("name", sorted(CASES))
def test_writes_a_png_of_the_requested_size_atomically(name, tmp_path):
  directory = tmp_path / "nested" / "out"
  path = _draw(name, directory)
  assert path == directory / "plot.png"
  image = _read_png(path)
  assert image.shape == SMALL_SHAPE
  assert np.ptp(image[..., :3]) > 0.5  # something was drawn
  assert sorted(p.name for p in directory.iterdir()) == ["plot.png"]


@pytest.mark.parametrize("name", sorted(CASES))
def test_different_inputs_give_different_images(name, tmp_path):
  first = _read_png(_draw(name, tmp_path, seed=0, filename="a.png"))
  second = _read_png(_draw(name, tmp_path, seed=1, filename="b.png"))
  again = _read_png(_draw(name, tmp_path, seed=0, filename="c.png"))
  assert not np.array_equal(first, second)
  np.testing.assert_array_equal(first, again)


def test_caption_says_geometric_stand_in_unless_a_note_is_given(tmp_path):
  with matplotlib.rc_context({"svg.fonttype": "none"}):
    default = _draw("keyframe_curves", tmp_path, filename="default.svg").read_text()
    custom = _draw("keyframe_curves", tmp_path, filename="custom.svg",
                   note="SAM 3D run 7").read_text()
  assert plots.DEFAULT_NOTE == "geometric stand-in generator"
  assert plots.DEFAULT_NOTE in default and plots.DEFAULT_NOTE not in custom
  assert "SAM 3D run 7" in custom
  with_default = _read_png(_draw("views", tmp_path, filename="a.png"))
  with_note = _read_png(_draw("views", tmp_path, filename="b.png", note="another note"))
  assert not np.array_equal(with_default, with_note)


def test_overwrites_an_existing_file(tmp_path):
  path = tmp_path / "plot.png"
  path.write_bytes(b"old")
  _draw("sensitivity", tmp_path)
  assert _read_png(path).shape == SMALL_SHAPE
  assert sorted(p.name for p in tmp_path.iterdir()) == ["plot.png"]


def test_plateau_curve_starts_at_c0_and_tends_to_c_inf():
  values = plots.plateau_curve([1.0, 2.0, 1e6], 10.0, 4.0, 2.0)
  np.testing.assert_allclose(values, [10.0, 4.0 + 6.0 * np.exp(-0.5), 4.0])


BAD_INPUTS = [
    ("views", dict(positions=np.zeros((12, 2))), "positions"),
    ("views", dict(valid=np.ones(11, bool)), "valid"),
    ("views", dict(valid=np.ones(12)), "valid"),
    ("views", dict(target=[0.0, np.nan, 0.0]), "target"),
    ("views", dict(views_by_planner={}), "views_by_planner"),
    ("views", dict(views_by_planner={"matisse": [0, 12]}), "views_by_planner"),
    ("views", dict(views_by_planner={"matisse": [0.5]}), "views_by_planner"),
    ("views", dict(surface_points=np.zeros((0, 3))), "surface_points"),
    ("metric_per_step", dict(curves={}), "curves"),
    ("metric_per_step", dict(curves={"iou": {"a": [0.1, np.inf]}}), "curves"),
    ("metric_per_step", dict(curves={"iou": {"a": []}}), "curves"),
    ("uncertainty", dict(uncertainty=np.full(27, 1.5)), "uncertainty"),
    ("uncertainty", dict(occupied=np.ones(26, bool)), "occupied"),
    ("uncertainty", dict(token_centers=np.zeros((0, 3)), occupied=np.ones(0, bool),
                         uncertainty=np.zeros(0)), "token_centers"),
    ("uncertainty", dict(views_positions=np.zeros((2, 4))), "views_positions"),
    ("keyframe_curves", dict(fits={"nope": (1.0, 0.5, 1.0)}), "fits"),
    ("keyframe_curves", dict(fits={"matisse-g": (1.0, 0.5, 0.0)}), "fits"),
    ("keyframe_curves", dict(plateau_views={"matisse-g": 0}), "plateau_views"),
    ("keyframe_curves", dict(curves={"m": ([1, 2, 3], [1.0, 2.0])}), "curves"),
    ("sensitivity", dict(values=[0.0, 1.0, 2.0, 3.0]), "values"),
    ("sensitivity", dict(summary={"iou": [0.1, 0.2]}), "summary"),
    ("sensitivity", dict(parameter=""), "parameter"),
    ("scaling", dict(series={"jax": ([0.0, 1.0], [1.0, 1.0])}), "series"),
    ("views", dict(dpi=0), "dpi"),
    ("views", dict(figsize=(4.0, -1.0)), "figsize"),
    ("views", dict(title=3), "title"),
]


@pytest.mark.parametrize("name, overrides, argument", BAD_INPUTS)
def test_bad_inputs_raise_naming_the_argument_and_write_nothing(name, overrides, argument,
                                                                tmp_path):
  with pytest.raises(ValueError, match=argument):
    _draw(name, tmp_path / "out", **overrides)
  assert not (tmp_path / "out").exists()


def test_unknown_suffix_is_refused(tmp_path):
  with pytest.raises(ValueError, match="path"):
    _draw("scaling", tmp_path, filename="plot.jpeg")
  assert list(tmp_path.iterdir()) == []


def test_importing_the_package_does_not_import_matplotlib():
  # The one fresh interpreter for both import boundaries: no matplotlib until a plot
  # is drawn, and no torch at all (bridges/test_api's boundary, checked here too).
  code = ("import sys, matisse_jax, matisse_jax.app.plots, matisse_jax.sim.export; "
          "assert 'matplotlib' not in sys.modules, 'matplotlib imported'; "
          "assert 'torch' not in sys.modules, 'torch was imported'")
  result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
  assert result.returncode == 0, result.stderr
