"""The robot-side runtime: Dynamixel Protocol 1.0 bus driver, virtual bus, control loop.

Runs on the robot's ARM computer with numpy and pyserial only: nothing here imports jax, torch,
brax, optax or mujoco.
"""
