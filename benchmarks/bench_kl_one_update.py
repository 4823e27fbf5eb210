"""How far one update moves the policy: maximal KL of each algorithm from one PPO checkpoint.

The paper claims that TRGPPO keeps PPO's maximal per-state KL. This measures it where it
can be isolated: from a saved PPO training run, collect one batch (the same batch for
every algorithm: same checkpoint, same environment seeds, same torch RNG), then run ONE
update (the run's epochs x minibatches, Adam state from the checkpoint) with each of

* ``ppo``, ``trgppo_paper`` (the released code's bounds and delta rule, untruncated),
* ``trgppo_isotropic`` and ``trgppo`` (exact), each with delta matched on the upper side
  (the default) and on the lower side,

(at the configured learning rate, 3e-4: a finished run's annealed rate would be 0),
and report, over the batch's states, ``max KL(pi_old || pi_new)`` divided by PPO's, the
mean upper clipping range and the share of samples whose range is wider than PPO's.
Repeated over ``--repeats`` batches (collection seeds); mean and spread are printed.

    python benchmarks/bench_kl_one_update.py RUN_DIR [RUN_DIR ...] [--repeats 5]

A RUN_DIR is a finished run of ``examples/train.py algo=ppo`` (its ``.hydra/config.yaml``
and ``checkpoint.pt``); the run directory is only read. ``--quick`` (what ``.ci/run``
runs) first trains a tiny PPO run of its own in a temporary folder (Hopper, 1024
frames) and measures one batch from it, a few seconds of work after start-up.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from torchrl_trgppo.bounds import old_distribution
from torchrl_trgppo.experiments.checkpoint import load_checkpoint
from torchrl_trgppo.experiments.envs import load_normalization_state
from torchrl_trgppo.experiments.trainer import Trainer

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = [
    ("ppo", "ppo", {}),
    ("trgppo_paper", "trgppo_paper", {}),
    ("trgppo_isotropic (upper)", "trgppo_isotropic", {"delta_side": "upper"}),
    ("trgppo_isotropic (lower)", "trgppo_isotropic", {"delta_side": "lower"}),
    ("trgppo (upper)", "trgppo", {"delta_side": "upper"}),
    ("trgppo (lower)", "trgppo", {"delta_side": "lower"}),
]


def one_update(run_dir: Path, algo: str, extra: dict, seed: int) -> dict[str, float]:
    cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    cfg.algo = OmegaConf.merge(OmegaConf.load(ROOT / "configs" / "algo" / f"{algo}.yaml"), extra)
    cfg.resume, cfg.progress, cfg.eval.every = False, False, 0
    state = load_checkpoint(run_dir / "checkpoint.pt")
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, tmp)
        # PPO's parameters into whichever loss: the actor's and critic's entries only
        own = trainer.loss.state_dict()
        own.update({k: v for k, v in state["loss"].items() if k in own and "network" in k})
        trainer.loss.load_state_dict(own)
        trainer.optim.load_state_dict(state["optimizer"])
        for env, norm in zip(trainer.collector.envs, state["normalization"]):
            load_normalization_state(env, norm)
        # the configured rate, not the schedule's: a finished modern run has annealed to 0
        for group in trainer.optim.param_groups:
            group["lr"] = float(cfg.ppo.lr)
        trainer.collector.set_seed(seed)
        torch.manual_seed(seed)
        data = trainer.prepare(next(iter(trainer.collector)))
        old = old_distribution(trainer.actor, data)
        torch.manual_seed(seed + 1)  # the same minibatch permutations for every algorithm
        trainer.update(data)
        stats = trainer.policy_stats(data, old)
        stats = {k: float(v.reshape(-1)[0]) for k, v in stats.items()}
        trainer.collector.shutdown()
    return stats


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="*", type=Path, help="finished PPO run directories")
    parser.add_argument("--repeats", type=int, default=5, help="batches (collection seeds)")
    parser.add_argument(
        "--quick", action="store_true", help="train a tiny PPO run and measure it (CI)"
    )
    args = parser.parse_args(argv)
    if not args.runs and not args.quick:
        parser.error("give at least one RUN_DIR, or --quick")
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        if args.quick:
            args.runs, args.repeats = [tiny_ppo_run(Path(tmp) / "ppo")], 1
        measure(args.runs, args.repeats)


def tiny_ppo_run(run_dir: Path) -> Path:
    """A finished PPO run of 1024 Hopper frames (batches of 512), for ``--quick``."""
    cmd = [
        sys.executable, str(ROOT / "examples" / "train.py"), "env=hopper", "algo=ppo",
        "total_frames=1024", "ppo.frames_per_batch=512", "ppo.epochs=2", "eval.every=0",
        "progress=false", "logger=none", f"hydra.run.dir={run_dir}",
    ]  # fmt: skip
    subprocess.run(cmd, cwd=ROOT, check=True)
    return run_dir


def measure(runs: list[Path], repeats: int) -> None:
    for run_dir in runs:
        cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
        frames = int(load_checkpoint(run_dir / "checkpoint.pt")["frames"])
        print(
            f"\n## {cfg.env.id}, protocol={cfg.protocol.name}, PPO checkpoint at {frames} "
            f"frames ({run_dir}), {repeats} batches"
        )
        results = {name: [] for name, _, _ in VARIANTS}
        for r in range(repeats):
            for name, algo, extra in VARIANTS:
                results[name].append(one_update(run_dir, algo, extra, seed=100 + r))
        ppo_kl = np.array([s["kl_max"] for s in results["ppo"]])
        print(
            "\n| algorithm | max KL / PPO's (mean, min-max over batches) | max KL "
            "| mean u | mean l | wider than PPO |"
        )
        print("|---|---|---|---|---|---|")
        for name, _, _ in VARIANTS:
            kl = np.array([s["kl_max"] for s in results[name]])
            ratio = kl / ppo_kl
            u = np.mean([s["clip_upper_mean"] for s in results[name]])
            low = np.mean([s["clip_lower_mean"] for s in results[name]])
            wider = np.mean([s["clip_wider_fraction"] for s in results[name]])
            print(
                f"| {name} | {ratio.mean():.2f} ({ratio.min():.2f}-{ratio.max():.2f}) | "
                f"{kl.mean():.4f} | {u:.3f} | {low:.3f} | {wider:.2f} |"
            )


if __name__ == "__main__":
    main()
