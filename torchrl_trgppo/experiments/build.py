"""The parts of a training run, built from its configuration: one builder per part.

:func:`build` is what :class:`~torchrl_trgppo.experiments.trainer.Trainer` calls: the
environments' spec, the (seed-stacked) actor and critic, the collector, the evaluator,
GAE, the loss and ``KLToClip``, Adam and the minibatch buffers. TorchRL's
``sota-implementations/ppo`` keeps its builders apart from its loop the same way
(``utils_mujoco.py``). Every part carries the seed dimension first; each seed is built
and seeded as its solo run. Nothing here imports Hydra.
"""

from __future__ import annotations

import logging
import random
from dataclasses import dataclass
from pathlib import Path

import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.objectives.value import GAE

from torchrl_trgppo import KLToClip
from torchrl_trgppo.experiments.collector import GymCollector, TorchRLCollector
from torchrl_trgppo.experiments.config import bounds_settings, num_seeds, protocol_settings
from torchrl_trgppo.experiments.envs import EnvSpec, make_gym_env, share_normalization
from torchrl_trgppo.experiments.evaluate import Evaluator
from torchrl_trgppo.experiments.models import build_actor_critic, build_seed_actor_critic
from torchrl_trgppo.experiments.seed_losses import (
    SeedClipPPOLoss,
    SeedKLPENPPOLoss,
    SeedTRGClipPPOLoss,
)

__all__ = [
    "Parts",
    "build",
    "build_buffers",
    "build_collector",
    "build_evaluator",
    "build_loss",
    "build_models",
    "build_optimizer",
    "env_spec",
]


@dataclass
class Parts:
    """What one (seed-batched) run is made of; see :func:`build`."""

    spec: EnvSpec
    protocol: dict
    seeds: list[int]
    actor: torch.nn.Module
    critic: torch.nn.Module
    generators: list[torch.Generator]
    collector: object
    env_groups: list[list]
    evaluator: Evaluator | None
    gae: GAE
    loss: torch.nn.Module
    kl_to_clip: KLToClip | None
    anneal_bounds: bool
    batch_advantage_norm: bool
    optim: torch.optim.Optimizer
    buffers: list[ReplayBuffer]


def env_spec(cfg, protocol: dict) -> EnvSpec:
    return EnvSpec(
        id=cfg.env.id,
        kind=cfg.env.kind,
        threshold=cfg.env.threshold,
        obs_norm=bool(cfg.env.obs_norm),
        reward_norm=bool(cfg.env.reward_norm),
        clip_action=bool(protocol["clip_action"]),
        reset_return_at_done=bool(protocol["reset_return_at_done"]),
    )


def build_models(cfg, spec: EnvSpec, seeds: list[int], protocol: dict):
    """``(actor, critic, generators, discrete)``: stacked MLPs (the CNN for Atari, one
    seed), each seed initialised as its solo run, and each seed's ``torch.Generator``."""
    # the environments own seeded generators; torch draws actions and minibatches
    random.seed(seeds[0])
    torch.manual_seed(seeds[0])
    probe = make_gym_env(spec, seeds[0])
    discrete = not hasattr(probe.action_space, "low")
    if spec.kind == "atari":  # one seed (validate_config): the CNN is not stacked
        actor, critic = build_actor_critic(
            probe.observation_space.shape, probe.action_space, atari=True
        )
        generators = [torch.default_generator]
    else:
        actor, critic, generators = build_seed_actor_critic(
            seeds,
            probe.observation_space.shape,
            probe.action_space,
            hidden=list(cfg.ppo.hidden),
            log_std_init=float(protocol["log_std_init"]),
        )
        if len(seeds) == 1:  # the solo run draws from the global generator, as it always has
            generators = [torch.default_generator]
    probe.close()
    return actor, critic, generators, discrete


def build_collector(cfg, spec: EnvSpec, seeds: list[int], actor, generators):
    """The collector of every seed's environments; environment i of seed s is built and
    seeded as in a run of seed s alone."""
    e, frames = int(cfg.collector.num_envs), int(cfg.ppo.frames_per_batch)
    fns = [lambda s=s, i=i: make_gym_env(spec, s + 1000 * i) for s in seeds for i in range(e)]
    if cfg.collector.kind == "fast":
        return GymCollector(
            fns, actor, frames * len(seeds), num_seeds=len(seeds), generators=generators,
            seeds=seeds,
        )  # fmt: skip
    workers = int(cfg.collector.num_workers) if cfg.collector.kind == "multisync" else 0
    return TorchRLCollector(spec, e, actor, frames, seeds[0], workers)


def build_evaluator(cfg, spec: EnvSpec, seeds: list[int], actor, env_groups):
    """The deterministic evaluation after every ``eval.every`` updates (None when 0), on
    environments of its own that read each seed's training statistics."""
    ev = cfg.get("eval", None)
    if ev is None or int(ev.every) <= 0:
        return None
    return Evaluator(
        spec, actor, [group[0] for group in env_groups], seeds=[s + 10_000 for s in seeds],
        episodes=int(ev.episodes),
    )  # fmt: skip


