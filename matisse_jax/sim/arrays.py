"""The simulator's name for the core :class:`~matisse_jax.scene_arrays.SceneArrays`.

The type and its helpers live in the core (:mod:`matisse_jax.scene_arrays`) so that
the planner can use them without importing the simulator.
"""

from matisse_jax.scene_arrays import SceneArrays  # noqa: F401
from matisse_jax.scene_arrays import carve_view  # noqa: F401
from matisse_jax.scene_arrays import cell_centers  # noqa: F401
from matisse_jax.scene_arrays import initial_reconstruction  # noqa: F401
from matisse_jax.scene_arrays import reconstruction_tokens  # noqa: F401
