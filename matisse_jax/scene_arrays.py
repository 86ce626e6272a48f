"""SceneArrays: a scene's precomputed candidate observations, as one pytree.

Produced once per scene by :func:`matisse_jax.sim.precompute`; afterwards a
whole episode (planning, observing, carving, metrics) can run inside one
``jit`` call, and scenes with equal static sizes can be stacked and vmapped.

What a planner may read at step t: the candidate set (``positions``,
``cameras``, ``valid``), the canonical cubes (``token_centers``,
``token_size``, ``cube_origin``, ``cell_size``), and the rows ``[c]`` of
``evidence`` and ``free_bits`` of the views acquired so far. The remaining
fields are ground truth, for metrics and the Oracle baseline only:
``true_occupancy``, ``samples`` and ``observed``.

Padded objects: :func:`matisse_jax.sim.batch.stack_scenes` pads scenes with
fewer objects so that they stack; ``object_mask`` marks the real ones (None
means all are real). A padded object has no evidence, carves nothing, starts
with an empty reconstruction (so it occludes nothing), is inactive from the
start and gets NaN metrics.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from matisse_jax import _checks
from matisse_jax.planning import PlanningScene
from matisse_jax import occupancy


@functools.partial(jax.tree_util.register_dataclass)
@dataclasses.dataclass(frozen=True, kw_only=True)
class SceneArrays(PlanningScene):
  """Precomputed candidate observations of one scene (a pytree of jnp arrays).

  A :class:`~matisse_jax.PlanningScene` (every field a planner reads, with the
  same names) plus the observations and the ground truth; every function that
  takes a planning scene takes it. N candidates, O objects, Q = T^3 tokens per
  object, G^3 cells per object, S true surface samples per object. The fields
  beyond the planning scene's are keyword-only.

  Attributes:
    positions, cameras, token_centers, token_size, target, metric,
      grid_size, token_grid, object_mask, occluder_boxes: as in
      :class:`~matisse_jax.PlanningScene` (``object_mask`` None when every
      object is real, what :func:`~matisse_jax.sim.precompute` returns;
      ``occluder_boxes`` the scene's static boxes, K may be 0).
    valid: [N] bool, candidates clear of all geometry.
    evidence: [N, O, Q] float32 geometric evidence ``M_c[q]`` of each
      candidate view (0 for invalid candidates).
    free_bits: [N, O, G^3 / 8] uint8 packed cells each view proves empty
      (:func:`~matisse_jax.occupancy.pack_cells`; 0 for invalid ones).
    cube_origin: [O, 3] float32 minimum corner of each canonical cube.
    cell_size: [O] float32 cell edge length of the G^3 grid.
    samples: [O, S, 3] float32 seeded true surface samples (ground truth).
    observed: [N, O, S] bool, samples within one cell of a point the view
      observes on that object (ground truth; Oracle and coverage).
    true_occupancy: [O, G^3] bool true voxelization (metrics only).
    object_centers: [O, 3] float32 centres of the canonical cubes.
    ell: [] float32 the setting's paper length scale (metres or radians), a
      default for ``PlannerConfig.ell`` (``app.evaluation.scene_config``); the
      planner itself reads ``config.ell`` only.
  """

  evidence: jax.Array  # [N, O, Q]
  free_bits: jax.Array  # [N, O, G^3 / 8]
  cube_origin: jax.Array  # [O, 3]
  cell_size: jax.Array  # [O]
  samples: jax.Array  # [O, S, 3]
  observed: jax.Array  # [N, O, S]
  true_occupancy: jax.Array  # [O, G^3]
  object_centers: jax.Array  # [O, 3]
  ell: jax.Array  # []

  @property
  def planning_scene(self) -> PlanningScene:
    """The planning scene's fields alone, as a :class:`~matisse_jax.PlanningScene` (the
    arrays are shared, not copied): what a program that must not see the ground truth
    takes."""
    return PlanningScene(**{field.name: getattr(self, field.name)
                            for field in dataclasses.fields(PlanningScene)})

  @property
  def num_samples(self) -> int:
    return self.samples.shape[1]

  @property
  def nbytes(self) -> int:
    """Total bytes of all array leaves."""
    return int(sum(np.asarray(leaf).nbytes for leaf in jax.tree_util.tree_leaves(self)))

  def field_nbytes(self) -> dict[str, int]:
    """Bytes of each field (the cameras' two arrays counted together)."""
    sizes = {}
    for field in dataclasses.fields(self):
      if field.metadata.get("static"):
        continue
      leaves = jax.tree_util.tree_leaves(getattr(self, field.name))
      sizes[field.name] = int(sum(np.asarray(leaf).nbytes for leaf in leaves))
    return sizes


def initial_reconstruction(arrays: SceneArrays) -> jax.Array:
  """[O, G^3] bool: before any view, every cell is occupied (nothing seen).

  Padded objects (``arrays.object_mask``) start empty, so they occlude nothing.
  """
  return jnp.broadcast_to(arrays.real_objects[:, None], (arrays.num_objects, arrays.num_cells))


def carve_view(carved, arrays: SceneArrays, view) -> jax.Array:
  """Carves the cells that candidate ``view`` proves empty (jit-able).

  Args:
    carved: [O, G^3] bool current reconstruction.
    arrays: the scene's :class:`SceneArrays`.
    view: scalar int candidate index (may be traced).

  Returns:
    [O, G^3] bool, ``carved & ~free[view]``.
  """
  view = jnp.asarray(view)
  _checks.check_integer("view", view)
  if view.ndim != 0:
    raise ValueError(f"view must be a scalar index, got shape {view.shape}")
  return occupancy.carve(carved, arrays.free_bits[view])


def reconstruction_tokens(carved, arrays: SceneArrays) -> jax.Array:
  """[O, Q] bool token occupancy of a reconstruction (16^3 max-pool of the cells)."""
  return occupancy.token_occupancy(carved, grid_size=arrays.grid_size,
                                 token_grid=arrays.token_grid)


def cell_centers(arrays: SceneArrays) -> jax.Array:
  """[O, G^3, 3] float32 world centres of every object's cells (C order of [x, y, z])."""
  steps = jnp.arange(arrays.grid_size, dtype=jnp.float32) + 0.5
  grid = jnp.stack(jnp.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3)
  return arrays.cube_origin[:, None, :] + grid[None] * arrays.cell_size[:, None, None]
