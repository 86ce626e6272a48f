"""Small simulated scenes shared by the test modules, built once per test session.

Ray casting a scene and precomputing its candidates' observations takes
seconds; several modules need the same small scenes, so they take them from
here (each is built on first use and cached for the session). The same
scenes also mean the same array shapes and static sizes, so that a program
compiled for one module is found in JAX's cache by the next.

The scenes are small on purpose: 64x64 (tabletop 64x48) images, a 32^3
occupancy grid with an 8^3 token grid (Q = 512), few surface samples.
Callers must not mutate them (SceneArrays are immutable pytrees; a Scene's
NumPy arrays are read only by convention).
"""

import functools

from matisse_jax.sim import object_scene, precompute, tabletop_scene

GRID = dict(grid_size=32, token_grid=8)
OBJECT_SAMPLES = 256
TABLETOP_SAMPLES = 128
TABLETOP_NAMES = ("025_mug", "011_banana")


def object_case(name="030_fork"):
  """(Scene, SceneArrays) of one YCB object in the single-object setting (27 candidates)."""
  return _object_case(name)


def tabletop_case(names=TABLETOP_NAMES, seed=2):
  """(Scene, SceneArrays) of a tabletop scene with 10 candidates on the cap."""
  return _tabletop_case(tuple(names), seed)


# Cached on normalized positional arguments: object_case() and
# object_case("030_fork") are one scene, not two.
@functools.lru_cache(maxsize=None)
def _object_case(name):
  scene = object_scene(name, width=64, height=64, **GRID)
  return scene, precompute(scene, num_samples=OBJECT_SAMPLES, progress=False)


@functools.lru_cache(maxsize=None)
def _tabletop_case(names, seed):
  scene = tabletop_scene(names, seed=seed, count=10, width=64, height=48, **GRID)
  return scene, precompute(scene, num_samples=TABLETOP_SAMPLES, progress=False)


def without_test_cache(environ) -> dict:
  """A copy of ``environ`` without the test run's compilation cache (for tests of the cache).

  ``tests/conftest.py`` gives the run one persistent compilation cache through the
  environment; a test of the cache itself starts its processes without it.
  """
  names = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "MATISSE_TEST_CACHE_OWNER")
  return {name: value for name, value in environ.items() if name not in names}
