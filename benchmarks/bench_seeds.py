"""Seeds batched in one process against one seed per process, on HalfCheetah-v5.

Runs, each a fresh process timed from start to exit (imports, environment creation and
the update's compilation included), one thread each, README's defaults (an evaluation
episode after every update), interleaved over ``--repeats`` rounds:

* ``examples/train.py num_seeds=1`` (one seed, the solo run);
* ``examples/train.py num_seeds=N`` (``--seeds``, default 10, stacked in one process);
* Stable-Baselines3 PPO with the same settings (``bench_throughput.py``'s script), one
  seed, one torch thread, when stable-baselines3 is installed (``pip install -e ".[bench]"``).

Prints the aggregate frames/s of each, the ratio batched / solo (the issue's target: at
least 4x, bar 3x), solo / SB3 and batched / SB3 (bar 6x). Then, from the batched run's
``metrics.csv``, where its time goes (collection, preparation: GAE and bounds, update,
evaluation), and a collection-only comparison of this project's ``GymCollector``
against TorchRL's ``Collector`` over a ``SerialEnv`` of the same N environments, with the
same stacked actor; and, where envpool is installed, EnvPool's batched step and dynamics
against gymnasium's (not the collector's: see benchmarks/README.md).

    python benchmarks/bench_seeds.py --frames 40960 --seeds 10 --repeats 2

``--quick`` (what ``.ci/run`` runs): 2 seeds, two batches of 512 frames each, one round,
64 collection steps; it checks that the script runs, its ratios mean nothing.
"""

from __future__ import annotations

import argparse
import cProfile
import csv
import pstats
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_throughput import SB3_SCRIPT, timed  # noqa: E402


def train_cmd(algo: str, frames: int, seeds: int, run_dir: Path, extra: tuple = ()) -> list[str]:
    return [sys.executable, str(ROOT / "examples" / "train.py"), "env=halfcheetah",
            f"algo={algo}", f"total_frames={frames}", f"num_seeds={seeds}", "threads=1",
            "logger=none", "progress=false", f"hydra.run.dir={run_dir}",
            *extra]  # fmt: skip


def time_split(run_dir: Path) -> dict[str, float]:
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    # from iteration 2 on (the first carries the tracing and the compilation); the rest of
    # each iteration is the policy statistics, logging and checkpoints
    split = {k: sum(float(r[k]) for r in rows[1:])
             for k in ("collect_s", "prepare_s", "update_s", "eval_s")}  # fmt: skip
    split["other_s"] = float(rows[-1]["time_s"]) - float(rows[0]["time_s"]) - sum(split.values())
    return split