def build_loss(cfg, actor, critic, n: int, discrete: bool):
    """``(loss, kl_to_clip, anneal_bounds, batch_advantage_norm)`` for ``cfg.algo``.

    Every loss keeps its per-sample values (``reduction="none"``) so that the update
    averages them per seed; advantages are normalised per seed, per minibatch (the
    loss's) or once per batch (the trainer's, ``ppo.advantage_normalization=batch``).
    """
    ppo, algo = cfg.ppo, cfg.algo
    batch_norm = bool(ppo.normalize_advantage) and (
        ppo.get("advantage_normalization", "minibatch") == "batch"
    )
    common = {
        "entropy_bonus": float(algo.entropy_coeff) > 0,
        "entropy_coeff": float(algo.entropy_coeff),
        "critic_coeff": float(ppo.critic_coeff),
        "loss_critic_type": "l2",
        "normalize_advantage": bool(ppo.normalize_advantage) and not batch_norm,
        "normalize_advantage_exclude_dims": (0,),  # per seed
        "reduction": "none",  # per-sample losses, averaged per seed by the update
        "functional": False,
    }
    eps = float(algo.clip_epsilon)
    if algo.loss == "kl_penalty":
        loss = SeedKLPENPPOLoss(
            actor, critic, num_seeds=n, dtarg=float(algo.dtarg), beta=float(algo.beta),
            beta_update=str(algo.get("beta_update", "iteration")), **common,
        )  # fmt: skip
        return loss, None, False, batch_norm
    clip_value = eps if bool(ppo.clip_value) else None
    if algo.loss != "trgppo":
        loss = SeedClipPPOLoss(actor, critic, clip_epsilon=eps, clip_value=clip_value, **common)
        return loss, None, False, batch_norm
    bounds = bounds_settings(algo, discrete)
    anneal = bounds.pop("anneal")
    # KLToClip checks the batch and its bounds once (validate=True); the loss reads them
    # back every minibatch without a host read, and the trainer's check_finite catches a
    # non-finite loss, gradient or parameter once per iteration
    loss = SeedTRGClipPPOLoss(
        actor, critic, clip_epsilon=eps, clip_value=clip_value,
        log_statistics=False,  # the trainer computes them once per batch
        seed_dims=1, validate=False, **bounds, **common,
    )  # fmt: skip
    kl_to_clip = KLToClip(actor, clip_epsilon=eps, seed_dims=1, **bounds)
    return loss, kl_to_clip, anneal, batch_norm


def build_optimizer(cfg, loss) -> torch.optim.Optimizer:
    # fused: one kernel for all parameters (CPU and CUDA); Baselines' Adam epsilon.
    # Adam is elementwise, so stacked parameters keep each seed's update its own.
    return torch.optim.Adam(loss.parameters(), lr=float(cfg.ppo.lr), eps=1e-5, fused=True)


class QuietStorage(LazyTensorStorage):
    """``LazyTensorStorage`` without its INFO line on every first write (one per seed)."""

    def _init(self, data):
        torchrl_logger = logging.getLogger("torchrl")
        level = torchrl_logger.level
        torchrl_logger.setLevel(logging.WARNING)
        try:
            return super()._init(data)
        finally:
            torchrl_logger.setLevel(level)


def build_buffers(cfg, generators) -> list[ReplayBuffer]:
    # one draw per epoch of each seed's batch, without replacement, split into
    # minibatches: the same permutation-per-epoch as Baselines at 1/32 of the calls
    frames = int(cfg.ppo.frames_per_batch)
    return [
        ReplayBuffer(
            storage=QuietStorage(frames),
            sampler=SamplerWithoutReplacement(),
            batch_size=frames,
            generator=None if g is torch.default_generator else g,
        )
        for g in generators
    ]


def build(cfg, run_dir: str | Path) -> Parts:
    """Every part of the run ``cfg`` describes (settings already checked)."""
    protocol = protocol_settings(cfg)
    spec = env_spec(cfg, protocol)
    n = num_seeds(cfg)
    seeds = [int(cfg.seed) + k for k in range(n)]
    actor, critic, generators, discrete = build_models(cfg, spec, seeds, protocol)
    collector = build_collector(cfg, spec, seeds, actor, generators)
    e = int(cfg.collector.num_envs)
    env_groups = [collector.envs[k * e : (k + 1) * e] for k in range(n)]
    for group in env_groups:  # one set of statistics per seed, as VecNormalize
        share_normalization(group)
    evaluator = build_evaluator(cfg, spec, seeds, actor, env_groups)
    gae = GAE(
        gamma=float(cfg.ppo.gamma), lmbda=float(cfg.ppo.gae_lambda), value_network=critic,
        average_gae=False,
    )  # fmt: skip
    loss, kl_to_clip, anneal, batch_norm = build_loss(cfg, actor, critic, n, discrete)
    return Parts(
        spec=spec, protocol=protocol, seeds=seeds, actor=actor, critic=critic,
        generators=generators, collector=collector, env_groups=env_groups,
        evaluator=evaluator, gae=gae, loss=loss, kl_to_clip=kl_to_clip,
        anneal_bounds=anneal, batch_advantage_norm=batch_norm,
        optim=build_optimizer(cfg, loss), buffers=build_buffers(cfg, generators),
    )  # fmt: skip
