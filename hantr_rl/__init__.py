"""hantr-rl: kinematics, simulation, training and deployment of gaits for the HAntR hexapod.

Importing the package imports neither jax nor mujoco, so the robot's runtime can use
:mod:`hantr_rl.spec` and :mod:`hantr_rl.kinematics_np` with numpy alone. The JAX kinematics live
in :mod:`hantr_rl.kinematics`.
"""

__version__ = "0.1.0"
