"""The training configuration: one typed tree for the run, the algorithm and the task.

``TrainConfig`` composes the run settings (algorithm, backend, sizes, seed, where runs go), the
policy network, the hyperparameters of both PPO implementations and the task's
:class:`envs.locomotion.LocomotionConfig` under ``env``. YAML files and ``key=value`` overrides
are merged into it with :func:`hantr_rl.config.from_dict` / :func:`hantr_rl.config.override`,
so an unknown key or a value of the wrong type is an error that lists what is valid:

    cfg = load_config("configs/rough.yaml", ["num_envs=128", "env.command.max_speed=0.2"])

Two combinations are supported: ``algorithm=rsl_rl`` on ``backend=cpu`` (rsl-rl-lib's
``OnPolicyRunner`` over :class:`envs.batch_env.BatchLocomotion`) and ``algorithm=brax`` on
``backend=mjx`` (``brax.training.agents.ppo.train`` over :class:`envs.mjx_env.MjxLocomotion`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from envs.locomotion import LocomotionConfig
from hantr_rl.config import ConfigError, from_dict, override, parse_overrides
from hantr_rl.gait import GaitParams
from training.strikes import StrikeFitConfig

ALGORITHM_BACKENDS = {"rsl_rl": "cpu", "brax": "mjx"}
"""The backend each algorithm runs on."""

ACTIVATIONS = ("elu", "tanh", "relu")
"""Hidden-layer activations both implementations (and the exported bundle) share."""


@dataclass(frozen=True)
class PolicyConfig:
    """Actor and critic networks (MLPs); the actor's output is the action mean."""

    actor_hidden: tuple[int, ...] = (128, 128, 128)
    """Hidden layer widths of the actor."""
    critic_hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths of the critic (it sees the privileged observation)."""
    activation: Literal["elu", "tanh", "relu"] = "elu"
    obs_normalization: bool = True
    """Normalise observations with running statistics (folded into the exported bundle)."""
    init_noise_std: float = 0.3
    """Initial standard deviation of the Gaussian action noise [action units]: 0.3 of the
    foottip action scale (0.05 m) is 1.5 cm of foot jitter around the gait at the start (0.1 rad
    of servo jitter for joint actions)."""

    def __post_init__(self) -> None:
        """Validate on the host."""
        for name in ("actor_hidden", "critic_hidden"):
            widths = getattr(self, name)
            if not widths or any(w < 1 for w in widths):
                raise ValueError(f"policy.{name} must be a non-empty list of positive widths")
        if not self.init_noise_std > 0:
            raise ValueError(f"policy.init_noise_std must be positive, got {self.init_noise_std}")


@dataclass(frozen=True)
class RslRlConfig:
    """rsl-rl-lib PPO: rollout length and the ``PPO`` algorithm's arguments."""

    num_steps_per_env: int = 24
    """Control steps each environment contributes to one iteration's rollout."""
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    clip_param: float = 0.2
    gamma: float = 0.99
    lam: float = 0.95
    value_loss_coef: float = 1.0
    entropy_coef: float = 0.005
    learning_rate: float = 1e-3
    max_grad_norm: float = 1.0
    schedule: Literal["adaptive", "fixed"] = "adaptive"
    desired_kl: float = 0.01
    init_at_random_ep_len: bool = True
    """Start the first episodes at random times so that time-outs do not come in lockstep."""

    def __post_init__(self) -> None:
        """Validate on the host."""
        for name in ("num_steps_per_env", "num_learning_epochs", "num_mini_batches"):
            if getattr(self, name) < 1:
                raise ValueError(f"rsl_rl.{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class BraxConfig:
    """Brax PPO (``brax.training.agents.ppo.train``) arguments, in Brax's own names.

    One training iteration is one Brax training step: ``batch_size * num_minibatches`` unrolls
    of ``unroll_length`` steps (``batch_size * num_minibatches`` must be a multiple of
    ``num_envs``), then ``num_updates_per_batch`` passes of ``num_minibatches`` SGD steps.
    """

    unroll_length: int = 20
    batch_size: int = 64
    num_minibatches: int = 4
    num_updates_per_batch: int = 4
    learning_rate: float = 3e-4
    entropy_cost: float = 1e-2
    discounting: float = 0.97
    gae_lambda: float = 0.95
    clipping_epsilon: float = 0.2
    max_grad_norm: float = 1.0
    reward_scaling: float = 1.0
    max_devices_per_host: int = 0
    """Devices Brax's pmap uses (0: every local device)."""
    episode_stats: bool = True
    """Collect the finished training episodes' returns and metrics with a host callback
    (:class:`training.brax_ppo.EpisodeTap`); without it only losses are logged."""

    def __post_init__(self) -> None:
        """Validate on the host."""
        for name in ("unroll_length", "batch_size", "num_minibatches", "num_updates_per_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"brax.{name} must be >= 1, got {getattr(self, name)}")


TRAINING_GAIT = GaitParams(stride=0.04, descent_depth=0.01)
"""The tripod gait under the default residual policy: shorter strides and a shallower segment C
than ``GaitParams()``. With zero residual at 0.3 m/s on flat ground (16 robots, 7 s) it tracks
with a speed error of 0.046 m/s against 0.115 m/s for ``GaitParams()``, whose deeper descents
surge the body at every stride (measured; see docs/training.md)."""


def training_task() -> LocomotionConfig:
    """The task the default run trains on: a residual policy over the tripod gait.

    The action is a foottip offset over :data:`TRAINING_GAIT`'s targets through the IKT
    (``action_mode="residual"``): chosen over joint-space actions by measurement (docs/training.md,
    "Joint-space or residual actions"). The actor observes only what ``hantr-deploy`` can read on
    the robot: joint ticks and regulating errors from the bus, the IMU's gyro and gravity
    direction (``hantr-deploy --imu``, the Xsens MTi-30 driver of :mod:`deploy.imu`), the previous
    action, the command, the clock and the gait's targets. Commands are
    :class:`envs.locomotion.CommandConfig`'s mixture of slow, fast, lateral and turning walking.
    The ground is flat: the one run on the terrain curriculum (``env.terrain=mixed``,
    :mod:`envs.curriculum`) was steadier on the benchmark's steps but less steady and slower on
    flat and rough ground and the slope (docs/training.md).
    """
    return LocomotionConfig(use_imu=True, action_mode="residual", gait=TRAINING_GAIT)


@dataclass(frozen=True)
class TrainConfig:
    """A training run: what to train, with which algorithm, how long, and where it goes."""

    name: str = "hantr"
    """Run name: the run directory is ``<runs_dir>/<name>-<timestamp>``."""
    algorithm: Literal["rsl_rl", "brax"] = "rsl_rl"
    backend: Literal["cpu", "mjx"] = "cpu"
    """Physics backend; each algorithm has one (see :data:`ALGORITHM_BACKENDS`)."""
    num_envs: int = 128
    """Parallel environments."""
    iterations: int = 1000
    """Training iterations (rollout + update)."""
    seed: int = 0
    runs_dir: str = "runs"
    save_interval: int = 100
    """Iterations between checkpoints (the last iteration is always saved)."""
    nthread: int = 0
    """Threads of the CPU backend's batch stepper (0: all CPUs)."""
    torch_threads: int = 1
    """torch intra-op threads of the rsl_rl update (0: torch's default). One is fastest here:
    on 2 cores torch's pool fights MuJoCo's and XLA's (measured: update 0.35 s with 1 thread,
    4 s with 2, 128 environments, shared machine)."""
    export_bundle: bool = True
    """Write the deployable bundle (``bundle/``) into the run directory when training ends."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    rsl_rl: RslRlConfig = field(default_factory=RslRlConfig)
    brax: BraxConfig = field(default_factory=BraxConfig)
    env: LocomotionConfig = field(default_factory=lambda: training_task())
    """The task; by default :func:`training_task`."""
    thresholds: StrikeFitConfig = field(default_factory=StrikeFitConfig)
    """Adaptive strike thresholds fitted after the policy (:mod:`training.strikes`)."""

    def __post_init__(self) -> None:
        """Validate on the host, with messages that say what to fix."""
        want = ALGORITHM_BACKENDS.get(self.algorithm)
        if want is None:
            raise ValueError(
                f"algorithm must be one of {sorted(ALGORITHM_BACKENDS)}, got {self.algorithm!r}"
            )
        if self.backend != want:
            raise ValueError(
                f"algorithm={self.algorithm} runs on backend={want}, got backend={self.backend}; "
                f"supported pairs: {ALGORITHM_BACKENDS}"
            )
        if self.torch_threads < 0 or self.nthread < 0:
            raise ValueError("torch_threads and nthread must be >= 0")
        if self.num_envs < 1 or self.iterations < 1 or self.save_interval < 1:
            raise ValueError("num_envs, iterations and save_interval must be >= 1")
        if not self.name or "/" in self.name:
            raise ValueError(f"name must be a non-empty file name, got {self.name!r}")
        if self.env.action_mode == "joint_absolute":
            raise ValueError(
                "env.action_mode=joint_absolute is for scripted gaits; train with 'joint' or "
                "'foottip'"
            )
        if self.backend == "mjx" and self.env.terrain == "mixed":
            raise ValueError(
                "env.terrain=mixed (the terrain curriculum) runs on backend=cpu; on mjx give "
                "one terrain, e.g. env.terrain=flat"
            )
        if self.algorithm == "brax":
            b = self.brax
            if (b.batch_size * b.num_minibatches) % self.num_envs:
                raise ValueError(
                    f"brax.batch_size * brax.num_minibatches ({b.batch_size * b.num_minibatches})"
                    f" must be a multiple of num_envs ({self.num_envs})"
                )

    @property
    def env_steps_per_iteration(self) -> int:
        """Environment (control) steps one iteration collects."""
        if self.algorithm == "rsl_rl":
            return self.num_envs * self.rsl_rl.num_steps_per_env
        b = self.brax
        return b.batch_size * b.num_minibatches * b.unroll_length


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """The default config, updated from a YAML file, then from ``key=value`` overrides.

    Args:
        path: a YAML mapping with any subset of :class:`TrainConfig`'s keys, or ``None``.
        overrides: ``key=value`` strings with dotted keys, e.g. ``env.terrain=rough``.

    Raises:
        ConfigError: for an unknown key, a wrong type or an invalid combination; the message
            names the key and lists what is valid.
    """
    cfg = TrainConfig()
    if path is not None:
        cfg = from_dict(TrainConfig, read_yaml(path), base=cfg)
    if overrides:
        cfg = override(cfg, parse_overrides(list(overrides)))
    return cfg


def read_yaml(path: str | Path) -> dict[str, Any]:
    """A YAML file's top-level mapping (an empty file is ``{}``)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    data = yaml.safe_load(path.read_text())
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data
