"""matisse_jax: evidence-space active 3D reconstruction planning in JAX.

Pure functions over immutable pytrees (Matisse's planning core): evidence
memory, evidential uncertainty and information gain, token visibility,
exploration, greedy selection, the receding-horizon search, termination,
whole episodes, keyframe selection and continuous view refinement. The
simulator (the geometric stand-in generator) is :mod:`matisse_jax.sim`,
batch sweeps are :mod:`matisse_jax.sweep`, planner evaluation is
:mod:`matisse_jax.evaluation`.
"""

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
from matisse_jax.episode import episode_metrics
from matisse_jax.episode import run_episode
from matisse_jax.keyframes import KeyframeCurve
from matisse_jax.keyframes import PlateauFit
from matisse_jax.keyframes import fit_plateau
from matisse_jax.keyframes import greedy_keyframes
from matisse_jax.keyframes import sequential_keyframes
from matisse_jax.memory import EvidenceMemory
from matisse_jax.memory import accumulated_evidence
from matisse_jax.memory import fuse_features
from matisse_jax.memory import memory_init
from matisse_jax.memory import memory_update
from matisse_jax.memory import memory_vote
from matisse_jax.memory import posterior
from matisse_jax.memory import total_evidence
from matisse_jax.refine import ActionSpace
from matisse_jax.refine import Refinement
from matisse_jax.refine import action_space
from matisse_jax.refine import refine_view
from matisse_jax.refine import surrogate_gain
from matisse_jax.scoring import exploration_factor
from matisse_jax.scoring import greedy_select
from matisse_jax.scoring import pose_distance
from matisse_jax.scoring import scene_gains
from matisse_jax.scoring import scene_information_gain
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

__version__ = "0.1.0"

__all__ = (
    "ActionSpace",
    "Camera",
    "EpisodeResult",
    "EvidenceMemory",
    "KeyframeCurve",
    "PlannerConfig",
    "PlateauFit",
    "Refinement",
    "SearchResult",
    "accumulated_evidence",
    "action_space",
    "cameras_looking_at",
    "cube_grid_positions",
    "episode_metrics",
    "evidential_uncertainty",
    "exploration_factor",
    "exposed_tokens",
    "fit_plateau",
    "fuse_features",
    "greedy_keyframes",
    "greedy_select",
    "is_stable",
    "look_at",
    "make_camera",
    "memory_init",
    "memory_update",
    "memory_vote",
    "occupancy_change",
    "pinhole_intrinsics",
    "planner_config",
    "pose_distance",
    "posterior",
    "project",
    "receding_horizon",
    "refine_view",
    "run_episode",
    "scene_gains",
    "scene_information_gain",
    "sequential_keyframes",
    "spherical_cap_positions",
    "surrogate_gain",
    "token_information_gain",
    "total_evidence",
    "valid_positions",
    "view_information_gain",
    "visible_tokens",
    "visible_tokens_batched",
)
