"""The PPO / TRGPPO training loop of the paper's experiments, assembled from TorchRL parts.

Collector -> GAE -> (KLToClip) -> replay buffer -> epochs of minibatch updates of the
loss -> metrics, checkpoint. TRGPPO and every PPO baseline share every line but the loss
and the ``KLToClip`` call. The configuration is any attribute-style mapping (the Hydra
app passes its DictConfig; ``configs/config.yaml`` documents every field); nothing here
imports Hydra.
"""

from __future__ import annotations

import csv
import json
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

from torchrl_trgppo.checkpoint import load_checkpoint, save_checkpoint
from torchrl_trgppo.collector import GymCollector, TorchRLCollector
from torchrl_trgppo.envs import (
    EnvSpec,
    load_normalization_state,
    make_gym_env,
    normalization_state,
    share_normalization,
)
from torchrl_trgppo.evaluate import Evaluator
from torchrl_trgppo.kl2clip import DELTA_SIDES, GAUSSIAN_METHODS
from torchrl_trgppo.loss import TRGClipPPOLoss, policy_kl
from torchrl_trgppo.models import build_actor_critic, build_seed_actor_critic
from torchrl_trgppo.modules import KLToClip, old_distribution

__all__ = [
    "METRIC_FIELDS",
    "ConfigError",
    "Trainer",
    "clip_grad_norm_per_seed_",
    "num_seeds",
    "read_checkpoint",
    "run_configuration",
    "validate_config",
]

CHECKPOINT = "checkpoint.pt"
CHECKPOINT_VERSION = 3  # 2: records the run's configuration; 3: seed-stacked networks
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
ALGO_LOSSES = ("trgppo", "ppo", "kl_penalty")
COLLECTORS = ("fast", "torchrl", "multisync")
ADVANTAGE_NORMALIZATIONS = ("minibatch", "batch")
DISCRETE_VARIANTS = ("text", "released_atari")
# the released code's Atari runs (run.py:158-160)
RELEASED_ATARI_DELTA = 0.001


class ConfigError(ValueError):
    """A configuration that cannot run; the message names the setting."""


def _check_types(cfg) -> None:
    """Types and ranges of the numeric and boolean settings, each named when wrong."""

    def get(path):
        node = cfg
        for part in path.split("."):
            node = node.get(part, None) if node is not None else None
        return node

    def integer(path, minimum):
        v = get(path)
        if v is None:
            return
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise ConfigError(f"{path} must be an integer >= {minimum}, got {v!r}.")

    def number(path, low, high, low_open=True):
        v = get(path)
        if v is None:
            return
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        ok = ok and (low < v if low_open else low <= v) and v <= high
        if not ok:
            side = "(" if low_open else "["
            raise ConfigError(f"{path} must lie in {side}{low}, {high}], got {v!r}.")

    for path in ("seed",):
        integer(path, 0)
    for path in ("total_frames", "threads", "checkpoint_every", "ppo.frames_per_batch",
                 "ppo.epochs", "ppo.minibatch_size", "collector.num_envs"):  # fmt: skip
        integer(path, 1)
    number("ppo.gamma", 0.0, 1.0)
    number("ppo.gae_lambda", 0.0, 1.0)
    number("ppo.max_grad_norm", 0.0, math.inf)
    number("ppo.critic_coeff", 0.0, math.inf, low_open=False)
    number("algo.entropy_coeff", 0.0, math.inf, low_open=False)
    for path in ("resume", "progress", "compile", "ppo.anneal_lr", "ppo.clip_value",
                 "ppo.normalize_advantage", "env.obs_norm", "env.reward_norm"):  # fmt: skip
        v = get(path)
        if v is not None and not isinstance(v, bool):
            raise ConfigError(f"{path} must be true or false, got {v!r}.")
    if isinstance(get("algo.delta"), bool):
        raise ConfigError(f"algo.delta must be a positive number or 'auto', got {cfg.algo.delta}.")


def _check_env_id(env_id: str) -> None:
    """The gymnasium id must be registered; name the close matches when it is not."""
    import difflib

    import gymnasium as gym

    if env_id.startswith("ALE/"):
        try:
            import ale_py

            gym.register_envs(ale_py)
        except ImportError:
            raise ConfigError(
                f"env.id={env_id} is an Atari task: install the atari extra "
                f"(pip install -e '.[atari]')."
            ) from None
    if env_id not in gym.envs.registry:
        close = difflib.get_close_matches(env_id, list(gym.envs.registry), n=3, cutoff=0.6)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(f"env.id={env_id} is not a registered gymnasium environment.{hint}")


