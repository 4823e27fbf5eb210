"""The PPO / TRGPPO training loop of the paper's experiments, assembled from TorchRL parts.

:meth:`Trainer.run` is the loop, top to bottom: collect a batch for every seed (the
collector), prepare it (time limits, GAE, ``KLToClip``, advantages), update (epochs of
minibatch steps of the loss, per-seed gradient clipping, Adam), measure the policy
change, evaluate, log, checkpoint. TRGPPO and every PPO baseline share every line but the
loss and the ``KLToClip`` call. Every tensor carries the seed dimension first
(``num_seeds=1`` is the solo run). Settings are checked in
:mod:`~torchrl_trgppo.experiments.config`; nothing here imports Hydra.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import random
import signal
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.objectives import ClipPPOLoss, KLPENPPOLoss
from torchrl.objectives.value import GAE

from torchrl_trgppo import KLToClip, TRGClipPPOLoss, policy_kl
from torchrl_trgppo.bounds import bound_statistics, old_distribution
from torchrl_trgppo.experiments.checkpoint import save_checkpoint
from torchrl_trgppo.experiments.collector import GymCollector, TorchRLCollector
from torchrl_trgppo.experiments.config import (
    BETA_UPDATES,
    CHECKPOINT,
    CHECKPOINT_VERSION,
    ConfigError,
    bounds_settings,
    num_seeds,
    protocol_settings,
    read_checkpoint,
    run_configuration,
    validate_config,
)
from torchrl_trgppo.experiments.envs import (
    EnvSpec,
    load_normalization_state,
    make_gym_env,
    normalization_state,
    share_normalization,
)
from torchrl_trgppo.experiments.evaluate import Evaluator
from torchrl_trgppo.experiments.models import build_actor_critic, build_seed_actor_critic
from torchrl_trgppo.kl2clip import log_epsilon_sides

__all__ = ["METRIC_FIELDS", "ConfigError", "Trainer", "clip_grad_norm_per_seed_"]

METRIC_FIELDS = [
    "iteration",
    "frames",
    "episode_return",
    "return_mean100",
    "episodes",
    "eval_return",
    "entropy",
    "kl_mean",
    "kl_max",
    "clip_upper_mean",
    "clip_upper_max",
    "clip_lower_mean",
    "clip_lower_min",
    "clip_wider_fraction",
    "clip_fraction",
    "kl_beta",
    "loss_objective",
    "loss_critic",
    "loss_entropy",
    "lr",
    "fps",
    "time_s",
    "collect_s",
    "prepare_s",
    "update_s",
]


def _set_seed(seed: int) -> None:
    # the environments own seeded generators; torch draws actions and minibatches
    random.seed(seed)
    torch.manual_seed(seed)


class _QuietStorage(LazyTensorStorage):
    """``LazyTensorStorage`` without its INFO line on every first write (one per seed)."""

    def _init(self, data):
        torchrl_logger = logging.getLogger("torchrl")
        level = torchrl_logger.level
        torchrl_logger.setLevel(logging.WARNING)
        try:
            return super()._init(data)
        finally:
            torchrl_logger.setLevel(level)


class _PerSeedClipFraction:
    """Mixin for a clip loss: the share of clipped samples per seed.

    ``ClipPPOLoss`` reports one ``clip_fraction`` pooled over the whole minibatch; with a
    leading seed dimension that mixes the seeds. This keeps the log-ratio and the range the
    parent's forward clamps it to, so the trainer can count per seed.
    """

    def _log_weight(self, tensordict, adv_shape):
        out = super()._log_weight(tensordict, adv_shape)
        self._seed_scratch["log_weight"] = out[0].detach()
        return out

    @property
    def _clip_bounds(self):
        bounds = super()._clip_bounds
        self._seed_scratch["bounds"] = bounds
        return bounds

    def seed_clip_fraction(self) -> torch.Tensor:
        """``[N]``: the share of the last minibatch's samples of each seed outside their range."""
        lw = self._seed_scratch["log_weight"]
        low, high = self._seed_scratch["bounds"]
        clipped = lw.clamp(low.detach(), high.detach()) != lw
        return clipped.reshape(lw.shape[0], -1).to(lw.dtype).mean(-1)


