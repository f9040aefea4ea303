# The default training run: `python train.py` reads this file. It only names the run and the
# algorithm/backend pair; every other value is the default of
# training.config.TrainConfig (see `training_task()` for the task), so
# `TrainConfig()` in Python and `python train.py` train the same thing. The run directory's
# config.yaml holds the resolved whole.
#
# rsl-rl-lib PPO on the CPU backend (mujoco.batch) is the fastest combination on the project's
# 2-core CPU (see the README's table); Brax PPO on MJX is configs/brax_mjx.yaml.
name: hantr
algorithm: rsl_rl
backend: cpu
