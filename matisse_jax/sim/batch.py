"""Batches of scenes: padding objects so that scenes of different sizes stack.

Scenes with equal static sizes (candidates N, tokens Q, cells G^3, samples
S, image size, pose metric) stack directly along a new leading axis, e.g.
the 30 single-object development scenes (N = 27, O = 1). Tabletop scenes
differ in their number of objects O (3 to 6): :func:`pad_objects` appends
padded objects, marked False in ``SceneArrays.object_mask``, that change
nothing an episode computes for the real ones:

* their evidence and free cells are 0 and they observe no sample, so they
  add no memory, carve nothing and never enter the oracle's gain;
* their reconstruction starts empty (:func:`~matisse_jax.sim.initial_reconstruction`),
  so they have no occupied token, put nothing in the shared depth buffer and
  count for nothing in the object-balanced scene gain;
* they are inactive from the start (never frozen, never tested for
  stability), and their metrics are NaN (report the real objects only).

Their geometric fields (token centres, cube, sizes, samples) repeat the
last real object, so that every value stays finite.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from matisse_jax import _checks
from matisse_jax.scene_arrays import SceneArrays

# Fields with the object axis, and the axis it is on.
_OBJECT_AXIS = dict(evidence=1, free_bits=1, observed=1, token_centers=0, token_size=0,
                    cube_origin=0, cell_size=0, samples=0, true_occupancy=0,
                    object_centers=0)
# Fields padded with zeros (no evidence, no free cell, nothing observed or occupied);
# the others repeat the last real object.
_ZERO_PADDED = ("evidence", "free_bits", "observed", "true_occupancy")


def _check_arrays(name, arrays):
  _checks.check_type(name, arrays, SceneArrays)
  if np.ndim(arrays.valid) != 1:
    raise ValueError(f"{name} must be one unbatched scene, got valid of shape "
                     f"{np.shape(arrays.valid)}")


def pad_objects(arrays: SceneArrays, num_objects: int) -> SceneArrays:
  """Pads a scene to ``num_objects`` objects with inactive padded objects.

  Args:
    arrays: one (unbatched) :class:`~matisse_jax.sim.SceneArrays` with O
      objects.
    num_objects: static O' >= O.

  Returns:
    A :class:`~matisse_jax.sim.SceneArrays` with O' objects whose
    ``object_mask`` [O'] is True on the O real ones (an existing mask is
    kept and extended).
  """
  _check_arrays("arrays", arrays)
  if isinstance(num_objects, (bool, np.bool_)) or not isinstance(num_objects, (int, np.integer)):
    raise ValueError(f"num_objects must be a Python int, got {type(num_objects).__name__}")
  extra = int(num_objects) - arrays.num_objects
  if extra < 0:
    raise ValueError(f"num_objects ({num_objects}) must be >= the scene's "
                     f"{arrays.num_objects} objects")
  mask = np.asarray(arrays.real_objects)
  updates = dict(object_mask=jnp.asarray(np.pad(mask, (0, extra))))
  if extra:
    for name, axis in _OBJECT_AXIS.items():
      value = np.asarray(getattr(arrays, name))
      widths = [(0, 0)] * value.ndim
      widths[axis] = (0, extra)
      mode = "constant" if name in _ZERO_PADDED else "edge"
      updates[name] = jnp.asarray(np.pad(value, widths, mode=mode))
  return dataclasses.replace(arrays, **updates)


# A padding box far from every scene: it is never nearer than a token, so it hides nothing.
_FAR_BOX = np.array([[1e6, 1e6, 1e6], [1e6 + 1.0, 1e6 + 1.0, 1e6 + 1.0]], np.float32)


def _pad_boxes(scenes: list[SceneArrays], num_boxes: int | None = None) -> list[SceneArrays]:
  """Gives every scene the same number of static boxes (padded with far boxes).

  ``num_boxes``: the static box count after padding; default the largest
  scene's (scenes without boxes stay without when none has any).
  """
  boxes = [arrays.occluder_boxes for arrays in scenes]
  if all(b is None for b in boxes) and not num_boxes:
    return scenes
  boxes = [np.zeros((0, 2, 3), np.float32) if b is None else np.asarray(b, np.float32)
           for b in boxes]
  largest = max(b.shape[0] for b in boxes)
  most = largest if num_boxes is None else int(num_boxes)
  if most < largest:
    raise ValueError(f"num_boxes ({most}) must be >= the largest scene's {largest} boxes")
  return [dataclasses.replace(arrays, occluder_boxes=jnp.asarray(np.concatenate(
      [b, np.broadcast_to(_FAR_BOX, (most - b.shape[0], 2, 3))])))
          for arrays, b in zip(scenes, boxes)]


def stack_scenes(scenes: Sequence[SceneArrays], *, num_objects: int | None = None,
                 num_boxes: int | None = None) -> SceneArrays:
  """Stacks scenes along a new leading axis, padding their objects to one count.

  Args:
    scenes: S >= 1 unbatched :class:`~matisse_jax.sim.SceneArrays` with
      equal candidate, token, cell and sample counts, image sizes and pose
      metric.
    num_objects: static object count O after padding; default the largest
      scene's.
    num_boxes: static count of occluder boxes after padding (with far boxes
      that hide nothing); default the largest scene's.

  Returns:
    A :class:`~matisse_jax.sim.SceneArrays` whose array leaves have a
    leading [S] axis (``object_mask`` [S, O]); ``vmap`` over it, or take one
    scene with :func:`scene_at`.
  """
  scenes = list(scenes) if not isinstance(scenes, SceneArrays) else None
  if not scenes:
    raise ValueError("scenes must be a non-empty sequence of SceneArrays")
  for i, arrays in enumerate(scenes):
    _check_arrays(f"scenes[{i}]", arrays)
  largest = max(arrays.num_objects for arrays in scenes)
  num_objects = largest if num_objects is None else num_objects
  padded = _pad_boxes([pad_objects(arrays, num_objects) for arrays in scenes], num_boxes)
  first = padded[0]
  reference = jax.tree_util.tree_structure(first)
  for i, arrays in enumerate(padded[1:], start=1):
    for name in ("metric", "grid_size", "token_grid", "num_candidates", "num_samples"):
      if getattr(arrays, name) != getattr(first, name):
        raise ValueError(f"scenes must share {name}: scenes[0] has {getattr(first, name)!r}, "
                         f"scenes[{i}] has {getattr(arrays, name)!r}")
    if jax.tree_util.tree_structure(arrays) != reference:
      raise ValueError(f"scenes[{i}] has another structure than scenes[0] (camera image size?)")
    for a, b in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(arrays)):
      if np.shape(a) != np.shape(b) or np.asarray(a).dtype != np.asarray(b).dtype:
        raise ValueError(f"scenes[{i}] has a field of shape {np.shape(b)} where scenes[0] "
                         f"has {np.shape(a)}")
  return jax.tree_util.tree_map(lambda *leaves: jnp.asarray(np.stack(leaves)), *padded)


def num_scenes(stacked: SceneArrays) -> int:
  """S, the number of scenes of a stacked :class:`~matisse_jax.sim.SceneArrays`."""
  if not isinstance(stacked, SceneArrays) or np.ndim(stacked.valid) != 2:
    raise ValueError("stacked must be a SceneArrays from stack_scenes (valid of shape [S, N])")
  return int(np.shape(stacked.valid)[0])


def scene_at(stacked: SceneArrays, index) -> SceneArrays:
  """Scene ``index`` of a stacked :class:`~matisse_jax.sim.SceneArrays` (jit-able).

  Args:
    stacked: the output of :func:`stack_scenes`.
    index: scalar int (may be traced).

  Returns:
    One unbatched :class:`~matisse_jax.sim.SceneArrays` (padded objects kept).
  """
  return jax.tree_util.tree_map(lambda leaf: leaf[index], stacked)
