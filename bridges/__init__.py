"""bridges: the torch side of matisse_jax.

DLPack exchange between torch and JAX (:func:`to_jax`, :func:`to_torch`),
the sparse-structure generator protocol, Stream3D's mass-relative evidence
from cross-attention (in torch, and re-exported, the JAX twin of the core's
:mod:`matisse_jax.attention_evidence`), a forward-hook adapter for SAM 3D
Objects' flow model and ``SAM3DGenerator`` around Meta's own SS-stage
classes, a small reference torch generator, and the planning
loop that runs a torch generator step by step with planning in JAX.

This package imports torch; ``matisse_jax`` never does. See
``bridges/README.md`` for what was and was not run.
"""

from bridges.dlpack import BridgeCopyError
from bridges.dlpack import BridgeCopyWarning
from bridges.dlpack import TransferReport
from bridges.dlpack import TransferStats
from bridges.dlpack import reset_transfer_stats
from bridges.dlpack import to_jax
from bridges.dlpack import to_torch
from bridges.dlpack import transfer_stats
from bridges.episodes import DEFAULT_BATCH
from bridges.episodes import EncodingCache
from bridges.episodes import Episode
from bridges.episodes import EpisodeRecord
from bridges.episodes import GeneratorOutputError
from bridges.episodes import play_episodes
from bridges.evidence import evidence_from_statistics
from bridges.evidence import mass_relative_evidence
from bridges.evidence import patch_attention_statistics
from bridges.planner import PlanResult
from bridges.planner import PlanStep
from bridges.planner import plan_with_generator
from bridges.planner import pool_occupancy
from bridges.planner import world_token_centers
from bridges.learned import LearnedGenerator
from bridges.learned import load_generator
from bridges.protocol import BatchOutput
from bridges.protocol import CachingGenerator
from bridges.protocol import GeneratorOutput
from bridges.protocol import RenderedView
from bridges.protocol import SparseStructureGenerator
from bridges.protocol import ViewBatch
from bridges.protocol import check_generator_output
from bridges.reference import ReferenceGenerator
from bridges.sam3d import AttentionEvidence
from bridges.sam3d import CrossAttentionRecorder
from bridges.sam3d import attention_evidence
from bridges.sam3d import cross_attention_logits
from bridges.sam3d import find_cross_attention
from bridges.sam3d import fixed_noise
from bridges.sam3d_generator import ConditionLayout
from bridges.sam3d_generator import SAM3DGenerator
from bridges.sam3d_generator import condition_layout
from bridges.sam3d_generator import load_checkpoint_dir
from matisse_jax.attention_evidence import evidence_from_statistics_jax
from matisse_jax.attention_evidence import mass_relative_evidence_jax
from matisse_jax.attention_evidence import patch_attention_statistics_jax

__all__ = (
    "AttentionEvidence",
    "BatchOutput",
    "BridgeCopyError",
    "BridgeCopyWarning",
    "CachingGenerator",
    "ConditionLayout",
    "CrossAttentionRecorder",
    "DEFAULT_BATCH",
    "EncodingCache",
    "Episode",
    "EpisodeRecord",
    "GeneratorOutput",
    "GeneratorOutputError",
    "LearnedGenerator",
    "PlanResult",
    "PlanStep",
    "ReferenceGenerator",
    "RenderedView",
    "SAM3DGenerator",
    "SparseStructureGenerator",
    "TransferReport",
    "TransferStats",
    "ViewBatch",
    "attention_evidence",
    "check_generator_output",
    "condition_layout",
    "cross_attention_logits",
    "evidence_from_statistics",
    "evidence_from_statistics_jax",
    "find_cross_attention",
    "fixed_noise",
    "load_checkpoint_dir",
    "load_generator",
    "mass_relative_evidence",
    "mass_relative_evidence_jax",
    "patch_attention_statistics",
    "patch_attention_statistics_jax",
    "plan_with_generator",
    "play_episodes",
    "pool_occupancy",
    "reset_transfer_stats",
    "to_jax",
    "to_torch",
    "transfer_stats",
    "world_token_centers",
)
