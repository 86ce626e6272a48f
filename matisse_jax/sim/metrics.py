"""Reconstruction metrics: Chamfer distance, occupancy IoU, surface coverage (JAX).

All functions are jit-able with static point counts (masks select the real
points) and use chunked pairwise distances, which is exact and fine for a few
thousand points per set.

* Chamfer distance: the mean of the two directed mean nearest-neighbour
  distances, ``(mean_a min_b |a - b| + mean_b min_a |a - b|) / 2``
  (unsquared Euclidean distances, in the units of the points).
* IoU: ``|P and T| / |P or T|`` of two occupancy grids (1 when both are
  empty).
* Surface coverage: the fraction of true surface samples within ``radius``
  (one grid cell) of an observed point.
* Mask IoU (:func:`mask_iou`): the paper's 2D metric. Each object's
  reconstruction and its true occupancy are rendered as silhouettes (one
  exact ray per pixel of a ``MASK_WIDTH``-pixel-wide image through the
  ``G^3`` grid) from every held-out candidate (valid, not acquired); the IoU
  of the two masks, averaged over the views where either is non-empty. Each
  object is rendered alone (no other object or box hides it).

:func:`reconstruction_metrics` evaluates all three per object of a scene
from a carved reconstruction (reconstruction surface: the centres of its
surface cells; true surface: the scene's seeded surface samples).
:func:`frames_metrics` carves a set of views and returns the object-mean
metrics; :func:`metrics_per_view` gives them after each view of an episode.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from matisse_jax import _checks
from matisse_jax import occupancy_map
from matisse_jax.episode import EpisodeResult
from matisse_jax.occupancy import carve
from matisse_jax.scene_arrays import SceneArrays
from matisse_jax.scene_arrays import initial_reconstruction
from matisse_jax.termination import occupancy_change

DEFAULT_CHUNK = 1024
DEFAULT_MAX_POINTS = 4096
MASK_WIDTH = 48
"""Pixels across the masks of :func:`mask_iou` (height by the camera's aspect)."""
METRIC_NAMES = ("chamfer_mm", "iou", "coverage", "mask_iou")
"""The fields of :class:`ReconstructionMetrics`, the keys of :func:`metrics_per_view`."""


def _check_points(name, points, mask):
  points = jnp.asarray(points)
  _checks.check_floating(name, points)
  _checks.check_shape(name, points, (None, 3))
  if mask is None:
    mask = jnp.ones(points.shape[0], bool)
  mask = jnp.asarray(mask)
  _checks.check_bool(f"{name}_mask", mask)
  _checks.check_shape(f"{name}_mask", mask, (points.shape[0],))
  return points, mask


def nearest_distance(queries, points, points_mask, *, chunk: int = DEFAULT_CHUNK) -> jax.Array:
  """Distance from each query to the nearest masked point (``inf`` if none).

  Args:
    queries: [M, 3] float.
    points: [P, 3] float.
    points_mask: [P] bool, which points count.
    chunk: static number of queries per block of the [chunk, P] distances.

  Returns:
    [M] float32 distances.
  """
  queries = jnp.asarray(queries, jnp.float32)
  points = jnp.asarray(points, jnp.float32)
  # Centring on the masked points keeps the expanded form below accurate
  # for objects far from the world origin (float32 rounding scales with
  # the squared norms).
  center = (jnp.sum(jnp.where(points_mask[:, None], points, 0.0), axis=0)
            / jnp.maximum(jnp.sum(points_mask), 1))
  queries = queries - center
  points = points - center
  num_queries = queries.shape[0]
  if num_queries == 0:
    return jnp.zeros((0,), jnp.float32)
  chunk = max(1, min(chunk, num_queries))
  padded = -(-num_queries // chunk) * chunk
  blocks = jnp.pad(queries, ((0, padded - num_queries), (0, 0))).reshape(-1, chunk, 3)
  point_norms = jnp.sum(points * points, axis=-1)

  def block(q):
    # |q - p|^2 = |q|^2 + |p|^2 - 2 q.p turns the block into one matmul; the
    # clamp at 0 absorbs the rounding.
    squared = (jnp.sum(q * q, axis=-1)[:, None] + point_norms[None, :]
               - 2.0 * jnp.matmul(q, points.T, precision=jax.lax.Precision.HIGHEST))
    squared = jnp.where(points_mask[None, :], jnp.maximum(squared, 0.0), jnp.inf)
    return jnp.min(squared, axis=-1, initial=jnp.inf)

  squared = jax.lax.map(block, blocks).reshape(-1)[:num_queries]
  return jnp.sqrt(squared)


def chamfer_distance(a, b, *, a_mask=None, b_mask=None, chunk: int = DEFAULT_CHUNK) -> jax.Array:
  """Bidirectional Chamfer distance between two point sets.

  ``(mean_{a in A} min_{b in B} |a - b| + mean_{b in B} min_{a in A} |a - b|) / 2``
  over the masked points; ``inf`` when either set is empty.

  Args:
    a: [M, 3] float points.
    b: [P, 3] float points.
    a_mask: optional [M] bool, the points of ``a`` that count.
    b_mask: optional [P] bool.
    chunk: static block size of the pairwise distances.

  Returns:
    Scalar float32, in the units of the points.
  """
  a, a_mask = _check_points("a", a, a_mask)
  b, b_mask = _check_points("b", b, b_mask)
  chunk = _checks.check_static_int("chunk", chunk, minimum=1)
  return _chamfer(a, a_mask, b, b_mask, chunk)


def pairwise_nearest(a, a_mask, b, b_mask, chunk):
  """Both directed nearest distances from one pass over the [M, P] distances.

  Returns:
    ``(a_to_b, b_to_a)``: [M] and [P] float32 (``inf`` without masked points).
  """
  a = jnp.asarray(a, jnp.float32)
  b = jnp.asarray(b, jnp.float32)
  center = jnp.sum(jnp.where(b_mask[:, None], b, 0.0), axis=0) / jnp.maximum(jnp.sum(b_mask), 1)
  a, b = a - center, b - center
  num_a = a.shape[0]
  chunk = max(1, min(chunk, num_a))
  padded = -(-num_a // chunk) * chunk
  blocks = jnp.pad(a, ((0, padded - num_a), (0, 0))).reshape(-1, chunk, 3)
  block_mask = jnp.pad(a_mask, (0, padded - num_a)).reshape(-1, chunk)
  b_norms = jnp.sum(b * b, axis=-1)

  def step(column_min, block):
    q, q_mask = block
    squared = (jnp.sum(q * q, axis=-1)[:, None] + b_norms[None, :]
               - 2.0 * jnp.matmul(q, b.T, precision=jax.lax.Precision.HIGHEST))
    squared = jnp.maximum(squared, 0.0)
    row = jnp.min(jnp.where(b_mask[None, :], squared, jnp.inf), axis=-1)
    column = jnp.min(jnp.where(q_mask[:, None], squared, jnp.inf), axis=0)
    return jnp.minimum(column_min, column), row

  column_min, rows = jax.lax.scan(step, jnp.full(b.shape[0], jnp.inf), (blocks, block_mask))
  return jnp.sqrt(rows.reshape(-1)[:num_a]), jnp.sqrt(column_min)


def _chamfer(a, a_mask, b, b_mask, chunk):
  if a.shape[0] == 0 or b.shape[0] == 0:
    return jnp.float32(jnp.inf)
  to_b, to_a = pairwise_nearest(a, a_mask, b, b_mask, chunk)

  def directed(distance, mask):
    count = jnp.sum(mask)
    total = jnp.sum(jnp.where(mask, distance, 0.0))
    return total / jnp.maximum(count, 1)

  empty = (jnp.sum(a_mask) == 0) | (jnp.sum(b_mask) == 0)
  return jnp.where(empty, jnp.inf, 0.5 * (directed(to_b, a_mask) + directed(to_a, b_mask)))


def occupancy_iou(predicted, target, *, batch_dims: int = 0) -> jax.Array:
  """Intersection over union of boolean occupancies.

  Args:
    predicted: [*batch, ...] bool.
    target: [*batch, ...] bool, same shape.
    batch_dims: static number of leading axes to keep.

  Returns:
    [*batch] float32 IoU (1 where both are empty).
  """
  _checks.check_bool("predicted", predicted)
  _checks.check_bool("target", target)
  if jnp.shape(predicted) != jnp.shape(target):
    raise ValueError(f"predicted and target must have the same shape, got "
                     f"{jnp.shape(predicted)} and {jnp.shape(target)}")
  # |P and T| / |P or T| = 1 - |P xor T| / |P or T|; both empty gives 1.
  return 1.0 - occupancy_change(predicted, target, batch_dims=batch_dims)


def surface_coverage(samples, points, *, radius, points_mask=None, samples_mask=None,
                     chunk: int = DEFAULT_CHUNK) -> jax.Array:
  """Fraction of surface samples within ``radius`` of some masked point.

  Args:
    samples: [S, 3] float true surface samples.
    points: [P, 3] float observed points.
    radius: scalar distance threshold (inclusive).
    points_mask: optional [P] bool.
    samples_mask: optional [S] bool, the samples that count.
    chunk: static block size.

  Returns:
    Scalar float32 in [0, 1] (0 without counted samples).
  """
  samples, samples_mask = _check_points("samples", samples, samples_mask)
  points, points_mask = _check_points("points", points, points_mask)
  if jnp.ndim(radius) != 0:
    raise ValueError(f"radius must be a scalar, got shape {jnp.shape(radius)}")
  _checks.check_nonnegative("radius", radius)
  chunk = _checks.check_static_int("chunk", chunk, minimum=1)
  near = nearest_distance(samples, points, points_mask, chunk=chunk) <= radius
  count = jnp.sum(samples_mask)
  return (jnp.sum(near & samples_mask) / jnp.maximum(count, 1)).astype(jnp.float32)


def surface_cells(occupancy) -> jax.Array:
  """Occupied cells with an empty 6-neighbour (outside the grid counts as empty).

  Args:
    occupancy: [..., G, G, G] bool.

  Returns:
    [..., G, G, G] bool.
  """
  occupancy = jnp.asarray(occupancy)
  _checks.check_bool("occupancy", occupancy)
  if occupancy.ndim < 3:
    raise ValueError(f"occupancy must have shape [..., G, G, G], got {occupancy.shape}")
  batch = occupancy.ndim - 3
  padded = jnp.pad(occupancy, [(0, 0)] * batch + [(1, 1)] * 3, constant_values=False)
  interior = occupancy
  for axis in range(batch, batch + 3):
    size = occupancy.shape[axis]
    for start in (0, 2):
      neighbour = jax.lax.slice_in_dim(padded, start, start + size, axis=axis)
      other = [a for a in range(batch, batch + 3) if a != axis]
      for a in other:
        neighbour = jax.lax.slice_in_dim(neighbour, 1, 1 + occupancy.shape[a], axis=a)
      interior = interior & neighbour
  return occupancy & ~interior


def sample_cells(cells, *, max_points: int):
  """A fixed subset of at most ``max_points`` of the True cells.

  All True cells when there are at most ``max_points``. Otherwise each True
  cell is kept when a fixed pseudo-random number of its index (Knuth's
  multiplicative hash, ``i * 2654435761 mod 2^32``, a Weyl sequence spread
  evenly over [0, 1)) is below ``0.95 * max_points / count``, which keeps
  about 95% of ``max_points`` cells; in the rare case that more are kept, the
  first ``max_points`` (by index) are used. Equal inputs give equal subsets,
  and no RNG key is needed.

  Args:
    cells: [C] bool.
    max_points: static K.

  Returns:
    ``(index, mask)``: [min(K, C)] int32 cell indices and bool mask of the
    real ones.
  """
  cells = jnp.asarray(cells)
  total = cells.shape[0]
  size = min(max_points, total)
  count = jnp.sum(cells, dtype=jnp.int32)
  hashed = jnp.arange(total, dtype=jnp.uint32) * jnp.uint32(2654435761)
  uniform = hashed.astype(jnp.float32) * jnp.float32(2.0 ** -32)
  fraction = jnp.where(count <= size, 2.0, 0.95 * size / jnp.maximum(count, 1))
  keep = cells & (uniform < fraction)
  (index,) = jnp.nonzero(keep, size=size, fill_value=total)
  mask = index < total
  return jnp.minimum(index, total - 1).astype(jnp.int32), mask


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True)
class ReconstructionMetrics:
  """Per-object reconstruction quality.

  Attributes:
    chamfer_mm: [O] float32 Chamfer distance (mm) between the reconstruction
      surface and the true surface samples.
    iou: [O] float32 IoU of the carved grid against the true voxelization.
    coverage: [O] float32 fraction of true surface samples within one cell of
      a point observed by an acquired view.
    mask_iou: [O] float32 mean IoU of the reconstruction's and the truth's
      silhouettes from the held-out candidates (:func:`mask_iou`), or None
      where it was not computed (``matisse_jax.sim.sweep`` leaves it out: a
      sweep is the fast path).

  Padded objects (``SceneArrays.object_mask``) get NaN in every field.
  """

  chamfer_mm: jax.Array  # [O]
  iou: jax.Array  # [O]
  coverage: jax.Array  # [O]
  mask_iou: jax.Array | None = None  # [O]


def reconstruction_metrics(arrays, carved, acquired, *, max_points: int = DEFAULT_MAX_POINTS,
                           chunk: int = DEFAULT_CHUNK, masks: bool = True) -> ReconstructionMetrics:
  """Chamfer (mm), IoU and coverage of every object's reconstruction (jit-able).

  The reconstruction surface is the centres of the surface cells
  (:func:`surface_cells`) of the carved grid, at most ``max_points`` of them
  (:func:`sample_cells`); the true surface is ``arrays.samples``. Coverage
  counts the samples observed by any acquired view (``arrays.observed``).

  Args:
    arrays: a :class:`~matisse_jax.sim.SceneArrays`.
    carved: [O, G^3] bool reconstruction.
    acquired: [N] bool, the views acquired so far.
    max_points: static bound on the reconstruction points per object.
    chunk: static block size of the pairwise distances.
    masks: static; False leaves out the mask IoU (``mask_iou`` is None), which renders
      every held-out candidate and takes nearly all of the metrics' time.

  Returns:
    A :class:`ReconstructionMetrics` of [O] arrays, NaN for padded objects
    (``arrays.object_mask``).
  """
  carved = jnp.asarray(carved)
  acquired = jnp.asarray(acquired)
  num_objects, grid = arrays.num_objects, arrays.grid_size
  _checks.check_bool("carved", carved)
  _checks.check_shape("carved", carved, (num_objects, grid ** 3))
  _checks.check_bool("acquired", acquired)
  _checks.check_shape("acquired", acquired, (arrays.num_candidates,))
  max_points = _checks.check_static_int("max_points", max_points, minimum=1)
  chunk = _checks.check_static_int("chunk", chunk, minimum=1)
  _checks.check_type("masks", masks, bool)
  return reconstruction_metrics_unchecked(arrays, carved, acquired, max_points, chunk, masks)


@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def reconstruction_metrics_unchecked(arrays, carved, acquired, max_points, chunk, masks=True,
                                     truth=None):
  """:func:`reconstruction_metrics` unchecked; ``truth``: optional [N, O, R] true silhouettes
  at :data:`MASK_WIDTH` (``_true_silhouettes``), to compute them once for many calls."""
  grid = arrays.grid_size
  surface = surface_cells(carved.reshape(-1, grid, grid, grid)).reshape(carved.shape)

  def per_object(cells, origin, size, samples):
    index, mask = sample_cells(cells, max_points=max_points)
    ijk = jnp.stack([index // (grid * grid), (index // grid) % grid, index % grid], axis=-1)
    points = origin + (ijk.astype(jnp.float32) + 0.5) * size
    return _chamfer(points, mask, samples, jnp.ones(samples.shape[0], bool), chunk)

  chamfer = jax.vmap(per_object)(surface, arrays.cube_origin, arrays.cell_size, arrays.samples)
  iou = occupancy_iou(carved, arrays.true_occupancy, batch_dims=1)
  seen = jnp.any(arrays.observed & acquired[:, None, None], axis=0)  # [O, S]
  coverage = jnp.mean(seen.astype(jnp.float32), axis=-1)
  real = arrays.real_objects
  nan = jnp.float32(jnp.nan)
  mask_values = None
  if masks:
    truth = _true_silhouettes(arrays) if truth is None else truth
    mask_values = jnp.where(real, _mask_iou_against(arrays, carved, acquired, truth, MASK_WIDTH),
                            nan)
  return ReconstructionMetrics(chamfer_mm=jnp.where(real, 1000.0 * chamfer, nan),
                               iou=jnp.where(real, iou, nan),
                               coverage=jnp.where(real, coverage, nan),
                               mask_iou=mask_values)


def mask_iou(arrays: SceneArrays, carved, acquired, *, width: int = MASK_WIDTH) -> jax.Array:
  """[O] float32 mask IoU of every object's reconstruction from the held-out candidates.

  Each object's ``carved`` grid and its true occupancy are rendered as
  silhouettes from every valid candidate not in ``acquired`` (an exact ray
  per pixel of a ``width``-pixel-wide image through the ``G^3`` cells, the
  object alone); the IoU of the two masks is averaged over the views where
  either mask is non-empty. NaN where no held-out view sees either.

  Args:
    arrays: a :class:`~matisse_jax.sim.SceneArrays`.
    carved: [O, G^3] bool reconstruction.
    acquired: [N] bool, the views acquired (not held out).
    width: static pixels across the masks.
  """
  carved = jnp.asarray(carved)
  acquired = jnp.asarray(acquired)
  _checks.check_bool("carved", carved)
  _checks.check_shape("carved", carved, (arrays.num_objects, arrays.grid_size ** 3))
  _checks.check_bool("acquired", acquired)
  _checks.check_shape("acquired", acquired, (arrays.num_candidates,))
  width = _checks.check_static_int("width", width, minimum=1)
  return mask_iou_unchecked(arrays, carved, acquired, width)


@functools.partial(jax.jit, static_argnums=(3,))
def mask_iou_unchecked(arrays, carved, acquired, width):
  return _mask_iou_against(arrays, carved, acquired, _true_silhouettes(arrays, width), width)


def _silhouettes(arrays: SceneArrays, occupancy, width: int) -> jax.Array:
  """[N, O, R] bool: each object's ``occupancy`` [O, G^3] seen from every candidate, alone."""
  grid = arrays.grid_size

  def per_camera(camera):
    def silhouette(cells, low, size):
      return jnp.isfinite(occupancy_map.lattice_depth(camera, cells[None], low[None], size[None],
                                                      grid=grid, width=width))

    return jax.vmap(silhouette)(occupancy, arrays.cube_origin, arrays.cell_size)

  return jax.lax.map(per_camera, arrays.cameras)


def _true_silhouettes(arrays: SceneArrays, width: int = MASK_WIDTH) -> jax.Array:
  """[N, O, R] bool silhouettes of the true occupancy, the truth of :func:`mask_iou`."""
  return _silhouettes(arrays, arrays.true_occupancy, width)


def _mask_iou_against(arrays, carved, acquired, truth, width):
  """:func:`mask_iou` with the true silhouettes given (computed once for many reconstructions)."""
  mine = _silhouettes(arrays, carved, width)
  inter, union = jnp.sum(mine & truth, axis=-1), jnp.sum(mine | truth, axis=-1)  # [N, O]
  counted = (arrays.valid & ~acquired)[:, None] & (union > 0)
  iou = jnp.where(counted, inter / jnp.maximum(union, 1), 0.0)
  views = jnp.sum(counted, axis=0)
  return jnp.where(views > 0, jnp.sum(iou, axis=0) / jnp.maximum(views, 1),
                   jnp.nan).astype(jnp.float32)


def episode_metrics(arrays, result: EpisodeResult, **options) -> ReconstructionMetrics:
  """Chamfer (mm), IoU and coverage of an episode's final reconstruction.

  Args:
    arrays: the scene's :class:`~matisse_jax.sim.SceneArrays`.
    result: an unbatched :class:`EpisodeResult` of that scene.
    **options: ``max_points``, ``chunk`` and ``masks`` of
      :func:`~matisse_jax.sim.reconstruction_metrics`.

  Returns:
    A :class:`~matisse_jax.sim.ReconstructionMetrics` of [O] arrays.
  """
  _checks.check_type("result", result, EpisodeResult)
  return reconstruction_metrics(arrays, result.occupancy, result.acquired, **options)


def frames_metrics(arrays: SceneArrays, frames, *, carves=None,
                   max_points: int = DEFAULT_MAX_POINTS):
  """Object-mean metrics of the reconstruction carved by a set of views (jit-able).

  Args:
    arrays: the scene's :class:`~matisse_jax.sim.SceneArrays`.
    frames: [K] int32 candidate indices; -1 entries are ignored.
    carves: optional [K, O] bool, which objects each frame carves (default:
      all; an episode's frozen objects are not carved any more).
    max_points: static bound on reconstruction points per object.

  Returns:
    ``(chamfer_mm, iou, coverage)``, [] float32 each, means over the real
    (not padded) objects.
  """
  return _object_means(arrays, frames, carves, max_points, masks=False)


def _object_means(arrays: SceneArrays, frames, carves, max_points: int, *, masks: bool,
                  truth=None):
  """(chamfer_mm, iou, coverage[, mask_iou]) object means of the reconstruction of ``frames``.

  The mask IoU (``masks``; ``truth`` the true silhouettes, or None to render them) is the
  mean over the real objects with a held-out view.
  """
  if carves is None:
    carves = jnp.ones((frames.shape[0], arrays.num_objects), bool)

  def body(carved, frame_carves):
    frame, mask = frame_carves
    new = carve(carved, arrays.free_bits[jnp.maximum(frame, 0)])
    return jnp.where((frame >= 0) & mask[:, None], new, carved), None

  carved, _ = jax.lax.scan(body, initial_reconstruction(arrays), (frames, carves))
  acquired = jnp.zeros(arrays.num_candidates, bool).at[jnp.maximum(frames, 0)].max(frames >= 0)
  metrics = reconstruction_metrics_unchecked(arrays, carved, acquired, max_points, DEFAULT_CHUNK,
                                             masks, truth)
  real = arrays.real_objects  # padded objects (NaN metrics) do not count
  count = jnp.maximum(jnp.sum(real), 1)
  means = tuple(jnp.sum(jnp.where(real, m, 0.0)) / count
                for m in (metrics.chamfer_mm, metrics.iou, metrics.coverage))
  if not masks:
    return means
  return means + (jnp.nanmean(jnp.where(real, metrics.mask_iou, jnp.nan)),)


@functools.partial(jax.jit, static_argnames=("max_points", "masks"))
def _metrics_per_view(arrays: SceneArrays, views, updated, max_points: int, masks: bool):
  budget = views.shape[0]
  steps = jnp.arange(budget)
  # Row t holds the first t + 1 views (the rest -1).
  prefixes = jnp.where(steps[None, :] <= steps[:, None], views[None, :], -1)
  # The true silhouettes are the same after every view: rendered once, not per prefix.
  truth = _true_silhouettes(arrays) if masks else None
  values = jax.lax.map(lambda f: _object_means(arrays, f, updated, max_points, masks=masks,
                                               truth=truth), prefixes)
  taken = views >= 0
  return prefixes, tuple(jnp.where(taken, v, jnp.nan) for v in values)


def metrics_per_view(arrays: SceneArrays, views, *, updated=None,
                     max_points: int = DEFAULT_MAX_POINTS,
                     masks: bool = True) -> dict[str, jax.Array]:
  """The object-mean metrics after each acquired view of an episode (jit-compiled).

  Args:
    arrays: the scene's :class:`~matisse_jax.sim.SceneArrays`.
    views: [B] int acquired candidates in order, -1 after the episode stopped
      (:attr:`~matisse_jax.episode.EpisodeResult.views`).
    updated: optional [B, O] bool, the objects each view carved
      (:attr:`~matisse_jax.episode.EpisodeResult.updated`: frozen objects
      are not carved); default all.
    max_points: static bound on reconstruction points per object.
    masks: static; False leaves out the mask IoU (it renders every held-out
      candidate at every view).

  Returns:
    ``{"chamfer_mm", "iou", "coverage", "mask_iou"}`` -> [B] float32: entry ``t`` is the
    metric of the reconstruction carved by ``views[:t + 1]``, NaN where
    ``views[t] == -1``.
  """
  views = jnp.asarray(views)
  _checks.check_integer("views", views)
  _checks.check_shape("views", views, (None,))
  if updated is None:
    updated = jnp.ones((views.shape[0], arrays.num_objects), bool)
  updated = jnp.asarray(updated)
  _checks.check_bool("updated", updated)
  _checks.check_shape("updated", updated, (views.shape[0], arrays.num_objects))
  max_points = _checks.check_static_int("max_points", max_points, minimum=1)
  _checks.check_type("masks", masks, bool)
  _, values = _metrics_per_view(arrays, views.astype(jnp.int32), updated, max_points, masks)
  return dict(zip(METRIC_NAMES, values))