class _SeedClipPPOLoss(_PerSeedClipFraction, ClipPPOLoss):
    def __init__(self, *args, **kwargs):
        self._seed_scratch = {}
        super().__init__(*args, **kwargs)


class _SeedTRGClipPPOLoss(_PerSeedClipFraction, TRGClipPPOLoss):
    def __init__(self, *args, **kwargs):
        self._seed_scratch = {}
        super().__init__(*args, **kwargs)


class _SeedKLPENPPOLoss(KLPENPPOLoss):
    """``KLPENPPOLoss`` with one adaptive beta per seed, adapted when Schulman et al. adapt it.

    beta is ``[N, 1, 1]`` (it scales each seed's ``[N, batch, 1]`` KL). PPO's adaptive KL
    penalty (Schulman et al. 2017, Sec. 4; the TRGPPO authors' ``ppo2.py:647-652``) halves
    or doubles beta once per iteration, from the mean KL of the whole update:
    ``beta_update="iteration"``, where the trainer calls :meth:`adapt_beta` after the
    update and every minibatch of the iteration is penalised with the same beta.
    TorchRL's ``KLPENPPOLoss`` instead steps beta after every minibatch, from that
    minibatch's KL (``beta_update="minibatch"``, kept to reproduce it): at 32 minibatches x
    10 epochs per iteration beta then swings by 30 orders of magnitude within one iteration
    (measured on Hopper-v5, protocol=paper) and, on Reacher-v5, underflows to exactly 0 in
    float32 within two iterations, where doubling can never raise it again: the run goes
    on as an unpenalised policy gradient and diverges.
    """

    def __init__(self, *args, num_seeds: int, beta_update: str = "iteration", **kwargs):
        super().__init__(*args, **kwargs)
        if beta_update not in BETA_UPDATES:
            raise ValueError(f"beta_update must be one of {BETA_UPDATES}, got {beta_update!r}.")
        self.beta_update = beta_update
        self.beta.data = torch.full((num_seeds, 1, 1), float(self.beta))

    def _step(self, beta: torch.Tensor, mean_kl: torch.Tensor) -> torch.Tensor:
        one = torch.ones_like(beta)
        mean_kl = mean_kl.reshape(beta.shape)
        return beta * torch.where(
            mean_kl > self.dtarg * 1.5,
            one * self.increment,
            torch.where(mean_kl < self.dtarg / 1.5, one * self.decrement, one),
        )

    def forward(self, tensordict):
        beta = self.beta.detach().clone()
        out = super().forward(tensordict)  # penalises with beta, then steps it (pooled)
        if self.beta_update == "iteration":
            self.beta.data.copy_(beta)  # the parent's minibatch step undone
        else:
            kl = out.get("kl")
            self.beta.data.copy_(self._step(beta, kl.reshape(kl.shape[0], -1).mean(-1)))
        return out

    @torch.no_grad()
    def adapt_beta(self, mean_kl: torch.Tensor) -> None:
        """Each seed's beta step from its mean KL(old || new) over the iteration's batch
        after the update, ``[N]``; a no-op under ``beta_update="minibatch"``."""
        if self.beta_update == "iteration":
            self.beta.data.copy_(self._step(self.beta, mean_kl.to(self.beta)))


