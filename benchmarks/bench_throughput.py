"""Whole-run throughput on HalfCheetah-v5 with the paper's PPO settings, side by side.

Runs, each in a fresh process and timed from process start to exit (start-up, imports
and environment creation included), interleaved over ``--repeats`` rounds:

* Stable-Baselines3 PPO with the same settings (2048 steps, 10 epochs, minibatches of
  64, Adam 3e-4, gamma 0.99, GAE 0.95, eps 0.2, 64-64 tanh MLPs, VecNormalize);
* this project's PPO (``examples/train.py algo=ppo``) and TRGPPO (``algo=trgppo``) with
  README's defaults: the minibatch step compiled (its warm-up included; inductor's on-disk
  cache, filled by the first round, serves the later ones), an evaluation episode after
  every update;
* the same TRGPPO eager (``compile=false``) and without the evaluation
  (``eval.every=0``).

Prints frames/s of each and the ratios TRGPPO/SB3, TRGPPO/eager and TRGPPO/PPO.
One environment, as in the paper and SB3's default. Needs ``pip install -e ".[bench]"``.

    python benchmarks/bench_throughput.py --frames 61440 --repeats 2
    python benchmarks/bench_throughput.py --frames 204800 --repeats 1 --runs sb3,trgppo

``--quick`` (what ``.ci/run`` runs): one round of 2048 frames, start-up dominated; it
checks that the script runs, its ratios mean nothing.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SB3_SCRIPT = """
import sys, torch
torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else torch.get_num_threads())
import gymnasium as gym
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize
frames = int(sys.argv[1])
env = VecNormalize(make_vec_env("HalfCheetah-v5", n_envs=1, seed=0), gamma=0.99)
model = PPO("MlpPolicy", env, n_steps=2048, batch_size=64, n_epochs=10, learning_rate=3e-4,
            gamma=0.99, gae_lambda=0.95, clip_range=0.2, ent_coef=0.0, vf_coef=0.5,
            max_grad_norm=0.5, seed=0, device="cpu", verbose=0,
            policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]),
                               activation_fn=torch.nn.Tanh))
model.learn(total_timesteps=frames)
"""


def timed(cmd) -> float:
    start = time.perf_counter()
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    elapsed = time.perf_counter() - start
    if out.returncode:
        sys.exit(f"{cmd[:3]} failed:\n{out.stderr[-3000:]}")
    return elapsed


#: each of our runs: its settings over README's defaults (the step compiled: compile unset)
OURS = {
    "ppo": ["algo=ppo"],
    "trgppo": ["algo=trgppo"],
    "trgppo_eager": ["algo=trgppo", "compile=false"],
    "trgppo_no_eval": ["algo=trgppo", "eval.every=0"],
}


def ours(name: str, frames: int, workdir: str) -> list[str]:
    return [
        sys.executable,
        str(ROOT / "examples" / "train.py"),
        "env=halfcheetah",
        *OURS[name],
        f"total_frames={frames}",
        "progress=false",
        "logger=none",
        f"hydra.run.dir={workdir}/{name}",
    ]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=204800)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="one round of 2048 frames (CI)")
    parser.add_argument("--runs", default=",".join(("sb3", *OURS)),
                        help="the runs, comma-separated (default: all)")  # fmt: skip
    args = parser.parse_args()
    if args.quick:
        args.frames, args.repeats = 2048, 1
    times = {name: [] for name in args.runs.split(",")}
    unknown = set(times) - {"sb3", *OURS}
    if unknown:
        sys.exit(f"--runs: unknown {sorted(unknown)}; the runs are sb3, {', '.join(OURS)}.")
    with tempfile.TemporaryDirectory() as workdir:
        for r in range(args.repeats):
            for name in times:
                if name == "sb3":
                    cmd = [sys.executable, "-c", SB3_SCRIPT, str(args.frames)]
                else:
                    cmd = ours(name, args.frames, f"{workdir}/{r}")
                times[name].append(timed(cmd))
                print(f"round {r + 1} {name:15s} {args.frames / times[name][-1]:7.0f} frames/s",
                      flush=True)  # fmt: skip
    fps = {k: args.frames / statistics.median(v) for k, v in times.items()}
    print(f"\nHalfCheetah-v5, {args.frames} frames, whole runs, median of {args.repeats}:")
    for k, v in fps.items():
        print(f"  {k:15s} {v:7.0f} frames/s")
    ratios = {
        "TRGPPO / SB3 PPO": ("trgppo", "sb3"),
        "TRGPPO without evaluation / SB3 PPO": ("trgppo_no_eval", "sb3"),
        "TRGPPO / TRGPPO eager (compile=false)": ("trgppo", "trgppo_eager"),
        "TRGPPO eager / SB3 PPO": ("trgppo_eager", "sb3"),
        "our PPO / SB3 PPO": ("ppo", "sb3"),
        "TRGPPO / our PPO": ("trgppo", "ppo"),
    }
    for label, (a, b) in ratios.items():
        if a in fps and b in fps:
            print(f"{label}: {fps[a] / fps[b]:.2f}x")


if __name__ == "__main__":
    main()