def num_seeds(cfg) -> int:
    """``cfg.num_seeds`` (1 where the configuration has none)."""
    return int(cfg.get("num_seeds", 1) or 1)


def _check_num_seeds(cfg) -> None:
    n = cfg.get("num_seeds", 1)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"num_seeds must be an integer >= 1, got {n!r}.")
    if n == 1:
        return
    if cfg.env.kind == "atari":
        raise ConfigError(
            "num_seeds > 1 stacks MLP policies; the Atari CNN trains one seed per process "
            "(num_seeds=1, and hydra/launcher=cores for several)."
        )
    if cfg.algo.loss == "kl_penalty":
        raise ConfigError(
            "num_seeds > 1 is not available for algo.loss=kl_penalty: TorchRL's KLPENPPOLoss "
            "adapts one beta from the whole batch, which would mix the seeds; run its seeds "
            "with num_seeds=1 (hydra/launcher=cores for several)."
        )
    if cfg.collector.kind != "fast":
        raise ConfigError(
            f"num_seeds > 1 needs collector.kind=fast, got {cfg.collector.kind!r}: TorchRL's "
            f"collectors draw every seed's action noise from one generator, so a seed would "
            f"not reproduce its solo run (benchmarks/bench_seeds.py measures both collectors)."
        )


def validate_config(cfg, run_dir: Path) -> None:
    """Check everything that can be checked before an environment starts."""
    _check_types(cfg)
    _check_num_seeds(cfg)
    _check_env_id(str(cfg.env.id))
    ppo, algo = cfg.ppo, cfg.algo
    if int(cfg.total_frames) <= 0:
        raise ConfigError(f"total_frames must be positive, got {cfg.total_frames}.")
    if cfg.stop_at_frames is not None and int(cfg.stop_at_frames) <= 0:
        raise ConfigError(f"stop_at_frames must be positive, got {cfg.stop_at_frames}.")
    for name in ("frames_per_batch", "epochs", "minibatch_size"):
        if int(ppo[name]) <= 0:
            raise ConfigError(f"ppo.{name} must be positive, got {ppo[name]}.")
    if int(ppo.minibatch_size) > int(ppo.frames_per_batch):
        raise ConfigError(
            f"ppo.minibatch_size ({ppo.minibatch_size}) is larger than the batch "
            f"(ppo.frames_per_batch = {ppo.frames_per_batch})."
        )
    if int(ppo.frames_per_batch) % int(ppo.minibatch_size):
        raise ConfigError(
            f"ppo.frames_per_batch ({ppo.frames_per_batch}) must be a multiple of "
            f"ppo.minibatch_size ({ppo.minibatch_size})."
        )
    if int(ppo.frames_per_batch) % int(cfg.collector.num_envs):
        raise ConfigError(
            f"ppo.frames_per_batch ({ppo.frames_per_batch}) must be a multiple of "
            f"collector.num_envs ({cfg.collector.num_envs})."
        )
    if int(cfg.total_frames) < int(ppo.frames_per_batch):
        raise ConfigError(
            f"total_frames ({cfg.total_frames}) is smaller than one batch "
            f"(ppo.frames_per_batch = {ppo.frames_per_batch})."
        )
    if float(ppo.lr) <= 0:
        raise ConfigError(f"ppo.lr must be positive, got {ppo.lr}.")
    if algo.loss not in ALGO_LOSSES:
        raise ConfigError(f"algo.loss must be one of {ALGO_LOSSES}, got {algo.loss!r}.")
    if not 0 < float(algo.clip_epsilon) < 1:
        raise ConfigError(f"algo.clip_epsilon must lie in (0, 1), got {algo.clip_epsilon}.")
    if algo.loss == "trgppo":
        delta = algo.delta
        if not (delta == "auto" or (isinstance(delta, (int, float)) and 0 < delta < math.inf)):
            raise ConfigError(f"algo.delta must be a positive number or 'auto', got {delta!r}.")
        if algo.method not in GAUSSIAN_METHODS:
            raise ConfigError(
                f"algo.method must be one of {GAUSSIAN_METHODS}, got {algo.method!r}."
            )
        side = algo.get("delta_side", "upper")
        if side not in DELTA_SIDES:
            raise ConfigError(f"algo.delta_side must be one of {DELTA_SIDES}, got {side!r}.")
        variant = algo.get("discrete_variant", "text")
        if variant not in DISCRETE_VARIANTS:
            raise ConfigError(
                f"algo.discrete_variant must be one of {DISCRETE_VARIANTS}, got {variant!r}."
            )
        truncate = algo.get("truncate", None)
        if truncate is not None and not isinstance(truncate, bool):
            raise ConfigError(f"algo.truncate must be true, false or null, got {truncate!r}.")
    norm = ppo.get("advantage_normalization", "minibatch")
    if norm not in ADVANTAGE_NORMALIZATIONS:
        raise ConfigError(
            f"ppo.advantage_normalization must be one of {ADVANTAGE_NORMALIZATIONS}, got {norm!r}."
        )
    ev = cfg.get("eval", None)
    if ev is not None and (int(ev.every) < 0 or int(ev.episodes) <= 0):
        raise ConfigError(
            f"eval.every must be >= 0 and eval.episodes positive, got {ev.every} and {ev.episodes}."
        )
    if cfg.collector.kind not in COLLECTORS:
        raise ConfigError(
            f"collector.kind must be one of {COLLECTORS}, got {cfg.collector.kind!r}."
        )
    if cfg.collector.kind == "multisync" and cfg.resume:
        raise ConfigError(
            "resume=true is not supported with collector.kind=multisync: the observation "
            "normalisation statistics live in the worker processes and are not checkpointed; "
            "use collector.kind=fast or torchrl for resumable runs."
        )
    if ev is not None and int(ev.every) > 0 and cfg.collector.kind == "multisync":
        raise ConfigError(
            "eval.every > 0 reads the training environments' observation statistics, which "
            "collector.kind=multisync keeps in its worker processes: set eval.every=0."
        )
    if int(cfg.checkpoint_every) <= 0:
        raise ConfigError(f"checkpoint_every must be positive, got {cfg.checkpoint_every}.")
    if cfg.env.kind not in ("mujoco", "classic", "atari"):
        raise ConfigError(f"env.kind must be mujoco, classic or atari, got {cfg.env.kind!r}.")
    if cfg.resume and not (run_dir / CHECKPOINT).is_file():
        raise ConfigError(
            f"resume=true but the run directory {run_dir} holds no {CHECKPOINT}; start a new "
            f"run without resume, or point hydra.run.dir at the run to continue."
        )
    if not cfg.resume and (run_dir / CHECKPOINT).is_file():
        # a new run here would later resume from (or overwrite) the earlier run's state
        raise ConfigError(
            f"the run directory {run_dir} holds an earlier run's {CHECKPOINT}: continue it "
            f"with resume=true, or start the new run in another hydra.run.dir (or delete "
            f"that directory)."
        )
    if cfg.resume:
        _check_checkpoint_matches(cfg, run_dir / CHECKPOINT)


