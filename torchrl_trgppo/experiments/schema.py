"""The training app's configuration schema: one dataclass per group of ``configs/``.

The Hydra app registers these in its ``ConfigStore``
(:func:`~torchrl_trgppo.experiments.cli.register_configs`) and every YAML file under
``configs/`` is a value of one of them, so OmegaConf itself refuses, at composition and with
the setting's full name, a value of the wrong type (``eval.every=1.5``, ``ppo.lr=abc``) and
a key the schema does not have. A key added with Hydra's ``+`` (``+ppo.gama=0.9``), ranges,
and limits that depend on other settings are
:func:`~torchrl_trgppo.experiments.config.validate_config`'s. The YAML files hold the values
and their comments; the defaults here are the ones a file may leave out. Nothing here imports
Hydra.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "ALGO_SCHEMAS",
    "LLM_ALGORITHMS",
    "AlgoConfig",
    "BanditConfig",
    "BanditMapConfig",
    "CollectorConfig",
    "EnvConfig",
    "EvalConfig",
    "KLPenaltyAlgoConfig",
    "LLMConfig",
    "LLMRunConfig",
    "LoggerConfig",
    "PPOAlgoConfig",
    "PPOConfig",
    "ProtocolConfig",
    "TRGPPOAlgoConfig",
    "TrainConfig",
]


@dataclass
class EnvConfig:
    """``configs/env/*.yaml``'s ``env:`` node."""

    name: str = "???"
    id: str = "???"
    kind: str = "???"  # mujoco, classic or atari
    threshold: float | None = None  # the paper's return threshold (None: none)
    obs_norm: bool = True
    reward_norm: bool = True
    # protocol=paper's initial log-std (the authors' run.py:56-58 set one for HalfCheetah)
    paper_log_std_init: float = 0.0


@dataclass
class AlgoConfig:
    """What every ``configs/algo/*.yaml`` has."""

    name: str = "???"
    loss: str = "???"  # trgppo, ppo or kl_penalty
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.0


@dataclass
class PPOAlgoConfig(AlgoConfig):
    """PPO's clipped surrogate (``algo=ppo``, ``ppo_entropy``, ``ppo_wide``)."""


@dataclass
class TRGPPOAlgoConfig(AlgoConfig):
    """TRGPPO (``algo=trgppo``, ``trgppo_isotropic``, ``trgppo_paper``)."""

    delta: Any = "auto"  # a positive number or "auto" (OmegaConf has no float-or-str type)
    method: str = "exact"
    delta_side: str = "upper"
    truncate: bool | None = None
    discrete_variant: str = "text"


@dataclass
class KLPenaltyAlgoConfig(AlgoConfig):
    """PPO's adaptive KL penalty (``algo=ppo_penalty``)."""

    dtarg: float = 0.01
    beta: float = 1.0
    beta_update: str = "iteration"


#: the schema of each ``algo`` file, by the ConfigStore name its defaults list names
ALGO_SCHEMAS = {
    "schema_ppo": PPOAlgoConfig,
    "schema_trgppo": TRGPPOAlgoConfig,
    "schema_kl_penalty": KLPenaltyAlgoConfig,
}


@dataclass
class ProtocolConfig:
    """``configs/protocol/*.yaml``'s ``protocol:`` node."""

    name: str = "modern"
    clip_action: bool = True
    reset_return_at_done: bool = True
    time_limit_terminal: bool = False
    log_std_init: float = 0.0


@dataclass
class CollectorConfig:
    kind: str = "fast"  # fast, torchrl or multisync
    num_envs: int = 1
    num_workers: int = 2


@dataclass
class PPOConfig:
    frames_per_batch: int = 2048
    epochs: int = 10
    minibatch_size: int = 64
    lr: float = 3.0e-4
    anneal_lr: bool = True
    gamma: float = 0.99
    gae_lambda: float = 0.95
    critic_coeff: float = 0.25
    clip_value: bool = True
    normalize_advantage: bool = True
    advantage_normalization: str = "minibatch"
    max_grad_norm: float = 0.5
    hidden: list[int] = field(default_factory=lambda: [64, 64])


@dataclass
class EvalConfig:
    every: int = 1
    episodes: int = 1


@dataclass
class LoggerConfig:
    backend: str = "csv"  # csv, tensorboard, wandb, mlflow or none
    project: str = "torchrl-trgppo"
    wandb_mode: str = "offline"


@dataclass
class TrainConfig:
    """``configs/config.yaml``: the training app's whole configuration."""

    seed: int = 0
    num_seeds: int = 1
    total_frames: int = 1_000_000
    stop_at_frames: int | None = None
    resume: bool = False
    checkpoint_every: int = 102_400
    threads: int = 1
    compile: bool | None = None
    progress: bool = True
    # the summary.json fields on stdout too, before the run's end in words
    print_json: bool = False
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)


@dataclass
class BanditMapConfig:
    seeds: int = 100
    iterations: int = 300
    actions_per_iteration: list[int] = field(default_factory=lambda: [1, 4, 16, 64])
    lrs: list[float] = field(default_factory=lambda: [0.01, 0.03, 0.1])
    epochs: list[int] = field(default_factory=lambda: [1, 4, 10])
    baselines: list[bool] = field(default_factory=lambda: [False, True])


@dataclass
class BanditConfig:
    """``configs/bandit.yaml``: the bandit experiments."""

    seeds: int = 100
    iterations: int = 1000
    batch: int = 16
    epochs: int = 10
    lr: float = 0.1
    baseline: bool = False
    delta: Any = "auto"
    fixed_deltas: list[float] = field(default_factory=lambda: [0.01, 0.1])
    example1_steps: int = 6
    map: BanditMapConfig = field(default_factory=BanditMapConfig)


#: the token-policy experiment's algorithms (:mod:`~torchrl_trgppo.experiments.llm_digits`)
LLM_ALGORITHMS = ("grpo", "dapo", "trg_grpo")


@dataclass
class LLMRunConfig:
    """One run of the token-policy experiment
    (:class:`~torchrl_trgppo.experiments.llm_digits.RunSettings` adds the algorithm and
    the seed)."""

    iterations: int = 80
    digits: int = 2  # digits per answer
    prompts: int = 8  # prompts per iteration
    group: int = 8  # answers sampled per prompt (GRPO's group)
    epochs: int = 4  # Adam steps on each batch
    lr: float = 1e-3
    sft_steps: int = 100
    sft_batch: int = 32
    sft_lr: float = 3e-3
    temperature: float = 1.0
    hidden: int = 64
    layers: int = 2
    clip_epsilon: float = 0.2
    dapo_epsilon_high: float = 0.28
    delta: Any = "auto"
    checkpoint_every: int = 20


@dataclass
class LLMConfig:
    """``configs/llm.yaml``: GRPO, DAPO and TRG-GRPO on the digit-sum task."""

    algos: list[str] = field(default_factory=lambda: ["grpo", "dapo", "trg_grpo"])
    seeds: int = 10
    workers: int = 2
    stop_at_iteration: int | None = None
    run: LLMRunConfig = field(default_factory=LLMRunConfig)
