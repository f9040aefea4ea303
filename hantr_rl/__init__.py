"""hantr-rl's robot-safe core: the HAntR hexapod's spec, kinematics, gait and sim-to-real contract.

The spec, the kinematics and the gait with their numpy twins, the contract, strike detection and
metrics, for the robot and the simulator alike (the project is kinematics, simulation, training
and deployment of gaits for the HAntR hexapod). Importing the package imports neither jax nor
mujoco, so the robot's runtime can use :mod:`hantr_rl.spec` and :mod:`hantr_rl.kinematics_np`
with numpy alone. The JAX kinematics live in :mod:`hantr_rl.kinematics`. No module here imports
the simulator (``envs``), the runtime (``deploy``) or the training code (``training``), which
sit above it.
"""

__version__ = "0.1.0"
