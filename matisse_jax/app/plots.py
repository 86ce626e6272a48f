"""Result plots of the ``matisse`` command line (host side, matplotlib Agg).

Every function validates its inputs before anything is written (a
``ValueError`` names the offending argument), renders one figure with the
Agg canvas (no ``pyplot``, no global state), writes it atomically (a temporary
file in the target directory, then ``os.replace``, so a reader never sees a
half-written file and a failure leaves nothing behind), and returns the path
written. The format follows the suffix (``.png``, ``.svg`` or ``.pdf``).

Each figure carries a small caption, by default :data:`DEFAULT_NOTE`: the
numbers come from the geometric stand-in generator, not from SAM 3D.

matplotlib is imported inside the functions, so ``import matisse_jax`` does
not import it.
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Mapping, Sequence

import numpy as np

from matisse_jax.sim.io import atomic_write

DEFAULT_NOTE = "geometric stand-in generator"
"""The caption of every figure unless the caller gives ``note=``."""

_FORMATS = (".png", ".svg", ".pdf")
_MAX_SURFACE_POINTS = 4000


# --------------------------------------------------------------------------- checks


def _check_path(path) -> pathlib.Path:
  try:
    path = pathlib.Path(path)
  except TypeError as error:
    raise ValueError(f"path must be a file path, got {path!r}") from error
  if path.suffix.lower() not in _FORMATS:
    raise ValueError(f"path must end with one of {_FORMATS}, got {str(path)!r}")
  return path


def _check_text(name: str, value) -> str:
  if not isinstance(value, str):
    raise ValueError(f"{name} must be a string, got {type(value).__name__}")
  return value


def _float_array(name: str, value, shape: Sequence[int | None], *, allow_nan: bool = False,
                 allow_empty: bool = False) -> np.ndarray:
  """A float64 array of ``shape`` (``None`` matches any size), finite (or NaN if allowed)."""
  try:
    array = np.asarray(value, dtype=np.float64)
  except (TypeError, ValueError) as error:
    raise ValueError(f"{name} must be a real array of shape {_spec(shape)}") from error
  if array.ndim != len(shape) or any(
      want is not None and want != got for want, got in zip(shape, array.shape)):
    raise ValueError(f"{name} must have shape {_spec(shape)}, got {array.shape}")
  if not allow_empty and array.size == 0:
    raise ValueError(f"{name} must not be empty, got shape {array.shape}")
  bad = np.isinf(array) if allow_nan else ~np.isfinite(array)
  if np.any(bad):
    raise ValueError(f"{name} must be finite{' (NaN allowed)' if allow_nan else ''}")
  return array


def _bool_array(name: str, value, shape: Sequence[int | None]) -> np.ndarray:
  array = np.asarray(value)
  if array.dtype != np.bool_:
    raise ValueError(f"{name} must be a boolean array, got dtype {array.dtype}")
  if array.ndim != len(shape) or any(
      want is not None and want != got for want, got in zip(shape, array.shape)):
    raise ValueError(f"{name} must have shape {_spec(shape)}, got {array.shape}")
  return array


def _spec(shape) -> tuple:
  return tuple("*" if s is None else s for s in shape)


def _nonempty_mapping(name: str, value) -> Mapping:
  if not isinstance(value, Mapping) or not value:
    raise ValueError(f"{name} must be a non-empty dict, got {value!r}")
  for key in value:
    if not isinstance(key, str):
      raise ValueError(f"{name} keys must be strings, got {key!r}")
  return value


def _view_lists(name: str, views_by_planner, num_candidates: int) -> dict[str, np.ndarray]:
  """Checks planner -> 1-D candidate indices in ``[0, num_candidates)`` (may be empty)."""
  _nonempty_mapping(name, views_by_planner)
  checked = {}
  for planner, views in views_by_planner.items():
    array = np.asarray(views)
    if array.size == 0:
      array = np.zeros((0,), np.int64)
    if array.ndim != 1 or not (np.issubdtype(array.dtype, np.integer)
                               and array.dtype != np.bool_):
      raise ValueError(f"{name}[{planner!r}] must be a 1-D sequence of ints, got {views!r}")
    if np.any(array < 0) or np.any(array >= num_candidates):
      raise ValueError(f"{name}[{planner!r}] must index [0, {num_candidates}), got {views!r}")
    checked[planner] = array.astype(np.int64)
  return checked


def _check_figsize(figsize, default: tuple[float, float]) -> tuple[float, float]:
  if figsize is None:
    return default
  size = _float_array("figsize", figsize, (2,))
  if np.any(size <= 0):
    raise ValueError(f"figsize must be positive, got {figsize}")
  return float(size[0]), float(size[1])


def _check_dpi(dpi) -> int:
  if isinstance(dpi, bool) or not isinstance(dpi, (int, np.integer)) or dpi < 10:
    raise ValueError(f"dpi must be an int >= 10, got {dpi!r}")
  return int(dpi)


# --------------------------------------------------------------------------- figures


def _figure(figsize: tuple[float, float], dpi: int):
  from matplotlib.backends.backend_agg import FigureCanvasAgg
  from matplotlib.figure import Figure
  import mpl_toolkits.mplot3d  # noqa: F401  registers the "3d" projection

  figure = Figure(figsize=figsize, dpi=dpi)
  FigureCanvasAgg(figure)
  return figure


def _finish(figure, path: pathlib.Path, *, title: str, note: str) -> pathlib.Path:
  """Adds title and caption, then writes ``figure`` to ``path`` atomically."""
  if title:
    figure.suptitle(title)
  figure.text(0.995, 0.005, note, ha="right", va="bottom", fontsize=7, color="0.35")
  return atomic_write(path, lambda stream: figure.savefig(
      stream, format=path.suffix.lower()[1:], dpi=figure.dpi))


def _colors(count: int) -> list:
  from matplotlib import colormaps

  palette = colormaps["tab10"].colors
  return [palette[i % len(palette)] for i in range(count)]


def _integer_ticks(axes) -> None:
  from matplotlib.ticker import MaxNLocator

  axes.xaxis.set_major_locator(MaxNLocator(integer=True))


def _grid(count: int, max_columns: int = 3) -> tuple[int, int]:
  columns = min(count, max_columns)
  return int(math.ceil(count / columns)), columns


def _equal_3d_limits(axes, points: np.ndarray) -> None:
  low, high = points.min(axis=0), points.max(axis=0)
  center = (low + high) / 2
  half = max(float(np.max(high - low)) / 2, 1e-6) * 1.05
  axes.set_xlim(center[0] - half, center[0] + half)
  axes.set_ylim(center[1] - half, center[1] + half)
  axes.set_zlim(center[2] - half, center[2] + half)
  axes.set_box_aspect((1, 1, 1))


def _subsample(points: np.ndarray, limit: int) -> np.ndarray:
  if points.shape[0] <= limit:
    return points
  return points[np.linspace(0, points.shape[0] - 1, limit).astype(np.int64)]


# --------------------------------------------------------------------------- plots


def plot_views(path, positions, valid, target, views_by_planner, *, surface_points=None,
               title: str = "", note: str = DEFAULT_NOTE, figsize=None,
               dpi: int = 100) -> pathlib.Path:
  """The views each planner chose, one 3D panel per planner.

  Each panel shows all candidate positions (valid ones as grey dots, invalid
  ones as faint crosses), the object surface points, the target, the chosen
  views numbered in acquisition order and joined by a line, and at each
  chosen view a short arrow along its viewing direction (towards the target).

  Args:
    path: output file (``.png``, ``.svg`` or ``.pdf``); parents are created.
    positions: [N, 3] candidate camera centres (metres).
    valid: [N] bool candidate validity.
    target: [3] the point the cameras look at.
    views_by_planner: planner name -> chosen candidate indices in order
      (each a 1-D sequence of ints in ``[0, N)``, possibly empty).
    surface_points: optional [P, 3] object surface samples (subsampled for
      drawing).
    title: figure title.
    note: caption (defaults to :data:`DEFAULT_NOTE`).
    figsize: optional ``(width, height)`` in inches; default 4.5 x 4.2 per
      panel on a grid of at most 3 columns.
    dpi: pixels per inch.

  Returns:
    The path written.
  """
  path = _check_path(path)
  positions = _float_array("positions", positions, (None, 3))
  num_candidates = positions.shape[0]
  valid = _bool_array("valid", valid, (num_candidates,))
  target = _float_array("target", target, (3,))
  views = _view_lists("views_by_planner", views_by_planner, num_candidates)
  if surface_points is not None:
    surface_points = _subsample(_float_array("surface_points", surface_points, (None, 3)),
                                _MAX_SURFACE_POINTS)
  title, note = _check_text("title", title), _check_text("note", note)
  rows, columns = _grid(len(views))
  figure = _figure(_check_figsize(figsize, (4.5 * columns, 4.2 * rows)), _check_dpi(dpi))

  extent = [positions, target[None]]
  if surface_points is not None:
    extent.append(surface_points)
  extent = np.concatenate(extent)
  arrow_length = 0.12 * max(float(np.max(np.ptp(extent, axis=0))), 1e-6)
  for index, ((planner, chosen), color) in enumerate(zip(views.items(), _colors(len(views)))):
    axes = figure.add_subplot(rows, columns, index + 1, projection="3d")
    axes.scatter(*positions[valid].T, s=8, color="0.55", depthshade=False, label="valid")
    if np.any(~valid):
      axes.scatter(*positions[~valid].T, s=12, marker="x", color="0.75", alpha=0.5,
                   depthshade=False, label="invalid")
    if surface_points is not None:
      axes.scatter(*surface_points.T, s=1, color="tab:brown", alpha=0.4, depthshade=False)
    axes.scatter(*target, s=60, marker="*", color="black", depthshade=False, label="target")
    if chosen.size:
      centers = positions[chosen]
      axes.plot(*centers.T, "-o", color=color, markersize=4, linewidth=1.5)
      to_target = target - centers
      norms = np.linalg.norm(to_target, axis=1, keepdims=True)
      directions = np.where(norms > 1e-9, to_target / np.maximum(norms, 1e-9), 0.0)
      axes.quiver(*centers.T, *directions.T, length=arrow_length, color=color, linewidth=1)
      for step, center in enumerate(centers, start=1):
        axes.text(*center, f" {step}", color=color, fontsize=8)
    axes.set_title(f"{planner} ({chosen.size} views)", fontsize=10)
    axes.set_xlabel("x (m)", fontsize=8)
    axes.set_ylabel("y (m)", fontsize=8)
    axes.set_zlabel("z (m)", fontsize=8)
    axes.tick_params(labelsize=6)
    _equal_3d_limits(axes, extent)
  return _finish(figure, path, title=title, note=note)


def plot_metric_per_step(path, curves, *, title: str = "", note: str = DEFAULT_NOTE,
                         figsize=None, dpi: int = 100) -> pathlib.Path:
  """Metrics against the number of acquired views, one panel per metric.

  Args:
    path: output file (``.png``, ``.svg`` or ``.pdf``).
    curves: ``curves[metric][planner]``: 1-D values, entry ``i`` after
      ``i + 1`` views; NaN after the episode stopped (not drawn).
    title: figure title.
    note: caption.
    figsize: optional ``(width, height)`` in inches; default 4.5 x 3.5 per
      panel, at most 3 columns.
    dpi: pixels per inch.

  Returns:
    The path written.
  """
  path = _check_path(path)
  _nonempty_mapping("curves", curves)
  checked = {}
  for metric, by_planner in curves.items():
    _nonempty_mapping(f"curves[{metric!r}]", by_planner)
    checked[metric] = {planner: _float_array(f"curves[{metric!r}][{planner!r}]", values, (None,),
                                             allow_nan=True)
                       for planner, values in by_planner.items()}
  title, note = _check_text("title", title), _check_text("note", note)
  planners = list(dict.fromkeys(p for by_planner in checked.values() for p in by_planner))
  color_of = dict(zip(planners, _colors(len(planners))))
  rows, columns = _grid(len(checked))
  figure = _figure(_check_figsize(figsize, (4.5 * columns, 3.5 * rows)), _check_dpi(dpi))
  for index, (metric, by_planner) in enumerate(checked.items()):
    axes = figure.add_subplot(rows, columns, index + 1)
    for planner, values in by_planner.items():
      axes.plot(np.arange(1, values.size + 1), values, "-o", markersize=3,
                color=color_of[planner], label=planner)
    axes.set_xlabel("views")
    _integer_ticks(axes)
    axes.set_ylabel(metric)
    axes.grid(alpha=0.3)
    axes.legend(fontsize=7)
  figure.tight_layout(rect=(0, 0.03, 1, 0.95 if title else 1))
  return _finish(figure, path, title=title, note=note)


def plot_uncertainty(path, token_centers, occupied, uncertainty, *, views_positions=None,
                     title: str = "", note: str = DEFAULT_NOTE, figsize=None,
                     dpi: int = 100) -> pathlib.Path:
  """The evidential uncertainty field on the occupied tokens, and its histogram.

  Left: a 3D scatter of the occupied token centres coloured by their
  uncertainty U (colour bar, 0 to 1), with the acquired camera positions if
  given. Right: the histogram of U over the occupied tokens.

  Args:
    path: output file (``.png``, ``.svg`` or ``.pdf``).
    token_centers: [Q, 3] token centres (metres).
    occupied: [Q] bool which tokens are occupied.
    uncertainty: [Q] uncertainty in ``[0, 1]``.
    views_positions: optional [K, 3] acquired camera centres.
    title: figure title.
    note: caption.
    figsize: optional ``(width, height)`` in inches; default 10 x 4.5.
    dpi: pixels per inch.

  Returns:
    The path written.
  """
  path = _check_path(path)
  token_centers = _float_array("token_centers", token_centers, (None, 3))
  num_tokens = token_centers.shape[0]
  occupied = _bool_array("occupied", occupied, (num_tokens,))
  uncertainty = _float_array("uncertainty", uncertainty, (num_tokens,))
  if np.any(uncertainty < 0) or np.any(uncertainty > 1):
    raise ValueError("uncertainty must lie in [0, 1]")
  if views_positions is not None:
    views_positions = _float_array("views_positions", views_positions, (None, 3),
                                   allow_empty=True)
  title, note = _check_text("title", title), _check_text("note", note)
  figure = _figure(_check_figsize(figsize, (10.0, 4.5)), _check_dpi(dpi))

  field = figure.add_subplot(1, 2, 1, projection="3d")
  centers, values = token_centers[occupied], uncertainty[occupied]
  scatter = field.scatter(*centers.T, c=values, cmap="viridis", vmin=0.0, vmax=1.0, s=14,
                          depthshade=False)
  figure.colorbar(scatter, ax=field, shrink=0.7, pad=0.1, label="uncertainty U")
  extent = [token_centers]
  if views_positions is not None and views_positions.size:
    field.scatter(*views_positions.T, s=30, marker="^", color="tab:red", depthshade=False,
                  label="views")
    for step, center in enumerate(views_positions, start=1):
      field.text(*center, f" {step}", color="tab:red", fontsize=8)
    field.legend(fontsize=7, loc="upper left")
    extent.append(views_positions)
  _equal_3d_limits(field, np.concatenate(extent))
  field.set_title(f"occupied tokens ({int(occupied.sum())} of {num_tokens})", fontsize=10)
  field.tick_params(labelsize=6)

  histogram = figure.add_subplot(1, 2, 2)
  histogram.hist(values, bins=20, range=(0.0, 1.0), color="tab:blue", edgecolor="white")
  histogram.set_xlim(0.0, 1.0)
  histogram.set_xlabel("uncertainty U")
  histogram.set_ylabel("occupied tokens")
  if values.size:
    histogram.axvline(float(values.mean()), color="black", linestyle="--", linewidth=1,
                      label=f"mean {values.mean():.3f}")
    histogram.legend(fontsize=7)
  return _finish(figure, path, title=title, note=note)


def plateau_curve(views, c0: float, c_inf: float, tau: float) -> np.ndarray:
  """The exponential plateau ``c(n) = c_inf + (c0 - c_inf) exp(-(n - 1) / tau)``.

  Args:
    views: [M] numbers of views n.
    c0: value at one view.
    c_inf: the plateau.
    tau: decay constant in views (> 0).

  Returns:
    [M] float64 c(n).
  """
  views = np.asarray(views, np.float64)
  return c_inf + (c0 - c_inf) * np.exp(-(views - 1.0) / tau)


def plot_keyframe_curves(path, curves, *, fits=None, plateau_views=None, title: str = "",
                         note: str = DEFAULT_NOTE, figsize=None,
                         dpi: int = 100) -> pathlib.Path:
  """Chamfer distance against the number of views, per method, with plateau fits.

  Args:
    path: output file (``.png``, ``.svg`` or ``.pdf``).
    curves: method name (e.g. ``"matisse-g"``, ``"sequential"``) ->
      ``(views [M], chamfer_mm [M])``; views finite, Chamfer may be NaN.
    fits: optional method -> ``(c0, c_inf, tau)`` of
      :func:`plateau_curve`, drawn dashed; keys must be in ``curves``.
    plateau_views: optional method -> views-to-plateau (int >= 1), drawn as
      a vertical dotted line; keys must be in ``curves``.
    title: figure title.
    note: caption.
    figsize: optional ``(width, height)`` in inches; default 6 x 4.
    dpi: pixels per inch.

  Returns:
    The path written.
  """
  path = _check_path(path)
  _nonempty_mapping("curves", curves)
  checked = {}
  for method, pair in curves.items():
    if not isinstance(pair, Sequence) or len(pair) != 2:
      raise ValueError(f"curves[{method!r}] must be a pair (views, chamfer), got {pair!r}")
    views = _float_array(f"curves[{method!r}] views", pair[0], (None,))
    chamfer = _float_array(f"curves[{method!r}] chamfer", pair[1], (views.size,),
                           allow_nan=True)
    checked[method] = (views, chamfer)
  checked_fits = {}
  if fits is not None:
    if not isinstance(fits, Mapping):
      raise ValueError(f"fits must be a dict, got {fits!r}")
    for method, fit in fits.items():
      if method not in checked:
        raise ValueError(f"fits has method {method!r} that is not in curves")
      c0, c_inf, tau = _float_array(f"fits[{method!r}]", fit, (3,))
      if tau <= 0:
        raise ValueError(f"fits[{method!r}] tau must be > 0, got {tau}")
      checked_fits[method] = (c0, c_inf, tau)
  checked_plateaus = {}
  if plateau_views is not None:
    if not isinstance(plateau_views, Mapping):
      raise ValueError(f"plateau_views must be a dict, got {plateau_views!r}")
    for method, plateau in plateau_views.items():
      if method not in checked:
        raise ValueError(f"plateau_views has method {method!r} that is not in curves")
      if (isinstance(plateau, bool) or not isinstance(plateau, (int, np.integer))
          or plateau < 1):
        raise ValueError(f"plateau_views[{method!r}] must be an int >= 1, got {plateau!r}")
      checked_plateaus[method] = int(plateau)
  title, note = _check_text("title", title), _check_text("note", note)
  figure = _figure(_check_figsize(figsize, (6.0, 4.0)), _check_dpi(dpi))
  axes = figure.add_subplot(1, 1, 1)
  for (method, (views, chamfer)), color in zip(checked.items(), _colors(len(checked))):
    axes.plot(views, chamfer, "o-", markersize=4, color=color, label=method)
    if method in checked_fits:
      c0, c_inf, tau = checked_fits[method]
      dense = np.linspace(1.0, max(float(views.max()), 1.0), 200)
      axes.plot(dense, plateau_curve(dense, c0, c_inf, tau), "--", color=color, linewidth=1,
                label=f"{method} fit (tau={tau:.2f})")
    if method in checked_plateaus:
      axes.axvline(checked_plateaus[method], color=color, linestyle=":", linewidth=1.2,
                   label=f"{method} plateau at {checked_plateaus[method]} views")
  axes.set_xlabel("views")
  _integer_ticks(axes)
  axes.set_ylabel("Chamfer distance (mm)")
  axes.grid(alpha=0.3)
  axes.legend(fontsize=7)
  figure.tight_layout(rect=(0, 0.03, 1, 0.95 if title else 1))
  return _finish(figure, path, title=title, note=note)


def plot_sensitivity(path, parameter: str, values, summary, *, log_x: bool = True,
                     title: str = "", note: str = DEFAULT_NOTE, figsize=None,
                     dpi: int = 100) -> pathlib.Path:
  """Mean metrics against a swept hyperparameter (e.g. alpha), one panel per metric.

  Args:
    path: output file (``.png``, ``.svg`` or ``.pdf``).
    parameter: the swept hyperparameter's name (x label).
    values: [S] swept values (finite; > 0 when ``log_x``).
    summary: metric name -> [S] mean metric at each value (NaN allowed).
    log_x: logarithmic x axis.
    title: figure title.
    note: caption.
    figsize: optional ``(width, height)`` in inches; default 4.5 x 3.5 per
      panel, at most 3 columns.
    dpi: pixels per inch.

  Returns:
    The path written.
  """
  path = _check_path(path)
  parameter = _check_text("parameter", parameter)
  if not parameter:
    raise ValueError("parameter must be a non-empty string")
  values = _float_array("values", values, (None,))
  if log_x and np.any(values <= 0):
    raise ValueError("values must be > 0 with log_x=True")
  _nonempty_mapping("summary", summary)
  checked = {metric: _float_array(f"summary[{metric!r}]", means, (values.size,), allow_nan=True)
             for metric, means in summary.items()}
  title, note = _check_text("title", title), _check_text("note", note)
  rows, columns = _grid(len(checked))
  figure = _figure(_check_figsize(figsize, (4.5 * columns, 3.5 * rows)), _check_dpi(dpi))
  order = np.argsort(values, kind="stable")
  for index, (metric, means) in enumerate(checked.items()):
    axes = figure.add_subplot(rows, columns, index + 1)
    axes.plot(values[order], means[order], "o-", markersize=4, color="tab:blue")
    if log_x:
      axes.set_xscale("log")
    axes.set_xlabel(parameter)
    axes.set_ylabel(f"mean {metric}")
    axes.grid(alpha=0.3, which="both")
  figure.tight_layout(rect=(0, 0.03, 1, 0.95 if title else 1))
  return _finish(figure, path, title=title, note=note)


def plot_scaling(path, series, *, xlabel: str = "size", ylabel: str = "seconds",
                 title: str = "", note: str = DEFAULT_NOTE, figsize=None,
                 dpi: int = 100) -> pathlib.Path:
  """Benchmark scaling curves on log-log axes.

  Args:
    path: output file (``.png``, ``.svg`` or ``.pdf``).
    series: name -> ``(x [M], seconds [M])``; x > 0, seconds > 0 or NaN
      (not drawn, e.g. out of memory).
    xlabel: x axis label (e.g. ``"candidates N"``).
    ylabel: y axis label.
    title: figure title.
    note: caption.
    figsize: optional ``(width, height)`` in inches; default 6 x 4.
    dpi: pixels per inch.

  Returns:
    The path written.
  """
  path = _check_path(path)
  _nonempty_mapping("series", series)
  checked = {}
  for name, pair in series.items():
    if not isinstance(pair, Sequence) or len(pair) != 2:
      raise ValueError(f"series[{name!r}] must be a pair (x, seconds), got {pair!r}")
    x = _float_array(f"series[{name!r}] x", pair[0], (None,))
    seconds = _float_array(f"series[{name!r}] seconds", pair[1], (x.size,), allow_nan=True)
    if np.any(x <= 0) or np.any(seconds <= 0):
      raise ValueError(f"series[{name!r}] must be > 0 for log-log axes")
    checked[name] = (x, seconds)
  xlabel, ylabel = _check_text("xlabel", xlabel), _check_text("ylabel", ylabel)
  title, note = _check_text("title", title), _check_text("note", note)
  figure = _figure(_check_figsize(figsize, (6.0, 4.0)), _check_dpi(dpi))
  axes = figure.add_subplot(1, 1, 1)
  for (name, (x, seconds)), color in zip(checked.items(), _colors(len(checked))):
    order = np.argsort(x, kind="stable")
    axes.plot(x[order], seconds[order], "o-", markersize=4, color=color, label=name)
  axes.set_xscale("log")
  axes.set_yscale("log")
  axes.set_xlabel(xlabel)
  axes.set_ylabel(ylabel)
  axes.grid(alpha=0.3, which="both")
  axes.legend(fontsize=7)
  figure.tight_layout(rect=(0, 0.03, 1, 0.95 if title else 1))
  return _finish(figure, path, title=title, note=note)
