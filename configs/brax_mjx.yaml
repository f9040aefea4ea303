# Brax PPO on the MJX backend. Slow on the project's 2-core CPU (see the README's table);
# meant for accelerators, where num_envs in the thousands pays off.
name: hantr-brax
algorithm: brax
backend: mjx
num_envs: 256
brax:
  batch_size: 256
  num_minibatches: 4
  unroll_length: 20
