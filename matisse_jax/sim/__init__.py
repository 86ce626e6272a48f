"""The embedded geometric stand-in for the generator (docs/stand-in.md).

Scenes of real meshes (one object, a tabletop, a room), exact depth
observations by ray casting, and, per candidate view, the geometric
evidence, the space-carving free-space mask and the observed true surface,
precomputed once per scene so that a whole episode runs inside one ``jit``
call. Also the reconstruction metrics (Chamfer distance, IoU, coverage).

What is a stand-in: the "generator" reconstruction is space carving of the
acquired depth images (never-seen cells stay occupied), and the evidence is
the cosine-weighted solid angle under which a view sees each token's
surface, not a generator's cross-attention.

Batched sweeps (:mod:`matisse_jax.sim.sweep`) and their orbax checkpoints
(:mod:`matisse_jax.sim.checkpoint`) build on this package but are not
imported by it (``import matisse_jax.sim`` does not load orbax): import them
by name.
"""

from matisse_jax.scene_arrays import SceneArrays
from matisse_jax.sim.batch import pad_objects
from matisse_jax.sim.batch import scene_at
from matisse_jax.sim.batch import stack_scenes
from matisse_jax.scene_arrays import carve_view
from matisse_jax.scene_arrays import cell_centers
from matisse_jax.scene_arrays import initial_reconstruction
from matisse_jax.scene_arrays import reconstruction_tokens
from matisse_jax.sim.carving import carve
from matisse_jax.sim.carving import pack_cells
from matisse_jax.sim.carving import token_occupancy
from matisse_jax.sim.carving import unpack_cells
from matisse_jax.sim.export import scene_glb
from matisse_jax.sim.generator_views import GeneratorView
from matisse_jax.sim.generator_views import generator_view
from matisse_jax.sim.generator_views import view_renderer
from matisse_jax.sim.keyframes import KeyframeCurve
from matisse_jax.sim.keyframes import PlateauFit
from matisse_jax.sim.keyframes import fit_plateau
from matisse_jax.sim.keyframes import greedy_keyframes
from matisse_jax.sim.keyframes import sequential_keyframes
from matisse_jax.sim.live import RefinedEpisode
from matisse_jax.sim.live import ViewObservation
from matisse_jax.sim.live import observe
from matisse_jax.sim.live import render_observation
from matisse_jax.sim.live import run_refined_episode
from matisse_jax.sim.metrics import ReconstructionMetrics
from matisse_jax.sim.metrics import chamfer_distance
from matisse_jax.sim.metrics import episode_metrics
from matisse_jax.sim.metrics import occupancy_iou
from matisse_jax.sim.metrics import reconstruction_metrics
from matisse_jax.sim.metrics import surface_cells
from matisse_jax.sim.metrics import surface_coverage
from matisse_jax.sim.precompute import precompute
from matisse_jax.sim.precompute import surface_samples
from matisse_jax.sim.render import NO_HIT
from matisse_jax.sim.render import NOT_CAST
from matisse_jax.sim.render import Observation
from matisse_jax.sim.scene import SETTINGS
from matisse_jax.sim.scene import SINGLE_OBJECT_DEV_SET
from matisse_jax.sim.scene import TABLETOP_DEV_SPECS
from matisse_jax.sim.scene import YCB_V_OBJECTS
from matisse_jax.sim.scene import Scene
from matisse_jax.sim.scene import object_scene
from matisse_jax.sim.scene import room_scene
from matisse_jax.sim.scene import tabletop_dev_scenes
from matisse_jax.sim.scene import tabletop_scene
from matisse_jax.sim.trajectory import spiral_positions
from matisse_jax.sim.trajectory import trajectory_scene
from matisse_jax.sim.voxelize import VoxelizedObject
from matisse_jax.sim.voxelize import clean_mesh
from matisse_jax.sim.voxelize import load_mesh
from matisse_jax.sim.voxelize import voxelize

__all__ = (
    "KeyframeCurve",
    "NOT_CAST",
    "NO_HIT",
    "Observation",
    "PlateauFit",
    "ReconstructionMetrics",
    "RefinedEpisode",
    "SETTINGS",
    "SINGLE_OBJECT_DEV_SET",
    "Scene",
    "SceneArrays",
    "TABLETOP_DEV_SPECS",
    "ViewObservation",
    "VoxelizedObject",
    "YCB_V_OBJECTS",
    "carve",
    "carve_view",
    "cell_centers",
    "chamfer_distance",
    "clean_mesh",
    "episode_metrics",
    "fit_plateau",
    "greedy_keyframes",
    "initial_reconstruction",
    "load_mesh",
    "object_scene",
    "observe",
    "occupancy_iou",
    "pack_cells",
    "pad_objects",
    "precompute",
    "reconstruction_metrics",
    "reconstruction_tokens",
    "render_observation",
    "room_scene",
    "run_refined_episode",
    "scene_at",
    "scene_glb",
    "sequential_keyframes",
    "spiral_positions",
    "stack_scenes",
    "surface_cells",
    "surface_coverage",
    "surface_samples",
    "tabletop_dev_scenes",
    "tabletop_scene",
    "token_occupancy",
    "trajectory_scene",
    "unpack_cells",
    "voxelize",
)
