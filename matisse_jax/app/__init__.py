"""The application layer of matisse_jax: the ``matisse`` command and its file output.

* :mod:`matisse_jax.app.cli`: the ``matisse`` command (``demo``,
  ``evaluate``, ``keyframes``, ``sweep``).
* :mod:`matisse_jax.app.demo`: ``matisse demo``.
* :mod:`matisse_jax.app.evaluation`: planners x scenes x seeds, the work
  behind ``matisse evaluate``.
* :mod:`matisse_jax.app.sweep_command`: ``matisse sweep``.
* :mod:`matisse_jax.app.plots`: the result figures (matplotlib is imported
  only when plotting).
* :mod:`matisse_jax.sim.io`: atomic file output.

The app builds on the core (:mod:`matisse_jax`) and the simulator
(:mod:`matisse_jax.sim`). This package imports nothing on its own: import
the module you need.
"""
