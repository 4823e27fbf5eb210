"""The update's minibatch step on HalfCheetah-v5, eager against compiled, side by side.

One step is the loss of a 64-sample minibatch, its gradients, gradient clipping and Adam
(:class:`~torchrl_trgppo.experiments.step.MinibatchStep`); an iteration's update is 320 of
them (10 epochs of 32 minibatches of a 2048-frame batch). Timed, interleaved over
``--rounds`` rounds on the same minibatches, one thread, each after its warm-up:

* eager: ``loss(minibatch)``, ``backward()``, ``clip_grad_norm_``, ``Adam.step()``
  (``compile=false``);
* compiled loss: the same with ``torch.compile(loss)``, the way TorchRL's scripts
  compile (the loss's forward and backward compiled, the optimizer step eager);
* one graph: gradients, clipping and Adam in one ``torch.compile`` graph (``compile``
  unset or ``true``, the app's default).

Prints microseconds per step and per frame of the update (the issue's target: under 150
us per frame) and each as a ratio to eager (the median over rounds).

    python benchmarks/bench_step.py [--rounds 5] [--steps 320]

``--quick`` (what ``.ci/run`` runs): one round of 20 steps on CartPole; it checks that the
script runs, its figures mean little.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import tempfile
import time

import torch
from hydra import compose, initialize_config_dir
from torch import nn

from torchrl_trgppo.experiments.cli import register_configs
from torchrl_trgppo.experiments.config import CONFIG_DIR
from torchrl_trgppo.experiments.step import (
    MinibatchStep,
    inductor_cache_per_capability,
    seed_means,
)
from torchrl_trgppo.experiments.trainer import Trainer

MB = 64


class CompiledLossStep(MinibatchStep):
    """The step as TorchRL's scripts compile it: the loss compiled, the rest eager."""

    def __init__(self, loss, optim, num_seeds, max_grad_norm):
        super().__init__(loss, optim, num_seeds, max_grad_norm, compile=False)
        inductor_cache_per_capability()
        self.compiled_loss = torch.compile(loss)

    def __call__(self, minibatch):
        means = seed_means(self.compiled_loss(minibatch), self.num_seeds)
        total = sum(v.sum() for k, v in means.items() if k.startswith("loss_"))
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        norm = nn.utils.clip_grad_norm_(self.params, self.max_norm, foreach=True)
        self.optim.step()
        return means, norm


def minibatches(env: str, tmp: str):
    """A trained-from-scratch run's first batch as the loss reads it, in minibatches."""
    register_configs()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base=None):
        cfg = compose("config", overrides=[f"env={env}", "eval.every=0", "logger=none",
                                           "progress=false", "compile=false"])  # fmt: skip
    trainer = Trainer(cfg, tmp)
    data = trainer.prepare(trainer.seed_major(next(iter(trainer.collector))))
    trainer.collector.shutdown()
    inputs = trainer.loss_inputs(data)
    return trainer, [inputs[:, s : s + MB] for s in range(0, inputs.shape[1], MB)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=320)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    quick = (1, 20, "cartpole")
    rounds, steps, env = quick if args.quick else (args.rounds, args.steps, "halfcheetah")
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        trainer, mbs = minibatches(env, tmp)

    def make(kind):
        loss = copy.deepcopy(trainer.loss)
        optim = torch.optim.Adam(loss.parameters(), lr=3e-4, eps=1e-5, fused=True)
        if kind == "compiled loss":
            return CompiledLossStep(loss, optim, 1, 0.5)
        return MinibatchStep(loss, optim, 1, 0.5, compile=kind == "one graph")

    variants = {kind: make(kind) for kind in ("eager", "compiled loss", "one graph")}
    for step in variants.values():  # warm-up: Adam's state, compilation
        for i in range(3 if args.quick else 20):
            step(mbs[i % len(mbs)])
    times = {kind: [] for kind in variants}
    for _ in range(rounds):
        for kind, step in variants.items():
            start = time.perf_counter()
            for i in range(steps):
                step(mbs[i % len(mbs)])
            times[kind].append((time.perf_counter() - start) / steps * 1e6)
    frames_per_step = MB / 10  # each frame is in one minibatch of each of the 10 epochs
    eager = statistics.median(times["eager"])
    print(f"{env}, minibatch {MB}, one thread, {rounds} rounds of {steps} steps (median)")
    for kind, t in times.items():
        us = statistics.median(t)
        print(f"  {kind:14s} {us:7.0f} us/step  {us / frames_per_step:6.0f} us/frame of the "
              f"update  {eager / us:5.2f}x eager")  # fmt: skip


if __name__ == "__main__":
    main()