def collection_only(n: int, steps: int, rounds: int = 3) -> tuple[float, float, float]:
    """Frames/s of GymCollector (the median of ``rounds`` rollouts), of GymCollector with
    gymnasium's own step for every environment (``stacked_step=False``, rounds interleaved
    with the first's) and of TorchRL's Collector over a SerialEnv, N envs."""
    import torch
    from torchrl.collectors import Collector
    from torchrl.envs import SerialEnv

    from torchrl_trgppo.experiments.collector import GymCollector, make_torchrl_env
    from torchrl_trgppo.experiments.envs import EnvSpec, make_gym_env
    from torchrl_trgppo.experiments.models import build_seed_actor_critic

    torch.set_num_threads(1)
    spec = EnvSpec(id="HalfCheetah-v5", kind="mujoco", threshold=None)
    probe = make_gym_env(spec, 0)
    actor, _, gens = build_seed_actor_critic(
        list(range(n)), probe.observation_space.shape, probe.action_space
    )

    def collector(stacked: bool) -> GymCollector:
        fns = [lambda s=s: make_gym_env(spec, s) for s in range(n)]
        return GymCollector(fns, actor, steps * n, num_seeds=n, generators=gens,
                            stacked_step=stacked)  # fmt: skip

    fast, gym_step = collector(True), collector(False)
    times = {fast: [], gym_step: []}
    for coll in times:
        coll.rollout()  # a warm one
    for _ in range(rounds):
        for coll in times:
            t = time.perf_counter()
            coll.rollout()
            times[coll].append(time.perf_counter() - t)
    fast_fps, gym_fps = (steps * n / statistics.median(v) for v in times.values())
    gym_step.shutdown()
    profile = cProfile.Profile()
    profile.runcall(fast.rollout)
    stats = pstats.Stats(profile).stats
    total = sum(v[2] for v in stats.values())  # own times

    def cum(name, file=""):
        return sum(v[3] for k, v in stats.items() if k[2] == name and file in k[0])

    # the collector's step holds the environments, their wrappers and the normalisation
    # (stacked from two environments on, else the wrappers' own)
    norm = sum(cum(f, "experiments/envs.py") for f in ("_observations", "_rewards", "update"))
    parts = {
        "environments (wrappers and normalisation included)": cum("_step", "collector.py"),
        "of which the MuJoCo simulator": cum("<built-in method mujoco._functions.mj_step>"),
        "of which Baselines' normalisation": norm,
        "action noise": cum("<built-in method torch.randn>"),
    }
    print(f"GymCollector profile ({n} envs x {steps} steps, cProfile, {total:.2f} s): "
          + ", ".join(f"{k} {v / total:.0%}" for k, v in parts.items())
          + "; the rest is the policy network and the buffers")  # fmt: skip
    envs = [make_torchrl_env(spec, s) for s in range(n)]
    env = SerialEnv(n, [lambda e=e: e for e in envs])
    coll = Collector(env, actor, frames_per_batch=steps * n, total_frames=-1)
    it = iter(coll)
    next(it)
    t = time.perf_counter()
    next(it)
    torchrl_fps = steps * n / (time.perf_counter() - t)
    coll.shutdown()
    return fast_fps, gym_fps, torchrl_fps


