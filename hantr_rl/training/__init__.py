"""Training HAntR locomotion policies: rsl-rl-lib PPO on the CPU backend, Brax PPO on MJX.

:mod:`hantr_rl.training.config` holds the typed configuration tree, :mod:`hantr_rl.training.run`
the run directory, checkpoints and progress reporting, :mod:`hantr_rl.training.rsl` and
:mod:`hantr_rl.training.brax_ppo` the two algorithms. ``python train.py`` is the entry point.

This package imports torch, jax and mujoco; :mod:`hantr_rl` itself never imports it.
"""
