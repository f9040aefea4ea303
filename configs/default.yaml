# The default training run: rsl-rl-lib PPO on the CPU backend (mujoco.batch), flat ground,
# joint-space actions; the fastest combination on the project's 2-core CPU (see the README).
# Every key of hantr_rl.training.config.TrainConfig may appear here; keys left out keep the
# dataclass defaults, and the run directory's config.yaml holds the resolved whole.
name: hantr
algorithm: rsl_rl
backend: cpu
num_envs: 128
iterations: 1000
policy:
  # 0.5 of the joint action scale (0.35 rad) is already +-0.18 rad of servo jitter at start.
  init_noise_std: 0.5
env:
  # The actor observes only what hantr-deploy can read on the robot: joint ticks and regulating
  # errors from the bus, the previous action, the command and the gait clock. deploy/ has no IMU
  # driver yet, so a policy that observes gyro/gravity could not be run by hantr-deploy.
  use_imu: false
  reward:
    scales:
      # With the task's defaults (action_rate -0.5, termination -20) the exploring policy's
      # per-step penalties (~ -0.25) outweigh a fall (-0.4 once): PPO learned to fall at once
      # (mean episode length 300 -> 17 control steps within 100 iterations, measured). A fall
      # must cost more than the penalties it saves; action_rate is legged_gym's weight.
      action_rate: -0.01
      termination: -200.0
