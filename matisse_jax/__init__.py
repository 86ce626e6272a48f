"""matisse_jax: evidence-space active 3D reconstruction planning in JAX.

The core: pure functions over immutable pytrees (Matisse's planning core):
evidence memory, evidential uncertainty and information gain, token
visibility, exploration, greedy selection, the receding-horizon search,
termination, the public planning step (:class:`PlannerState`,
:func:`observe`, :func:`select_view`, the :data:`PLANNERS` registry), whole
episodes over precomputed observations and continuous view refinement.
Importing it loads jax, numpy and chex only.

Layers on top (each imports only the ones below it):

* :mod:`matisse_jax.sim`: meshes, rendering, the geometric stand-in
  generator, precompute, metrics, keyframes, sweeps, export;
* :mod:`matisse_jax.app`: the ``matisse`` CLI, demo, evaluation, plots and
  file output;
* ``bridges``: torch generators (SAM 3D's sparse-structure stage) through
  DLPack.
"""

from matisse_jax import deprecation
from matisse_jax.camera import Camera
from matisse_jax.camera import look_at
from matisse_jax.camera import make_camera
from matisse_jax.camera import pinhole_intrinsics
from matisse_jax.camera import project
from matisse_jax.candidates import cameras_looking_at
from matisse_jax.candidates import cube_grid_positions
from matisse_jax.candidates import spherical_cap_positions
from matisse_jax.candidates import valid_positions
from matisse_jax.config import PlannerConfig
from matisse_jax.config import planner_config
from matisse_jax.episode import EpisodeResult
from matisse_jax.episode import run_episode
from matisse_jax.grouping import GroupedEpisodeResult
from matisse_jax.grouping import group_center
from matisse_jax.grouping import group_deadlines
from matisse_jax.grouping import group_objects
from matisse_jax.grouping import group_view
from matisse_jax.grouping import next_group
from matisse_jax.grouping import run_grouped_episode
from matisse_jax.memory import EvidenceMemory
from matisse_jax.memory import accumulated_evidence
from matisse_jax.memory import fuse_features
from matisse_jax.memory import memory_init
from matisse_jax.memory import memory_update
from matisse_jax.memory import memory_vote
from matisse_jax.memory import posterior
from matisse_jax.memory import total_evidence
from matisse_jax.occupancy import carve
from matisse_jax.occupancy import pack_cells
from matisse_jax.occupancy import token_occupancy
from matisse_jax.occupancy import unpack_cells
from matisse_jax.planning import PLANNERS
from matisse_jax.planning import Planner
from matisse_jax.planning import as_planner
from matisse_jax.planning import PlannerState
from matisse_jax.planning import PlanningScene
from matisse_jax.planning import ViewChoice
from matisse_jax.planning import candidate_gains
from matisse_jax.planning import candidate_scores
from matisse_jax.planning import exploration
from matisse_jax.planning import init_state
from matisse_jax.planning import observe
from matisse_jax.planning import observe_views
from matisse_jax.planning import observed_tokens
from matisse_jax.planning import seen_objects
from matisse_jax.planning import register_planner
from matisse_jax.planning import select_view
from matisse_jax.planning import update_active
from matisse_jax.action_spaces import ActionSpace
from matisse_jax.action_spaces import action_space
from matisse_jax.action_spaces import box_action_space
from matisse_jax.action_spaces import sphere_action_space
from matisse_jax.refine import Refinement
from matisse_jax.refine import refine_view
from matisse_jax.refine import surrogate_gain
from matisse_jax.scoring import exploration_factor
from matisse_jax.scoring import greedy_select
from matisse_jax.scoring import pose_distance
from matisse_jax.scoring import scene_gains
from matisse_jax.scoring import scene_information_gain
from matisse_jax.scene_arrays import SceneArrays
from matisse_jax.search import SearchResult
from matisse_jax.search import receding_horizon
from matisse_jax.termination import is_stable
from matisse_jax.termination import occupancy_change
from matisse_jax.uncertainty import evidential_uncertainty
from matisse_jax.uncertainty import token_information_gain
from matisse_jax.uncertainty import view_information_gain
from matisse_jax.visibility import exposed_tokens
from matisse_jax.visibility import visible_tokens
from matisse_jax.visibility import visible_tokens_batched

__version__ = "0.2.0"

# Names that moved out of the core in 0.2 (they need the simulator): still
# importable from here for one release, with a DeprecationWarning, loaded
# only on first use so that `import matisse_jax` stays light.
_MOVED = {
    "KeyframeCurve": "matisse_jax.sim.keyframes",
    "PlateauFit": "matisse_jax.sim.keyframes",
    "fit_plateau": "matisse_jax.sim.keyframes",
    "greedy_keyframes": "matisse_jax.sim.keyframes",
    "sequential_keyframes": "matisse_jax.sim.keyframes",
    "episode_metrics": "matisse_jax.sim.metrics",
}


__getattr__ = deprecation.moved_names("matisse_jax", _MOVED)


__all__ = (
    "ActionSpace",
    "Camera",
    "EpisodeResult",
    "EvidenceMemory",
    "GroupedEpisodeResult",
    "PLANNERS",
    "Planner",
    "PlannerConfig",
    "PlannerState",
    "PlanningScene",
    "Refinement",
    "SceneArrays",
    "SearchResult",
    "ViewChoice",
    "accumulated_evidence",
    "action_space",
    "as_planner",
    "box_action_space",
    "cameras_looking_at",
    "candidate_gains",
    "candidate_scores",
    "carve",
    "cube_grid_positions",
    "evidential_uncertainty",
    "exploration",
    "exploration_factor",
    "exposed_tokens",
    "fuse_features",
    "greedy_select",
    "group_center",
    "group_deadlines",
    "group_objects",
    "group_view",
    "init_state",
    "is_stable",
    "look_at",
    "make_camera",
    "memory_init",
    "memory_update",
    "memory_vote",
    "next_group",
    "observe",
    "observe_views",
    "observed_tokens",
    "occupancy_change",
    "pack_cells",
    "pinhole_intrinsics",
    "planner_config",
    "pose_distance",
    "posterior",
    "project",
    "receding_horizon",
    "refine_view",
    "register_planner",
    "run_episode",
    "run_grouped_episode",
    "scene_gains",
    "scene_information_gain",
    "seen_objects",
    "select_view",
    "sphere_action_space",
    "spherical_cap_positions",
    "surrogate_gain",
    "token_information_gain",
    "token_occupancy",
    "total_evidence",
    "unpack_cells",
    "update_active",
    "valid_positions",
    "view_information_gain",
    "visible_tokens",
    "visible_tokens_batched",
)
