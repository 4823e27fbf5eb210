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
from torchrl_trgppo.models import build_actor_critic
from torchrl_trgppo.modules import KLToClip, old_distribution

__all__ = [
    "METRIC_FIELDS",
    "ConfigError",
    "Trainer",
    "read_checkpoint",
    "run_configuration",
    "validate_config",
]

CHECKPOINT = "checkpoint.pt"
CHECKPOINT_VERSION = 2  # 2: records the run's configuration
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


def validate_config(cfg, run_dir: Path) -> None:
    """Check everything that can be checked before an environment starts."""
    _check_types(cfg)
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

    out = {"seed": int(cfg.seed), "total_frames": int(cfg.total_frames)}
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
            f"{path} was written by an older version of this app, before checkpoints recorded "
            f"their run's configuration; it cannot be resumed safely."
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


class Trainer:
    """One training run: builds everything from ``cfg`` and trains, resumably.

    Args:
        cfg: the run's configuration (see ``configs/config.yaml``).
        run_dir: where ``metrics.csv``, ``summary.json``, the plot and the checkpoint go.
        logger: an optional TorchRL logger; every metric is also sent there.
    """

    def __init__(self, cfg, run_dir: str | os.PathLike, logger=None):
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        validate_config(cfg, self.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.logger = logger
        torch.set_num_threads(int(cfg.threads))
        _set_seed(int(cfg.seed))
        ppo, algo = cfg.ppo, cfg.algo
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
        self.total_frames = int(cfg.total_frames)
        self.stop_at = int(cfg.stop_at_frames) if cfg.stop_at_frames is not None else None
        self.frames_per_batch = int(ppo.frames_per_batch)

        probe = make_gym_env(self.spec, int(cfg.seed))
        self.actor, self.critic = build_actor_critic(
            probe.observation_space.shape,
            probe.action_space,
            hidden=list(ppo.hidden),
            atari=self.spec.kind == "atari",
            log_std_init=float(protocol["log_std_init"]),
        )
        discrete = not hasattr(probe.action_space, "low")
        probe.close()
        self.collector = self._make_collector()
        share_normalization(self.collector.envs)
        ev = cfg.get("eval", None)
        self.eval_every = int(ev.every) if ev is not None else 0
        self.evaluator = None
        if self.eval_every > 0:
            self.evaluator = Evaluator(
                self.spec,
                self.actor,
                self.collector.envs[0],
                seed=int(cfg.seed) + 10_000,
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
            "functional": False,
        }
        self.kl_to_clip = None
        self.anneal_bounds = False
        eps = float(algo.clip_epsilon)
        if algo.loss == "kl_penalty":
            self.loss = KLPENPPOLoss(
                self.actor, self.critic, dtarg=float(algo.dtarg), beta=float(algo.beta), **common
            )
        else:
            clip_value = eps if bool(ppo.clip_value) else None
            if algo.loss == "trgppo":
                bounds = _bounds_settings(algo, discrete)
                self.anneal_bounds = bounds.pop("anneal")
                self.loss = TRGClipPPOLoss(
                    self.actor,
                    self.critic,
                    clip_epsilon=eps,
                    clip_value=clip_value,
                    log_statistics=False,  # _policy_stats computes them once per batch
                    **bounds,
                    **common,
                )
                self.kl_to_clip = KLToClip(self.actor, clip_epsilon=eps, **bounds)
            else:
                self.loss = ClipPPOLoss(
                    self.actor, self.critic, clip_epsilon=eps, clip_value=clip_value, **common
                )
        self.loss_fn = torch.compile(self.loss) if bool(cfg.compile) else self.loss
        self.params = list(self.loss.parameters())
        # fused: one kernel for all parameters (CPU and CUDA); Baselines' Adam epsilon
        self.optim = torch.optim.Adam(self.params, lr=float(ppo.lr), eps=1e-5, fused=True)
        # one draw per epoch of the whole batch, without replacement, split into
        # minibatches: the same permutation-per-epoch as Baselines at 1/32 of the calls
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(self.frames_per_batch),
            sampler=SamplerWithoutReplacement(),
            batch_size=self.frames_per_batch,
        )
        self._loss_keys = None
        self.iteration = 0
        self.frames = 0
        self.recent_returns: deque[float] = deque(maxlen=100)
        self.wall_time = 0.0
        if cfg.resume:
            self._resume()

    # -- construction ---------------------------------------------------------------------
    def _make_collector(self):
        cfg = self.cfg
        seed = int(cfg.seed)
        n = int(cfg.collector.num_envs)
        spec = self.spec
        fns = [lambda i=i: make_gym_env(spec, seed + 1000 * i) for i in range(n)]
        if cfg.collector.kind == "fast":
            return GymCollector(fns, self.actor, self.frames_per_batch, seed=seed)
        workers = int(cfg.collector.num_workers) if cfg.collector.kind == "multisync" else 0
        return TorchRLCollector(spec, n, self.actor, self.frames_per_batch, seed, workers)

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
            "recent_returns": torch.tensor(list(self.recent_returns), dtype=torch.float64),
            "rng": {"torch": torch.get_rng_state()},
            "seed": int(self.cfg.seed),
            "total_frames": self.total_frames,
        }

    def save(self) -> Path:
        """Write the checkpoint atomically (temporary file, then rename)."""
        return save_checkpoint(self._state(), self.run_dir / CHECKPOINT)

    def _resume(self) -> None:
        state = read_checkpoint(self.run_dir / CHECKPOINT)
        if state["seed"] != int(self.cfg.seed):
            raise ConfigError(
                f"the checkpoint in {self.run_dir} was written with seed={state['seed']}, "
                f"but this run asks for seed={self.cfg.seed}."
            )
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optimizer"])
        for env, norm in zip(self.collector.envs, state["normalization"]):
            load_normalization_state(env, norm)
        self.iteration = int(state["iteration"])
        self.frames = int(state["frames"])
        self.wall_time = float(state["wall_time"])
        self.recent_returns.extend(state["recent_returns"].tolist())
        torch.set_rng_state(state["rng"]["torch"])
        # the episodes running at the checkpoint are lost: restart them, reproducibly
        self.collector.set_seed(int(self.cfg.seed) + 7919 * self.iteration)
        self.collector.frames = self.frames
        self._truncate_metrics(self.iteration)

    def _truncate_metrics(self, rows: int) -> None:
        path = self.run_dir / "metrics.csv"
        if not path.exists():
            return
        with path.open() as f:
            lines = f.readlines()
        tmp = path.with_suffix(".csv.tmp")
        with tmp.open("w") as f:
            f.writelines(lines[: rows + 1])
        os.replace(tmp, path)

    # -- training -------------------------------------------------------------------------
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

    def _update(self, data) -> dict[str, float]:
        ppo = self.cfg.ppo
        mb = int(ppo.minibatch_size)
        self.buffer.empty()
        self.buffer.extend(self._loss_inputs(data))
        keys = ("loss_objective", "loss_critic", "loss_entropy", "clip_fraction")
        acc = {k: [] for k in keys}
        for _ in range(int(ppo.epochs)):
            epoch = self.buffer.sample()
            for start in range(0, self.frames_per_batch, mb):
                out = self.loss_fn(epoch[start : start + mb])
                total = sum(v for k, v in out.items() if k.startswith("loss_"))
                self.optim.zero_grad(set_to_none=True)
                total.backward()
                nn.utils.clip_grad_norm_(self.params, float(ppo.max_grad_norm), foreach=True)
                self.optim.step()
                for k in keys:
                    if k in out.keys():
                        acc[k].append(out[k].detach())
        return {k: torch.stack(v).mean().item() if v else math.nan for k, v in acc.items()}

    @torch.no_grad()
    def prepare(self, batch):
        """A collected batch made ready for the update, flattened: time limits as the
        protocol says, GAE, the TRGPPO bounds (annealed if the algorithm says so) and
        batch-wise advantage normalisation."""
        if self.protocol["time_limit_terminal"]:
            batch.set(("next", "terminated"), batch.get(("next", "done")).clone())
        self.gae(batch)
        if self.kl_to_clip is not None:
            if self.anneal_bounds:
                self.kl_to_clip.anneal_factor = 1.0 - self.frames / self.total_frames
            self.kl_to_clip(batch)
        if self.batch_advantage_norm:
            adv = batch.get("advantage")
            batch.set("advantage", (adv - adv.mean()) / (adv.std() + 1e-8))
        return batch.reshape(-1)

    @torch.no_grad()
    def _policy_stats(self, data, old_dist) -> dict[str, float]:
        eps = float(self.cfg.algo.clip_epsilon)
        new_dist = self.actor.get_dist(data.clone(False))
        kl = policy_kl(old_dist, new_dist)
        stats = {
            "entropy": new_dist.entropy().mean().item(),
            "kl_mean": kl.mean().item(),
            "kl_max": kl.max().item(),
        }
        if "clip_log_high" in data.keys():
            high, low = data["clip_log_high"], data["clip_log_low"]
        else:  # PPO's own constant range
            high = torch.full(kl.shape, math.log1p(eps))
            low = torch.full(kl.shape, math.log1p(-eps))
        stats.update(
            clip_upper_mean=high.exp().mean().item(),
            clip_upper_max=high.exp().max().item(),
            clip_lower_mean=low.exp().mean().item(),
            clip_lower_min=low.exp().min().item(),
            clip_wider_fraction=((high > math.log1p(eps)) | (low < math.log1p(-eps)))
            .float()
            .mean()
            .item(),
        )
        return stats

    def run(self, progress: bool = True) -> dict:
        """Train until ``total_frames`` (or ``stop_at_frames``); returns the summary."""
        from tqdm.auto import tqdm

        ppo = self.cfg.ppo
        end = self.total_frames if self.stop_at is None else min(self.stop_at, self.total_frames)
        metrics_path = self.run_dir / "metrics.csv"
        new_file = not metrics_path.exists() or self.iteration == 0
        f = metrics_path.open("w" if new_file else "a", newline="")
        writer = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
        if new_file:
            writer.writeheader()
        bar = tqdm(
            total=self.total_frames,
            initial=self.frames,
            unit="frame",
            unit_scale=True,
            disable=not progress,
            dynamic_ncols=True,
        )
        ckpt_every = int(self.cfg.checkpoint_every)
        iterator = iter(self.collector)
        previous = self._install_signal_handlers()
        start = time.perf_counter()
        wall_at_start, frames_at_start = self.wall_time, self.frames
        try:
            while self.frames < end:
                t0 = time.perf_counter()
                lr = float(ppo.lr)
                if bool(ppo.anneal_lr):
                    lr *= 1.0 - self.frames / self.total_frames
                for group in self.optim.param_groups:
                    group["lr"] = lr
                batch = next(iterator)
                t1 = time.perf_counter()
                data = self.prepare(batch)
                old_dist = old_distribution(self.actor, data)
                t2 = time.perf_counter()
                losses = self._update(data)
                t3 = time.perf_counter()
                stats = self._policy_stats(data, old_dist)

                done = data["next", "done"].squeeze(-1)
                finished = data["next", "episode_return"].squeeze(-1)[done].tolist()
                self.recent_returns.extend(finished)
                self.frames += data.numel()
                self.iteration += 1
                eval_return = math.nan
                if self.evaluator is not None and self.iteration % self.eval_every == 0:
                    eval_return = self.evaluator(self.iteration)
                dt = time.perf_counter() - t0
                self.wall_time = wall_at_start + time.perf_counter() - start
                row = {
                    "iteration": self.iteration,
                    "frames": self.frames,
                    "episode_return": float(np.mean(finished)) if finished else math.nan,
                    "return_mean100": float(np.mean(self.recent_returns))
                    if self.recent_returns
                    else math.nan,
                    "episodes": len(finished),
                    "eval_return": eval_return,
                    **stats,
                    **losses,
                    "lr": lr,
                    "fps": data.numel() / dt,
                    "time_s": self.wall_time,
                    "collect_s": t1 - t0,
                    "prepare_s": t2 - t1,
                    "update_s": t3 - t2,
                }
                writer.writerow(row)
                f.flush()
                if self.logger is not None:
                    for k, v in row.items():
                        if k not in ("iteration", "frames"):
                            self.logger.log_scalar(k, v, step=self.frames)
                bar.update(data.numel())
                bar.set_postfix(
                    ret=f"{row['return_mean100']:.1f}",
                    fps=f"{(self.frames - frames_at_start) / (time.perf_counter() - start):.0f}",
                    refresh=False,
                )
                if self.frames // ckpt_every != (self.frames - data.numel()) // ckpt_every:
                    self.save()
                if self._stop_signal is not None:
                    break  # the safe point: the checkpoint below holds this iteration
            self.save()
        finally:
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            bar.close()
            f.close()
            self.collector.shutdown()
            if self.evaluator is not None:
                self.evaluator.close()
        return self.finish()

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

    def finish(self) -> dict:
        """Write ``summary.json`` and the learning-curve PNG from ``metrics.csv``."""
        from torchrl_trgppo.report import plot_learning_curve, summarize_metrics

        summary = summarize_metrics(
            self.run_dir / "metrics.csv",
            total_frames=self.total_frames,
            threshold=self.spec.threshold,
        )
        summary.update(
            env=self.cfg.env.name,
            algo=self.cfg.algo.name,
            protocol=self.protocol["name"],
            seed=int(self.cfg.seed),
            total_frames=self.total_frames,
            complete=self.frames >= self.total_frames,
        )
        tmp = self.run_dir / "summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        os.replace(tmp, self.run_dir / "summary.json")
        plot_learning_curve(
            self.run_dir / "metrics.csv",
            self.run_dir / "learning_curve.png",
            title=f"{self.cfg.algo.name} on {self.cfg.env.id} (seed {self.cfg.seed})",
            threshold=self.spec.threshold,
        )
        return summary
