"""Argument checks for code that extends the library (generators, planners, bridges).

The checks the public functions run at their boundary, each raising
``ValueError`` with the argument's name: shapes and dtypes always (they are
static, also under ``jit``), values (finiteness, signs) only on concrete
inputs, so a checked function can still be wrapped in ``jax.jit`` or
``jax.vmap``.
"""

from matisse_jax._checks import check_bool
from matisse_jax._checks import check_choice
from matisse_jax._checks import check_finite
from matisse_jax._checks import check_floating
from matisse_jax._checks import check_integer
from matisse_jax._checks import check_nonnegative
from matisse_jax._checks import check_positive
from matisse_jax._checks import check_rank
from matisse_jax._checks import check_shape
from matisse_jax._checks import check_static_int
from matisse_jax._checks import check_type
from matisse_jax._checks import is_concrete

__all__ = (
    "check_bool",
    "check_choice",
    "check_finite",
    "check_floating",
    "check_integer",
    "check_nonnegative",
    "check_positive",
    "check_rank",
    "check_shape",
    "check_static_int",
    "check_type",
    "is_concrete",
)