def clip_grad_norm_per_seed_(params: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """``torch.nn.utils.clip_grad_norm_`` for each seed of stacked parameters on its own.

    Every parameter carries the seed dimension first; seed ``k``'s gradients are scaled by
    ``min(1, max_norm / (|g_k| + 1e-6))`` with ``|g_k|`` the norm over its own gradients
    only, so one seed's huge gradient leaves the others' untouched.

    Returns:
        ``[N]``, each seed's gradient norm before clipping.
    """
    grads = [p.grad for p in params if p.grad is not None]
    n = grads[0].shape[0]
    norms = torch.stack([torch.linalg.vector_norm(g.reshape(n, -1), dim=1) for g in grads])
    total = torch.linalg.vector_norm(norms, dim=0)
    coef = (max_norm / (total + 1e-6)).clamp(max=1.0)
    torch._foreach_mul_(grads, [coef.reshape(n, *([1] * (g.ndim - 1))) for g in grads])
    return total


class Trainer:
    """``num_seeds`` independent training runs in one process, resumably.

    The loop (:meth:`run`) reads top to bottom: collect a batch for every seed, prepare it
    (time limits, GAE, TRGPPO bounds, advantages), update, measure the policy change,
    evaluate, log, checkpoint. Every tensor carries the seed dimension first; each seed has
    its own environments (seeded as its solo run), observation and return normalisation,
    networks (initialised as its solo run), action noise and minibatch permutations (its
    own ``torch.Generator``), GAE, advantage normalisation, bounds and delta, gradient
    clipping, Adam state and metrics. ``num_seeds=1`` is the solo run.

    Args:
        cfg: the run's configuration (see ``configs/config.yaml``).
        run_dir: where ``metrics.csv``, ``summary.json``, the plot and the checkpoint go;
            with ``num_seeds > 1`` each seed's files go to ``run_dir/seed<k>/`` and the one
            checkpoint of all seeds to ``run_dir``.
        logger: an optional TorchRL logger; every metric is also sent there (prefixed
            ``seed<k>/`` when there are several seeds).
    """

    def __init__(self, cfg, run_dir: str | os.PathLike, logger=None):
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        validate_config(cfg, self.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.logger = logger
        torch.set_num_threads(int(cfg.threads))
        ppo, algo = cfg.ppo, cfg.algo
        self.num_seeds = n = num_seeds(cfg)
        self.seeds = [int(cfg.seed) + k for k in range(n)]
        self.seed_dirs = (
            [self.run_dir] if n == 1 else [self.run_dir / f"seed{s}" for s in self.seeds]
        )
        for d in self.seed_dirs:
            d.mkdir(parents=True, exist_ok=True)
        protocol = protocol_settings(cfg)
        self.protocol = protocol
        self.spec = EnvSpec(
            id=cfg.env.id,
            kind=cfg.env.kind,
            threshold=cfg.env.threshold,
            obs_norm=bool(cfg.env.obs_norm),
            reward_norm=bool(cfg.env.reward_norm),
            clip_action=bool(protocol["clip_action"]),
            reset_return_at_done=bool(protocol["reset_return_at_done"]),
        )
        self.total_frames = int(cfg.total_frames)  # per seed
        self.stop_at = int(cfg.stop_at_frames) if cfg.stop_at_frames is not None else None
        self.frames_per_batch = int(ppo.frames_per_batch)  # per seed

        _set_seed(self.seeds[0])
        probe = make_gym_env(self.spec, self.seeds[0])
        discrete = not hasattr(probe.action_space, "low")
        if self.spec.kind == "atari":  # one seed (validate_config): the CNN is not stacked
            self.actor, self.critic = build_actor_critic(
                probe.observation_space.shape, probe.action_space, atari=True
            )
            generators = [torch.default_generator]
        else:
            self.actor, self.critic, generators = build_seed_actor_critic(
                self.seeds,
                probe.observation_space.shape,
                probe.action_space,
                hidden=list(ppo.hidden),
                log_std_init=float(protocol["log_std_init"]),
            )
            if n == 1:  # the solo run draws from the global generator, as it always has
                generators = [torch.default_generator]
        probe.close()
        self.generators = generators
        self.collector = self._make_collector()
        self.env_groups = [
            self.collector.envs[k * self.envs_per_seed : (k + 1) * self.envs_per_seed]
            for k in range(n)
        ]
        for group in self.env_groups:  # one set of statistics per seed, as VecNormalize
            share_normalization(group)
        ev = cfg.get("eval", None)
        self.eval_every = int(ev.every) if ev is not None else 0
        self.evaluator = None
        if self.eval_every > 0:
            self.evaluator = Evaluator(
                self.spec,
                self.actor,
                [group[0] for group in self.env_groups],
                seeds=[s + 10_000 for s in self.seeds],
                episodes=int(ev.episodes),
            )
        self.batch_advantage_norm = bool(ppo.normalize_advantage) and (
            ppo.get("advantage_normalization", "minibatch") == "batch"
        )
        self.gae = GAE(
            gamma=float(ppo.gamma),
            lmbda=float(ppo.gae_lambda),
            value_network=self.critic,
            average_gae=False,
        )
        common = {
            "entropy_bonus": float(algo.entropy_coeff) > 0,
            "entropy_coeff": float(algo.entropy_coeff),
            "critic_coeff": float(ppo.critic_coeff),
            "loss_critic_type": "l2",
            "normalize_advantage": bool(ppo.normalize_advantage) and not self.batch_advantage_norm,
            "normalize_advantage_exclude_dims": (0,),  # per seed
            "reduction": "none",  # per-sample losses, averaged per seed below
            "functional": False,
        }
        self.kl_to_clip = None
        self.anneal_bounds = False
        eps = float(algo.clip_epsilon)
        if algo.loss == "kl_penalty":
            self.loss = _SeedKLPENPPOLoss(
                self.actor,
                self.critic,
                num_seeds=n,
                dtarg=float(algo.dtarg),
                beta=float(algo.beta),
                beta_update=str(algo.get("beta_update", "iteration")),
                **common,
            )
        else:
            clip_value = eps if bool(ppo.clip_value) else None
            if algo.loss == "trgppo":
                bounds = bounds_settings(algo, discrete)
                self.anneal_bounds = bounds.pop("anneal")
                self.loss = _SeedTRGClipPPOLoss(
                    self.actor,
                    self.critic,
                    clip_epsilon=eps,
                    clip_value=clip_value,
                    log_statistics=False,  # _policy_stats computes them once per batch
                    seed_dims=1,
                    **bounds,
                    **common,
                )
                self.kl_to_clip = KLToClip(self.actor, clip_epsilon=eps, seed_dims=1, **bounds)
            else:
                self.loss = _SeedClipPPOLoss(
                    self.actor, self.critic, clip_epsilon=eps, clip_value=clip_value, **common
                )
        self.loss_fn = torch.compile(self.loss) if bool(cfg.compile) else self.loss
        self.params = list(self.loss.parameters())
        # fused: one kernel for all parameters (CPU and CUDA); Baselines' Adam epsilon.
        # Adam is elementwise, so stacked parameters keep each seed's update its own.
        self.optim = torch.optim.Adam(self.params, lr=float(ppo.lr), eps=1e-5, fused=True)
        # one draw per epoch of each seed's batch, without replacement, split into
        # minibatches: the same permutation-per-epoch as Baselines at 1/32 of the calls
        self.buffers = [
            ReplayBuffer(
                storage=_QuietStorage(self.frames_per_batch),
                sampler=SamplerWithoutReplacement(),
                batch_size=self.frames_per_batch,
                generator=None if g is torch.default_generator else g,
            )
            for g in generators
        ]
        self._loss_keys = None
        self.iteration = 0
        self.frames = 0  # per seed
        self.recent_returns = [deque(maxlen=100) for _ in range(n)]
        self.wall_time = 0.0
        if cfg.resume:
            self._resume()

    # -- construction ---------------------------------------------------------------------
    @property
    def envs_per_seed(self) -> int:
        return int(self.cfg.collector.num_envs)

    def _make_collector(self):
        cfg, spec, e = self.cfg, self.spec, self.envs_per_seed
        # environment i of seed s is built and seeded as in a run of seed s alone
        fns = [
            lambda s=s, i=i: make_gym_env(spec, s + 1000 * i) for s in self.seeds for i in range(e)
        ]
        if cfg.collector.kind == "fast":
            return GymCollector(
                fns,
                self.actor,
                self.frames_per_batch * self.num_seeds,
                num_seeds=self.num_seeds,
                generators=self.generators,
                seeds=self.seeds,
            )
        workers = int(cfg.collector.num_workers) if cfg.collector.kind == "multisync" else 0
        return TorchRLCollector(spec, e, self.actor, self.frames_per_batch, self.seeds[0], workers)

    # -- checkpointing --------------------------------------------------------------------
    def _state(self) -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            "config": json.dumps(run_configuration(self.cfg), sort_keys=True),
            "iteration": self.iteration,
            "frames": self.frames,
            "wall_time": self.wall_time,
            "loss": self.loss.state_dict(),
            "optimizer": self.optim.state_dict(),
            "normalization": [normalization_state(env) for env in self.collector.envs],
            "recent_returns": [
                torch.tensor(list(r), dtype=torch.float64) for r in self.recent_returns
            ],
            "rng": [g.get_state() for g in self.generators],
            # the episodes running now, to go on with them exactly (None: restart them)
            "episodes": self.collector.episodes() if hasattr(self.collector, "episodes") else None,
            "seed": int(self.cfg.seed),
            "total_frames": self.total_frames,
        }

    def save(self) -> Path:
        """Write the checkpoint of every seed atomically (temporary file, then rename)."""
        return save_checkpoint(self._state(), self.run_dir / CHECKPOINT)

    def _resume(self) -> None:
        state = read_checkpoint(self.run_dir / CHECKPOINT)
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optimizer"])
        self.iteration = int(state["iteration"])
        self.frames = int(state["frames"])
        self.wall_time = float(state["wall_time"])
        for recent, saved in zip(self.recent_returns, state["recent_returns"]):
            recent.extend(saved.tolist())
        for g, rng in zip(self.generators, state["rng"]):
            g.set_state(rng)
        episodes = state.get("episodes", None)
        if episodes is not None and hasattr(self.collector, "restore_episodes"):
            self.collector.restore_episodes(episodes)  # an exact continuation
        else:
            # episodes that could not be captured (Atari, TorchRL's collectors, older
            # checkpoints) are restarted, reproducibly
            self.collector.set_seed([s + 7919 * self.iteration for s in self.seeds])
        # after the episodes: restoring them resets the environments, which would move
        # the running statistics
        for env, norm in zip(self.collector.envs, state["normalization"]):
            load_normalization_state(env, norm)
        self.collector.frames = self.frames * self.num_seeds
        for d in self.seed_dirs:
            _truncate_csv(d / "metrics.csv", self.iteration)

    # -- the steps of an iteration ----------------------------------------------------------
    def _seed_major(self, batch):
        """A collected batch as ``[seed, env, time]``."""
        return batch.reshape(self.num_seeds, -1, batch.shape[-1])

    @torch.no_grad()
    def prepare(self, batch):
        """A collected ``[seed, env, time]`` batch made ready for the update, as
        ``[seed, sample]``: time limits as the protocol says, GAE, the TRGPPO bounds
        (annealed if the algorithm says so) and batch-wise advantage normalisation, each
        seed on its own."""
        if self.protocol["time_limit_terminal"]:
            batch.set(("next", "terminated"), batch.get(("next", "done")).clone())
        self.gae(batch)
        if self.kl_to_clip is not None:
            if self.anneal_bounds:
                self.kl_to_clip.anneal_factor = 1.0 - self.frames / self.total_frames
            self.kl_to_clip(batch)
        if self.batch_advantage_norm:
            adv = batch.get("advantage")
            flat = adv.reshape(self.num_seeds, -1)
            mean = flat.mean(-1).reshape(-1, *([1] * (adv.ndim - 1)))
            std = flat.std(-1).reshape(-1, *([1] * (adv.ndim - 1)))
            batch.set("advantage", (adv - mean) / (std + 1e-8))
        return batch.reshape(self.num_seeds, -1)

    def _loss_inputs(self, data):
        # only what the loss reads: every extra entry costs in each minibatch's TensorDict ops
        if self._loss_keys is None:
            tk = self.loss.tensor_keys
            wanted = [*self.loss.in_keys, tk.advantage, tk.value_target, tk.value]
            wanted += [getattr(tk, k) for k in ("log_low", "log_high") if hasattr(tk, k)]
            present = set(data.keys(True, True))
            self._loss_keys = [
                k
                for k in dict.fromkeys(wanted)
                if k in present and not (isinstance(k, tuple) and k[0] == "next")
            ]
        return data.select(*self._loss_keys)

    def update(self, data) -> dict[str, torch.Tensor]:
        """Epochs of minibatch steps on a ``[seed, sample]`` batch; per-seed mean losses.

        Each seed's loss is the mean over its own samples; their sum is differentiated, so
        seed ``k``'s gradient is exactly its solo gradient. Gradients are clipped per seed.
        """
        ppo = self.cfg.ppo
        mb, n = int(ppo.minibatch_size), self.num_seeds
        inputs = self._loss_inputs(data)
        for k, buffer in enumerate(self.buffers):
            buffer.empty()
            buffer.extend(inputs[k])
        keys = ("loss_objective", "loss_critic", "loss_entropy", "clip_fraction")
        acc = {k: [] for k in keys}
        max_norm = float(ppo.max_grad_norm)
        for _ in range(int(ppo.epochs)):
            epoch = torch.stack([buffer.sample() for buffer in self.buffers])
            for start in range(0, self.frames_per_batch, mb):
                out = self.loss_fn(epoch[:, start : start + mb])
                per_seed = {
                    k: v.reshape(n, -1).mean(-1) if v.ndim else v.expand(n)
                    for k, v in out.items()
                    if k.startswith("loss_")
                }
                total = sum(v.sum() for v in per_seed.values())
                self.optim.zero_grad(set_to_none=True)
                total.backward()
                if n == 1:  # the solo run, exactly as before
                    nn.utils.clip_grad_norm_(self.params, max_norm, foreach=True)
                else:
                    clip_grad_norm_per_seed_(self.params, max_norm)
                self.optim.step()
                for k, v in per_seed.items():
                    acc[k].append(v.detach())
                if isinstance(self.loss, _PerSeedClipFraction):
                    acc["clip_fraction"].append(self.loss.seed_clip_fraction())
                elif "clip_fraction" in out.keys():
                    acc["clip_fraction"].append(out["clip_fraction"].detach().expand(n))
        nan = torch.full((n,), math.nan)
        return {k: torch.stack(v).mean(0) if v else nan for k, v in acc.items()}

    @torch.no_grad()
    def policy_stats(self, data, old_dist) -> dict[str, torch.Tensor]:
        """Per seed: entropy, KL between the old and the updated policy, clipping ranges
        (the loss's own statistics, :func:`~torchrl_trgppo.bounds.bound_statistics`)."""
        n = self.num_seeds
        eps = float(self.cfg.algo.clip_epsilon)
        new_dist = self.actor.get_dist(data.clone(False))
        kl = policy_kl(old_dist, new_dist)
        if "clip_log_high" in data.keys():
            low, high = data["clip_log_low"], data["clip_log_high"]
        else:  # PPO's own constant range
            lower, upper = log_epsilon_sides(eps, kl.dtype)
            low, high = torch.full(kl.shape, lower), torch.full(kl.shape, upper)
        stats = bound_statistics(low.reshape(n, -1), high.reshape(n, -1), kl, eps, seed_dims=1)
        return {"entropy": new_dist.entropy().reshape(n, -1).mean(-1), **stats}

    def _set_lr(self) -> float:
        lr = float(self.cfg.ppo.lr)
        if bool(self.cfg.ppo.anneal_lr):
            lr *= 1.0 - self.frames / self.total_frames
        for group in self.optim.param_groups:
            group["lr"] = lr
        return lr

    def _rows(self, data, stats, losses, lr, eval_returns, timing) -> list[dict]:
        """One metrics row per seed."""
        done = data["next", "done"].reshape(self.num_seeds, -1)
        returns = data["next", "episode_return"].reshape(self.num_seeds, -1)
        per_seed = {k: v.tolist() for k, v in {**stats, **losses}.items()}
        rows = []
        for k in range(self.num_seeds):
            finished = returns[k][done[k]].tolist()
            self.recent_returns[k].extend(finished)
            recent = self.recent_returns[k]
            rows.append({
                "iteration": self.iteration,
                "frames": self.frames,
                "episode_return": float(np.mean(finished)) if finished else math.nan,
                "return_mean100": float(np.mean(recent)) if recent else math.nan,
                "episodes": len(finished),
                "eval_return": eval_returns[k],
                **{name: values[k] for name, values in per_seed.items()},
                "lr": lr,
                **timing,
            })  # fmt: skip
        return rows

    def _log(self, writers, rows) -> None:
        for (f, writer), row in zip(writers, rows):
            writer.writerow(row)
            f.flush()
        if self.logger is not None:
            for seed, row in zip(self.seeds, rows):
                prefix = "" if self.num_seeds == 1 else f"seed{seed}/"
                for k, v in row.items():
                    if k not in ("iteration", "frames"):
                        self.logger.log_scalar(prefix + k, v, step=self.frames)

    def _open_metrics(self) -> list:
        writers = []
        for d in self.seed_dirs:
            path = d / "metrics.csv"
            new_file = not path.exists() or self.iteration == 0
            fields = METRIC_FIELDS
            if not new_file:  # go on with the file's own columns (an older app's: fewer)
                with path.open(newline="") as old:
                    fields = next(csv.reader(old), None) or METRIC_FIELDS
            f = path.open("w" if new_file else "a", newline="")
            writer = csv.DictWriter(f, fieldnames=fields, restval=math.nan, extrasaction="ignore")
            if new_file:
                writer.writeheader()
            writers.append((f, writer))
        return writers

    def run(self, progress: bool = True):
        """Train until ``total_frames`` (or ``stop_at_frames``) per seed.

        Returns:
            The summary (``num_seeds=1``) or the list of the seeds' summaries.
        """
        from tqdm.auto import tqdm

        end = self.total_frames if self.stop_at is None else min(self.stop_at, self.total_frames)
        writers = self._open_metrics()
        bar = tqdm(total=self.total_frames, initial=self.frames, unit="frame",
                   unit_scale=True, disable=not progress, dynamic_ncols=True)  # fmt: skip
        ckpt_every = int(self.cfg.checkpoint_every)
        batches = iter(self.collector)
        previous = self._install_signal_handlers()
        start = time.perf_counter()
        wall_at_start, frames_at_start = self.wall_time, self.frames
        try:
            while self.frames < end:
                t0 = time.perf_counter()
                lr = self._set_lr()
                batch = self._seed_major(next(batches))  # collect
                t1 = time.perf_counter()
                data = self.prepare(batch)  # advantages and bounds
                old_dist = old_distribution(self.actor, data)
                t2 = time.perf_counter()
                losses = self.update(data)  # update
                t3 = time.perf_counter()
                stats = self.policy_stats(data, old_dist)
                if isinstance(self.loss, _SeedKLPENPPOLoss):
                    stats["kl_beta"] = self.loss.beta.reshape(-1).clone()  # penalised with
                    self.loss.adapt_beta(stats["kl_mean"])
                self.frames += self.frames_per_batch
                self.iteration += 1
                eval_returns = [math.nan] * self.num_seeds  # evaluate
                if self.evaluator is not None and self.iteration % self.eval_every == 0:
                    eval_returns = self.evaluator(self.iteration)
                dt = time.perf_counter() - t0
                self.wall_time = wall_at_start + time.perf_counter() - start
                timing = {
                    "fps": data.numel() / dt,
                    "time_s": self.wall_time,
                    "collect_s": t1 - t0,
                    "prepare_s": t2 - t1,
                    "update_s": t3 - t2,
                }
                rows = self._rows(data, stats, losses, lr, eval_returns, timing)
                self._log(writers, rows)  # log
                bar.update(self.frames_per_batch)
                done = (self.frames - frames_at_start) * self.num_seeds
                bar.set_postfix(
                    ret=f"{_mean_finite([r['return_mean100'] for r in rows]):.1f}",
                    fps=f"{done / (time.perf_counter() - start):.0f}",
                    refresh=False,
                )
                if self.frames // ckpt_every != (self.frames - self.frames_per_batch) // ckpt_every:
                    self.save()  # checkpoint
                if self._stop_signal is not None:
                    break  # the safe point: the checkpoint below holds this iteration
            self.save()
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            bar.close()
            for f, _ in writers:
                f.close()
            self.collector.shutdown()
            if self.evaluator is not None:
                self.evaluator.close()
        summaries = self.finish()
        return summaries[0] if self.num_seeds == 1 else summaries

    def _install_signal_handlers(self) -> dict:
        """SIGINT/SIGTERM: finish the current iteration, checkpoint it, stop cleanly; a
        second signal stops at once."""
        self._stop_signal = None

        def handler(signum, frame):
            if self._stop_signal is not None:
                raise KeyboardInterrupt
            self._stop_signal = signum
            print(
                f"\n{signal.Signals(signum).name}: stopping after this iteration with a "
                f"checkpoint in {self.run_dir} (resume=true continues)",
                file=sys.stderr,
                flush=True,
            )

        previous = {}
        for signum in (signal.SIGINT, signal.SIGTERM):
            try:
                previous[signum] = signal.signal(signum, handler)
            except ValueError:  # not the main thread: leave the handlers alone
                pass
        return previous

    def finish(self) -> list[dict]:
        """Write each seed's ``summary.json`` and learning-curve PNG from its ``metrics.csv``."""
        from torchrl_trgppo.experiments.report import plot_learning_curve, summarize_metrics

        summaries = []
        for seed, d in zip(self.seeds, self.seed_dirs):
            summary = summarize_metrics(
                d / "metrics.csv", total_frames=self.total_frames, threshold=self.spec.threshold
            )
            summary.update(
                env=self.cfg.env.name,
                algo=self.cfg.algo.name,
                protocol=self.protocol["name"],
                seed=seed,
                total_frames=self.total_frames,
                complete=self.frames >= self.total_frames,
            )
            tmp = d / "summary.json.tmp"
            tmp.write_text(json.dumps(summary, indent=2) + "\n")
            os.replace(tmp, d / "summary.json")
            plot_learning_curve(
                d / "metrics.csv",
                d / "learning_curve.png",
                title=f"{self.cfg.algo.name} on {self.cfg.env.id} (seed {seed})",
                threshold=self.spec.threshold,
            )
            summaries.append(summary)
        return summaries


def _mean_finite(values) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def _truncate_csv(path: Path, rows: int) -> None:
    """Keep the header and the first ``rows`` rows of ``path``, atomically."""
    if not path.exists():
        return
    with path.open() as f:
        lines = f.readlines()
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w") as f:
        f.writelines(lines[: rows + 1])
    os.replace(tmp, path)
