"""matisse_jax: evidence-space active 3D reconstruction planning in JAX."""
