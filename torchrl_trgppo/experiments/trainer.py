"""The PPO / TRGPPO training loop of the paper's experiments.

:meth:`Trainer.run` is the loop, top to bottom, as CleanRL writes it: collect a batch for
every seed, prepare it (time limits, GAE, ``KLToClip``, advantages), update (epochs of
minibatch steps of the loss, per-seed gradient clipping, Adam), measure the policy
change, evaluate, log, checkpoint. TRGPPO and every PPO baseline share every line but the
loss and the ``KLToClip`` call. Every tensor carries the seed dimension first
(``num_seeds=1`` is the solo run). The parts are built in
:mod:`~torchrl_trgppo.experiments.build`, the checkpoint is
:mod:`~torchrl_trgppo.experiments.checkpoint`'s, the rows and summaries
:mod:`~torchrl_trgppo.experiments.metrics`'; settings are checked in
:mod:`~torchrl_trgppo.experiments.config`. Nothing here imports Hydra.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import sys
import time
import uuid
from collections import deque
from pathlib import Path

import numpy as np
import torch

from torchrl_trgppo import policy_kl
from torchrl_trgppo.bounds import bound_statistics, old_distribution
from torchrl_trgppo.experiments.build import build
from torchrl_trgppo.experiments.checkpoint import (
    CHECKPOINT,
    StopOnSignal,
    check_run_dir,
    check_run_folder,
    restore_trainer,
    trainer_state,
    write_trainer_checkpoint,
)
from torchrl_trgppo.experiments.config import (
    ConfigError,
    compile_step,
    num_seeds,
    planned_frames,
    validate_config,
)
from torchrl_trgppo.experiments.metrics import (
    METRIC_FIELDS,
    MetricsLog,
    iteration_rows,
    write_summary,
)
from torchrl_trgppo.experiments.seed_losses import SeedKLPENPPOLoss
from torchrl_trgppo.experiments.step import MinibatchStep, clip_grad_norm_per_seed_
from torchrl_trgppo.kl2clip import log_epsilon_sides

# METRIC_FIELDS and clip_grad_norm_per_seed_ are imported from here by earlier code
__all__ = ["METRIC_FIELDS", "STATUSES", "ConfigError", "Trainer", "clip_grad_norm_per_seed_"]

#: a run's ``status`` in ``summary.json``: trained to ``total_frames``; ended early by
#: ``stop_at_frames``; stopped by a signal (both resumable); stopped by a non-finite loss,
#: gradient norm, parameter or return (its checkpoint holds the last finite state)
STATUSES = ("complete", "partial", "stopped", "diverged")


class Trainer:
    """``num_seeds`` independent training runs in one process, resumably.

    Each seed has its own environments (seeded as its solo run), observation and return
    normalisation, networks (initialised as its solo run), action noise and minibatch
    permutations (its own ``torch.Generator``), GAE, advantage normalisation, bounds and
    delta, gradient clipping, Adam state and metrics. ``num_seeds=1`` is the solo run.

    Args:
        cfg: the run's configuration (see ``configs/config.yaml``).
        run_dir: where ``metrics.csv``, ``summary.json``, the plot and the checkpoint go;
            with ``num_seeds > 1`` each seed's files go to ``run_dir/seed<k>/`` and the one
            checkpoint of all seeds to ``run_dir``.
        logger: an optional TorchRL logger; every metric is also sent there (prefixed
            ``seed<k>/`` when there are several seeds).
    """

    def __init__(self, cfg, run_dir: str | os.PathLike, logger=None):
        self.cfg, self.run_dir, self.logger = cfg, Path(run_dir), logger
        validate_config(cfg)
        check_run_dir(cfg, self.run_dir)
        torch.set_num_threads(int(cfg.threads))
        self.num_seeds = n = num_seeds(cfg)
        self.seeds = [int(cfg.seed) + k for k in range(n)]
        self.seed_dirs = (
            [self.run_dir] if n == 1 else [self.run_dir / f"seed{s}" for s in self.seeds]
        )
        for d in self.seed_dirs:
            check_run_folder(d)
        self.total_frames = int(cfg.total_frames)  # per seed
        self.stop_at = int(cfg.stop_at_frames) if cfg.stop_at_frames is not None else None
        self.frames_per_batch = int(cfg.ppo.frames_per_batch)  # per seed
        # the parts as attributes: trainer.collector, .actor, .loss, .kl_to_clip, .optim, ...
        parts = build(cfg, self.run_dir)
        for part in dataclasses.fields(parts):
            setattr(self, part.name, getattr(parts, part.name))
        self.step = MinibatchStep(self.loss, self.optim, n, float(cfg.ppo.max_grad_norm),
                                  compile=compile_step(cfg))  # fmt: skip
        self.params = self.step.params
        ev = cfg.get("eval", None)
        self.eval_every = int(ev.every) if ev is not None else 0
        self._loss_keys = None
        self._computed: set[str] = set()  # the losses the last update computed
        self.iteration, self.frames, self.wall_time = 0, 0, 0.0  # frames per seed
        self.recent_returns = [deque(maxlen=100) for _ in range(n)]
        self.run_id = uuid.uuid4().hex  # drawn once; a resume reads the checkpoint's
        self.status, self.stopped_by, self.divergence = None, None, None
        if cfg.resume:
            restore_trainer(self, self.run_dir / CHECKPOINT)
        self.last_finite = None  # the state after the last iteration that stayed finite

    def run(self, progress: bool = True):
        """Train until ``total_frames`` (or ``stop_at_frames``) per seed, or a signal.

        Returns:
            The summary (``num_seeds=1``) or the list of the seeds' summaries.
        """
        end = self.total_frames if self.stop_at is None else min(self.stop_at, self.total_frames)
        batches = iter(self.collector)
        start, wall_at_start = time.perf_counter(), self.wall_time
        log = MetricsLog(self.seed_dirs, self.seeds, self.iteration, self.logger)
        self.last_finite = copy.deepcopy(trainer_state(self))
        try:
            with StopOnSignal(self.run_dir) as stop, self._progress_bar(progress) as bar, log:
                while self.frames < end and not stop.requested and self.divergence is None:
                    t0 = time.perf_counter()
                    lr = self._set_lr()
                    batch = self.seed_major(next(batches))  # collect
                    t1 = time.perf_counter()
                    data = self.prepare(batch)  # GAE, bounds, advantages
                    old_dist = old_distribution(self.actor, data)
                    t2 = time.perf_counter()
                    losses, grad_norm = self.update(data)  # epochs of minibatch steps
                    t3 = time.perf_counter()
                    stats = self.policy_stats(data, old_dist)  # how far the policy moved
                    self._adapt_penalty(stats)
                    self.frames += self.frames_per_batch
                    self.iteration += 1
                    t4 = time.perf_counter()
                    eval_returns = self._evaluate()  # evaluate
                    t5 = time.perf_counter()
                    self.wall_time = wall_at_start + t5 - start
                    timing = {"fps": data.numel() / (t5 - t0), "time_s": self.wall_time,
                              "collect_s": t1 - t0, "prepare_s": t2 - t1,
                              "update_s": t3 - t2, "eval_s": t5 - t4}  # fmt: skip
                    per_seed = {**stats, **losses, "eval_return": eval_returns}
                    rows = iteration_rows(data, per_seed, self.recent_returns, self.iteration,
                                          self.frames, {"lr": lr, **timing})  # fmt: skip
                    log.write(rows, self.frames)  # log
                    bar.update(self.frames_per_batch)
                    bar.set_postfix(ret=_mean_return(rows), refresh=False)  # tqdm shows frames/s
                    self.divergence = self.check_finite(data, losses, grad_norm)  # diverged?
                    if self.divergence is not None:
                        break  # the checkpoint keeps the last finite state
                    # what a divergence in a later iteration falls back to
                    self.last_finite = copy.deepcopy(trainer_state(self))
                    if self.frames % int(self.cfg.checkpoint_every) < self.frames_per_batch:
                        # checkpoint: this batch crossed a multiple of the interval
                        write_trainer_checkpoint(self, self.last_finite)
                if self.divergence is None:
                    self.save()  # the last iteration, also after a signal (resume=true goes on)
                else:
                    write_trainer_checkpoint(self, self.last_finite)
                    print(f"{self.divergence} The checkpoint holds the last finite state "
                          f"(iteration {self.last_finite['iteration']}); summary.json says "
                          f"status 'diverged'.", file=sys.stderr, flush=True)  # fmt: skip
                self.stopped_by = stop.signum
        finally:
            self.collector.shutdown()
            if self.evaluator is not None:
                self.evaluator.close()
        if self.divergence is not None:
            self.status = "diverged"
        elif self.frames >= self.total_frames:
            self.status = "complete"
        else:
            self.status = "stopped" if self.stopped_by is not None else "partial"
        summaries = self.finish()
        return summaries[0] if self.num_seeds == 1 else summaries

    @torch.no_grad()
    def check_finite(self, data, losses, grad_norm) -> str | None:
        """A line naming the first non-finite quantity of this iteration and its seed, or
        None: the losses, the gradient norms, the parameters and the rewards and episode
        returns collected. One host read per iteration."""
        n = self.num_seeds
        checks = {f"loss ({k})": v for k, v in losses.items()
                  if k.startswith("loss_") and k in self._computed}  # fmt: skip
        checks["gradient norm"] = grad_norm
        for name, p in self.loss.named_parameters():
            per_seed = p.shape[0] == n if n > 1 and p.ndim else False
            flat = p.reshape(n, -1) if per_seed else p.reshape(1, -1).expand(n, -1)
            checks[f"parameter {name}"] = flat
        for key in (("next", "reward"), ("next", "episode_return")):
            if key in data.keys(True):
                checks[f"{key[1].replace('_', ' ')}"] = data.get(key).reshape(n, -1)
        finite = torch.stack(
            [torch.isfinite(v.reshape(n, -1)).all(-1) for v in checks.values()]
        ).tolist()
        for name, ok in zip(checks, finite):
            bad = [s for s, good in zip(self.seeds, ok) if not good]
            if bad:
                seeds = f"seed {bad[0]}" if len(bad) == 1 else f"seeds {bad}"
                return (f"Training diverged at iteration {self.iteration} ({seeds}): the "
                        f"{name} is not finite.")  # fmt: skip
        return None

    # -- the steps of an iteration ----------------------------------------------------------
    def _set_lr(self) -> float:
        lr = float(self.cfg.ppo.lr)
        if bool(self.cfg.ppo.anneal_lr):
            lr *= 1.0 - self.frames / self.total_frames
        for group in self.optim.param_groups:
            group["lr"] = lr
        return lr

    def seed_major(self, batch):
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

    def loss_inputs(self, data):
        """The entries of a prepared batch that the loss reads: every other entry would
        cost in each minibatch's TensorDict operations. They come in a fixed order
        (sorted): TorchRL's ``in_keys`` is a ``list(set(...))``, ordered by Python's
        per-process string hashing, and the compiled step's graph takes the minibatch's
        entries in their order, so an unsorted order would give inductor's on-disk cache
        another key, and a fresh compilation, in most new processes."""
        if self._loss_keys is None:
            tk = self.loss.tensor_keys
            wanted = [*self.loss.in_keys, tk.advantage, tk.value_target, tk.value]
            wanted += [
                getattr(tk, k) for k in ("log_low", "log_high", "bounds_record") if hasattr(tk, k)
            ]
            present = set(data.keys(True, True))
            self._loss_keys = sorted(
                {
                    k
                    for k in wanted
                    if k in present and not (isinstance(k, tuple) and k[0] == "next")
                },
                key=lambda k: (k,) if isinstance(k, str) else tuple(k),
            )
        return data.select(*self._loss_keys)

    def update(self, data) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Epochs of minibatch steps on a ``[seed, sample]`` batch; per-seed mean losses and
        the largest gradient norm of the iteration (before clipping), per seed.

        Each seed's loss is the mean over its own samples; their sum is differentiated, so
        seed ``k``'s gradient is exactly its solo gradient. Gradients are clipped per seed.
        """
        mb, n = int(self.cfg.ppo.minibatch_size), self.num_seeds
        inputs = self.loss_inputs(data)
        for k, buffer in enumerate(self.buffers):
            buffer.empty()
            buffer.extend(inputs[k])
        acc = {k: [] for k in ("loss_objective", "loss_critic", "loss_entropy", "clip_fraction")}
        norms = []
        for _ in range(int(self.cfg.ppo.epochs)):
            epoch = torch.stack([buffer.sample() for buffer in self.buffers])
            for start in range(0, self.frames_per_batch, mb):
                means, norm = self.step(epoch[:, start : start + mb])  # loss, clip, Adam
                norms.append(norm)
                for k, v in means.items():
                    acc[k].append(v)
        nan = torch.full((n,), math.nan)
        self._computed = {k for k, v in acc.items() if v}
        # the largest gradient norm (before clipping) of the iteration, per seed
        grad_norm = torch.stack(norms).amax(0)
        return {k: torch.stack(v).mean(0) if v else nan for k, v in acc.items()}, grad_norm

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

    def _adapt_penalty(self, stats) -> None:
        # Schulman et al.'s beta step, once per iteration from the update's mean KL; the
        # row records the beta the iteration was penalised with
        if isinstance(self.loss, SeedKLPENPPOLoss):
            stats["kl_beta"] = self.loss.beta.reshape(-1).clone()
            self.loss.adapt_beta(stats["kl_mean"])

    def _evaluate(self) -> list[float]:
        if self.evaluator is not None and self.iteration % self.eval_every == 0:
            return self.evaluator(self.iteration)
        return [math.nan] * self.num_seeds

    # -- checkpoint, signals and the end of a run --------------------------------------------
    def save(self) -> Path:
        """Write the checkpoint of every seed atomically (temporary file, then rename)."""
        return write_trainer_checkpoint(self)

    def _progress_bar(self, progress: bool):
        from tqdm.auto import tqdm

        return tqdm(
            total=self.total_frames, initial=self.frames, unit="frame", unit_scale=True,
            disable=not progress, dynamic_ncols=True,
        )  # fmt: skip

    def finish(self) -> list[dict]:
        """Write each seed's ``summary.json`` and learning-curve PNG from its ``metrics.csv``."""
        cfg, summaries = self.cfg, []
        for seed, d in zip(self.seeds, self.seed_dirs):
            identity = {"env": cfg.env.name, "algo": cfg.algo.name,
                        "protocol": self.protocol["name"], "seed": seed,
                        "run_id": self.run_id, "status": self.status,
                        "total_frames": self.total_frames,
                        "frames_planned": planned_frames(cfg),
                        "complete": self.status == "complete"}  # fmt: skip
            if self.status == "diverged":
                identity["diverged"] = self.divergence
            title = f"{cfg.algo.name} on {cfg.env.id} (seed {seed})"
            summaries.append(write_summary(d, identity, title, self.spec.threshold))
        return summaries


def _mean_return(rows) -> str:
    finite = [r["return_mean100"] for r in rows if math.isfinite(r["return_mean100"])]
    return f"{np.mean(finite):.1f}" if finite else "nan"