def run_configuration(cfg) -> dict:
    """Every setting that changes a run's result, as plain data: what a checkpoint records.

    Left out: where and how the run is watched or stopped (``stop_at_frames``, ``resume``,
    ``progress``, ``checkpoint_every``, ``threads``, ``compile``, ``logger``).
    """

    def plain(node):
        if hasattr(node, "items"):
            return {str(k): plain(v) for k, v in node.items()}
        if isinstance(node, (list, tuple)) or type(node).__name__ == "ListConfig":
            return [plain(v) for v in node]
        return node

    out = {"seed": int(cfg.seed), "num_seeds": num_seeds(cfg),
           "total_frames": int(cfg.total_frames)}  # fmt: skip
    for group in ("env", "algo", "ppo", "protocol", "eval"):
        if cfg.get(group, None) is not None:
            out[group] = plain(cfg[group])
    out["collector"] = {"kind": cfg.collector.kind, "num_envs": int(cfg.collector.num_envs)}
    return out


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def read_checkpoint(path: Path) -> dict:
    """The checkpoint at ``path``, or a ConfigError that says in one line what is wrong."""
    try:
        state = load_checkpoint(path)
    except Exception as err:  # truncated, empty, not a torch file, unsafe content...
        raise ConfigError(
            f"{path} is not a readable checkpoint ({type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else 'no detail'}); delete it to start "
            f"over."
        ) from None
    if not isinstance(state, dict) or "version" not in state:
        raise ConfigError(f"{path} is not a checkpoint of this training app.")
    if state["version"] < CHECKPOINT_VERSION or "config" not in state:
        raise ConfigError(
            f"{path} was written by an older version of this app (checkpoint version "
            f"{state['version']}, this app writes {CHECKPOINT_VERSION}); it cannot be resumed "
            f"safely: delete it to start over."
        )
    return state


