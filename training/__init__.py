"""Training HAntR locomotion policies: rsl-rl-lib PPO on the CPU backend, Brax PPO on MJX.

:mod:`training.config` holds the typed configuration tree, :mod:`training.rundir` the run
directory and its checkpoints, :mod:`training.progress` the progress reporting,
:mod:`training.rsl` and :mod:`training.brax_ppo` the two algorithms, :mod:`training.run` a run's
steps, :mod:`training.export` the deployable bundle, :mod:`training.evaluate` the evaluation of a
run. :mod:`training.sysid` fits the simulator's servos to the robot's logs, for training on
them. ``python train.py`` is the entry point.

This package sits above the simulator (:mod:`envs`) and imports torch, jax and mujoco; the
robot-safe core :mod:`hantr_rl` and the runtime :mod:`deploy` never import it.
"""