def envpool_check(n: int, steps: int, rounds: int = 5) -> None:
    """EnvPool against gymnasium on HalfCheetah-v5, when envpool is installed: the step of
    ``n`` environments (EnvPool's one call, one thread, against ``n`` bare gymnasium envs
    stepped in Python, and the bare ``mj_step``), interleaved rounds, median; then the
    dynamics, from the same initial state (reset noise 0 in both: EnvPool sets no state)
    and the same random actions, 1,000 steps: the largest observation difference at step
    10 and over the run, and the first step where it exceeds 1e-6."""
    try:
        import envpool
    except ImportError:
        print("EnvPool: not installed (pip install envpool), not measured")
        return
    import gymnasium as gym
    import mujoco
    import numpy as np

    pool = envpool.make_gymnasium("HalfCheetah-v5", num_envs=n, seed=0, num_threads=1)
    pool.reset()
    envs = [gym.make("HalfCheetah-v5", disable_env_checker=True) for _ in range(n)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    action = np.random.default_rng(0).uniform(-1, 1, (n, 6))

    def pooled():
        for _ in range(steps):
            pool.step(action)

    def python():
        for _ in range(steps):
            for env, a in zip(envs, action):
                if any(env.step(a)[2:4]):
                    env.reset()

    def physics():
        for _ in range(steps):
            for env in envs:
                mujoco.mj_step(env.unwrapped.model, env.unwrapped.data, nstep=5)

    times = {"EnvPool": [], "gymnasium": [], "mj_step": []}
    for _ in range(rounds):
        for name, fn in zip(times, (pooled, python, physics)):
            t = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t) / steps / n * 1e6)
    print(f"EnvPool {envpool.__version__}, HalfCheetah-v5, {n} envs, one thread, us per "
          "environment step (median of interleaved rounds): "
          + ", ".join(f"{k} {statistics.median(v):.0f}" for k, v in times.items()))  # fmt: skip
    one = envpool.make_gymnasium("HalfCheetah-v5", num_envs=1, seed=0, reset_noise_scale=0.0)
    ref = gym.make("HalfCheetah-v5", disable_env_checker=True, reset_noise_scale=0.0)
    one.reset()
    ref.reset(seed=0)
    rng, errors = np.random.default_rng(1), []
    for _ in range(1000):
        a = rng.uniform(-1, 1, 6)
        errors.append(float(np.abs(one.step(a[None])[0][0] - ref.step(a)[0]).max()))
    above = next((i + 1 for i, e in enumerate(errors) if e > 1e-6), None)
    print(f"EnvPool vs gymnasium dynamics, same initial state and actions: largest observation "
          f"difference {errors[9]:.1e} at step 10, {max(errors):.1e} over 1,000 steps, above "
          f"1e-6 from step {above}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40960, help="frames per seed")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--algo", default="trgppo")
    parser.add_argument("--no-sb3", action="store_true")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one round (CI)")
    args = parser.parse_args()
    extra, steps = (), 2048
    if args.quick:
        args.frames, args.seeds, args.repeats, steps = 1024, 2, 1, 64
        extra = ("ppo.frames_per_batch=512",)
    try:
        import stable_baselines3  # noqa: F401

        sb3 = not args.no_sb3
    except ImportError:
        sb3 = False
    times = {"solo": [], "batched": [], "sb3": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            solo_cmd = train_cmd(args.algo, args.frames, 1, Path(tmp, f"s{r}"), extra)
            times["solo"].append(timed(solo_cmd))
            batched_dir = Path(tmp, f"b{r}")
            times["batched"].append(
                timed(train_cmd(args.algo, args.frames, args.seeds, batched_dir, extra))
            )
            if sb3:
                sb3_cmd = [sys.executable, "-c", SB3_SCRIPT, str(args.frames), "1"]
                times["sb3"].append(timed(sb3_cmd))
        split = time_split(batched_dir / f"seed{args.seeds - 1}")
        solo_split = time_split(Path(tmp, f"s{args.repeats - 1}"))
    fps = {
        "solo": args.frames / statistics.median(times["solo"]),
        "batched": args.frames * args.seeds / statistics.median(times["batched"]),
    }
    if sb3:
        fps["sb3"] = args.frames / statistics.median(times["sb3"])
    print(f"HalfCheetah-v5, {args.algo}, {args.frames} frames per seed, one thread, whole "
          f"processes, median of {args.repeats}")  # fmt: skip
    print("| run | frames/s (all seeds) | ratio |")
    print("|---|---|---|")
    print(f"| one seed | {fps['solo']:.0f} | 1.00 |")
    print(f"| num_seeds={args.seeds} | {fps['batched']:.0f} | {fps['batched'] / fps['solo']:.2f} "
          f"(target >= 4, bar 3) |")  # fmt: skip
    if sb3:
        print(f"| Stable-Baselines3 PPO, one seed | {fps['sb3']:.0f} | "
              f"solo / SB3 = {fps['solo'] / fps['sb3']:.2f} (goal 2); num_seeds={args.seeds} "
              f"/ SB3 = {fps['batched'] / fps['sb3']:.2f} (bar 6) |")  # fmt: skip
    for name, sp in ((f"num_seeds={args.seeds}", split), ("one seed", solo_split)):
        total = sum(sp.values())
        parts = ", ".join(f"{k[:-2]} {v / total:.0%}" for k, v in sp.items())
        print(f"time in the loop, {name} (iterations 2+): {parts}")
    fast, gym_step, slow = collection_only(args.seeds, steps)
    print(f"collection only, {args.seeds} envs x {steps} steps, stacked actor: GymCollector "
          f"{fast:.0f} frames/s; with gymnasium's own step (stacked_step=False) "
          f"{gym_step:.0f} ({fast / gym_step:.2f}x); TorchRL Collector over SerialEnv "
          f"{slow:.0f} frames/s ({fast / slow:.2f}x)")  # fmt: skip
    envpool_check(args.seeds, steps)


if __name__ == "__main__":
    main()