def _check_checkpoint_matches(cfg, path: Path) -> None:
    saved = _flatten(json.loads(read_checkpoint(path)["config"]))
    now = _flatten(json.loads(json.dumps(run_configuration(cfg))))
    diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
    if diff:
        shown = ", ".join(
            f"{k} (checkpoint {saved.get(k)!r}, now {now.get(k)!r})" for k in diff[:6]
        )
        more = f" and {len(diff) - 6} more" if len(diff) > 6 else ""
        raise ConfigError(
            f"resume=true under another configuration than the checkpoint in {path.parent} "
            f"was written with: {shown}{more}. Resume with the run's own settings, or start "
            f"a new run in another directory."
        )


_MODERN = {
    "name": "modern",
    "clip_action": True,
    "reset_return_at_done": True,
    "time_limit_terminal": False,
    "log_std_init": 0.0,
}


def _protocol(cfg) -> dict:
    """The protocol settings (``configs/protocol``); a config without them is modern."""
    out = dict(_MODERN)
    if cfg.get("protocol", None) is not None:
        out.update({k: cfg.protocol[k] for k in cfg.protocol})
    return out


def _bounds_settings(algo, discrete: bool) -> dict:
    """KLToClip's and TRGClipPPOLoss's bound settings from ``algo`` for this policy."""
    out = {
        "delta": algo.delta,
        "method": algo.method,
        "delta_side": algo.get("delta_side", "upper"),
        "truncate": algo.get("truncate", None),
        "anneal": False,
    }
    if discrete:
        if algo.get("discrete_variant", "text") == "released_atari":
            delta = RELEASED_ATARI_DELTA if out["delta"] == "auto" else out["delta"]
            out.update(delta=delta, truncate=False, anneal=True)
        elif out["truncate"] is None:
            out["truncate"] = True  # the paper's text; `method` is for Gaussians only
    return out


def _set_seed(seed: int) -> None:
    # the environments own seeded generators; torch draws actions and minibatches
    random.seed(seed)
    torch.manual_seed(seed)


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
        protocol = _protocol(cfg)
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
        if algo.loss == "kl_penalty":  # one seed (validate_config): beta adapts per batch
            common.pop("reduction")
            common.pop("normalize_advantage_exclude_dims")
            self.loss = KLPENPPOLoss(
                self.actor, self.critic, dtarg=float(algo.dtarg), beta=float(algo.beta), **common
            )
        else:
            clip_value = eps if bool(ppo.clip_value) else None
            if algo.loss == "trgppo":
                bounds = _bounds_settings(algo, discrete)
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
                storage=LazyTensorStorage(self.frames_per_batch),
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
        for env, norm in zip(self.collector.envs, state["normalization"]):
            load_normalization_state(env, norm)
        self.iteration = int(state["iteration"])
        self.frames = int(state["frames"])
        self.wall_time = float(state["wall_time"])
        for recent, saved in zip(self.recent_returns, state["recent_returns"]):
            recent.extend(saved.tolist())
        for g, rng in zip(self.generators, state["rng"]):
            g.set_state(rng)
        # the episodes running at the checkpoint are lost: restart them, reproducibly
        self.collector.set_seed([s + 7919 * self.iteration for s in self.seeds])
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
        """Per seed: entropy, KL between the old and the updated policy, clipping ranges."""
        n = self.num_seeds
        eps = float(self.cfg.algo.clip_epsilon)
        new_dist = self.actor.get_dist(data.clone(False))
        kl = policy_kl(old_dist, new_dist).reshape(n, -1)
        if "clip_log_high" in data.keys():
            high, low = data["clip_log_high"].reshape(n, -1), data["clip_log_low"].reshape(n, -1)
        else:  # PPO's own constant range
            high = torch.full(kl.shape, math.log1p(eps))
            low = torch.full(kl.shape, math.log1p(-eps))
        wider = (high > math.log1p(eps)) | (low < math.log1p(-eps))
        return {
            "entropy": new_dist.entropy().reshape(n, -1).mean(-1),
            "kl_mean": kl.mean(-1),
            "kl_max": kl.amax(-1),
            "clip_upper_mean": high.exp().mean(-1),
            "clip_upper_max": high.exp().amax(-1),
            "clip_lower_mean": low.exp().mean(-1),
            "clip_lower_min": low.exp().amin(-1),
            "clip_wider_fraction": wider.float().mean(-1),
        }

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
            f = path.open("w" if new_file else "a", newline="")
            writer = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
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
                    ret=f"{np.nanmean([r['return_mean100'] for r in rows]):.1f}",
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
        from torchrl_trgppo.report import plot_learning_curve, summarize_metrics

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
